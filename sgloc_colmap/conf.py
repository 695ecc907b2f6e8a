"""Typed configurations: dataclasses built from a dict of fields, with overrides and one error for typos; the
command line's ``--conf PRESET_OR_JSON`` and ``--set field=value``, and a printout of a resolved conf."""

from __future__ import annotations

import argparse
import ast
import dataclasses
import difflib
import inspect
import json
import re
from collections.abc import Callable, Iterable, Mapping, Sequence
from pathlib import Path
from typing import Any, TypeVar

from .errors import InputError

Conf = TypeVar("Conf")


def unknown_fields(what: str, given: Iterable[str], valid: Iterable[str]) -> InputError | None:
    """The error for field names that ``valid`` does not hold, each with its closest valid name; None if all are."""
    valid = sorted(valid)
    unknown = sorted(set(given) - set(valid))
    if not unknown:
        return None
    parts = []
    for name in unknown:
        close = difflib.get_close_matches(name, valid, n=1, cutoff=0.5)
        parts.append(f"{name!r}" + (f" (did you mean {close[0]!r}?)" if close else ""))
    return InputError(f"unknown {what} option(s): {', '.join(parts)}")


def make_dataclass_conf(cls: type[Conf], conf: Conf | Mapping[str, Any] | None, overrides: Mapping[str, Any],
                        what: str) -> Conf:
    """``cls`` from None (its defaults), a dict of fields or an instance, plus ``overrides`` (None ones ignored),
    then ``validate()``d.

    Raises:
        InputError: unknown fields (named, with ``what`` saying which configuration), or invalid values.
    """
    base = dataclasses.asdict(conf) if isinstance(conf, cls) else dict(conf or {})
    base.update({k: v for k, v in overrides.items() if v is not None})
    error = unknown_fields(what, base, (f.name for f in dataclasses.fields(cls)))
    if error:
        raise error
    out = cls(**base)
    out.validate()
    return out


def check_nested(field: str, resolve: Callable[[Any], Any], value: Any) -> None:
    """Resolve a nested conf (a feature / segmenter / encoder preset or dict) now, so that a typo in it stops the
    configuration's construction, not a later stage.

    Raises:
        InputError: naming ``field`` and the problem.
    """
    try:
        resolve(value)
    except (ValueError, TypeError) as e:  # InputError is a ValueError too
        raise InputError(f"{field}: {e}") from None


# --- the command line ------------------------------------------------------------------------------------------
def parse_value(text: str) -> Any:
    """A ``--set`` value: a JSON or Python literal where it is one (numbers, lists, true / false / null, None),
    else the text itself (``features=sift``)."""
    for parse in (json.loads, ast.literal_eval):
        try:
            return parse(text)
        except (ValueError, SyntaxError):
            pass
    return text


def parse_assignments(items: Sequence[str] | None) -> dict[str, Any]:
    """``--set`` items ``field=value`` as a dict; a dotted field nests (``icomma.steps=[60,30]`` ->
    ``{"icomma": {"steps": [60, 30]}}``).

    Raises:
        InputError: an item without ``=``.
    """
    out: dict[str, Any] = {}
    for item in items or ():
        field, sep, value = item.partition("=")
        if not sep or not field.strip():
            raise InputError(f"--set expects field=value, got {item!r}")
        *parents, leaf = field.strip().split(".")
        node = out
        for parent in parents:
            node = node.setdefault(parent, {})
            if not isinstance(node, dict):
                raise InputError(f"--set {field}: {parent} is set to a value and used as a group")
        node[leaf] = parse_value(value.strip())
    return out


def merge(base: Mapping[str, Any], overrides: Mapping[str, Any]) -> dict[str, Any]:
    """``base`` with ``overrides``, dicts merged key by key (a nested conf keeps its other fields)."""
    out = dict(base)
    for key, value in overrides.items():
        out[key] = merge(out[key], value) if isinstance(value, dict) and isinstance(out.get(key), dict) else value
    return out


def read_conf_arg(value: str | None, presets: Iterable[str]) -> dict[str, Any]:
    """``--conf``: a preset name (``{"preset": name}``) or a JSON file of fields (optionally with ``"preset"``);
    None: ``{}``.

    Raises:
        InputError: neither a preset nor a readable JSON object.
    """
    presets = sorted(presets)
    if value is None:
        return {}
    if value in presets:
        return {"preset": value}
    path = Path(value)
    if not path.is_file():
        raise InputError(f"--conf {value!r} is neither a preset ({', '.join(presets)}) nor a JSON file")
    try:
        conf = json.loads(path.read_text())
    except json.JSONDecodeError as e:
        raise InputError(f"not valid JSON: {e}", path)
    if not isinstance(conf, dict):
        raise InputError("a conf file holds a JSON object of fields", path)
    return conf


def add_conf_arguments(parser: argparse.ArgumentParser, presets: Iterable[str]) -> None:
    """``--conf PRESET_OR_JSON`` and ``--set field=value`` (repeatable)."""
    parser.add_argument("--conf", metavar="PRESET_OR_JSON", help=f"a preset ({', '.join(sorted(presets))}) or a "
                        "JSON file of conf fields (with an optional \"preset\" to start from)")
    parser.add_argument("--set", dest="assignments", action="append", metavar="FIELD=VALUE", default=[],
                        help="override one conf field, e.g. --set topk=3 --set icomma.steps=[60,30] (repeatable)")


def conf_from_args(args: argparse.Namespace, presets: Iterable[str]) -> dict[str, Any]:
    """The conf dict that ``--conf`` and ``--set`` say: the preset / file's fields, then the assignments."""
    return merge(read_conf_arg(args.conf, presets), parse_assignments(args.assignments))


# --- printing -----------------------------------------------------------------------------------------------------
def field_docs(cls: type) -> dict[str, str]:
    """Each field's comment in the dataclass's source (``name: type = default  # comment``)."""
    try:
        source = inspect.getsource(cls)
    except (OSError, TypeError):
        return {}
    docs = {}
    for match in re.finditer(r"^\s+(\w+): [^=\n]+=[^#\n]*#\s*(.+)$", source, re.M):
        docs[match.group(1)] = match.group(2).strip()
    return docs


def describe(conf: Any, prefix: str = "") -> list[str]:
    """``field = value  # doc`` lines of a conf dataclass, nested dataclasses as ``group.field``."""
    docs = field_docs(type(conf))
    lines = []
    for f in dataclasses.fields(conf):
        value = getattr(conf, f.name)
        if dataclasses.is_dataclass(value):
            lines += describe(value, f"{prefix}{f.name}.")
            continue
        doc = docs.get(f.name)
        lines.append(f"{prefix}{f.name} = {json.dumps(value, default=str)}" + (f"  # {doc}" if doc else ""))
    return lines
