"""Typed configurations: dataclasses built from a dict of fields, with overrides and one error for typos; the
command line's ``--conf PRESET_OR_JSON`` and ``--set field=value``, and a printout of a resolved conf.

Every field carries its documentation (:func:`doc_field`), which :func:`describe` prints. A conf class may map old
field names to new ones (``renamed``: old -> new, the new one a dotted path into a section, e.g.
``"pnp_iterations": "pnp.iterations"``) and name options that were removed (``removed``: name -> the value whose
behaviour remains); both are still accepted, with a warning. Named registries of plain dict confs (segmenters,
instance encoders) resolve through :func:`resolve_named`, with the same errors."""

from __future__ import annotations

import argparse
import ast
import copy
import dataclasses
import difflib
import json
import textwrap
import types
import typing
from collections.abc import Callable, Iterable, Mapping, Sequence
from pathlib import Path
from typing import Any, ClassVar, TypeVar

from . import logger
from .errors import InputError

Conf = TypeVar("Conf")


def unknown_fields(what: str, given: Iterable[str], valid: Iterable[str],
                   aliases: Mapping[str, str] | None = None) -> InputError | None:
    """The error for field names that ``valid`` does not hold, each with its closest valid name (an old name of
    ``aliases``, old -> new, hints its new one); None if all are."""
    valid, aliases = sorted(valid), dict(aliases or {})
    unknown = sorted(set(given) - set(valid))
    if not unknown:
        return None
    parts = []
    for name in unknown:
        close = difflib.get_close_matches(name, [*valid, *aliases], n=1, cutoff=0.5)
        hint = aliases.get(close[0], close[0]) if close else None
        parts.append(f"{name!r}" + (f" (did you mean {hint!r}?)" if hint else ""))
    return InputError(f"unknown {what} option(s): {', '.join(parts)}")


def unknown_name(what: str, name: Any, valid: Iterable[str]) -> InputError:
    """The error for a name that is not one of ``valid`` (a preset, a class), with the closest one and all."""
    valid = sorted(valid)
    close = difflib.get_close_matches(str(name), valid, n=1, cutoff=0.5)
    hint = f" (did you mean {close[0]!r}?)" if close else ""
    return InputError(f"unknown {what} {name!r}{hint}; valid: {', '.join(valid)}")


def doc_field(default: Any = dataclasses.MISSING, doc: str = "", *,
              factory: Callable[[], Any] | None = None) -> Any:
    """A dataclass field with its documentation (``metadata["doc"]``, printed by :func:`describe`): a ``default``
    value, or a ``factory`` (a section: its conf class)."""
    if factory is not None:
        return dataclasses.field(default_factory=factory, metadata={"doc": doc})
    return dataclasses.field(default=default, metadata={"doc": doc})


class RenamedFields:
    """A conf class's old field names (``renamed``: old -> new dotted path) also read as attributes, with a warning
    once per name: code written against the old names keeps working."""

    renamed: ClassVar[dict[str, str]] = {}

    def __getattr__(self, name: str) -> Any:
        new = type(self).renamed.get(name) if not name.startswith("_") else None
        if new is None or new.split(".")[0] == name:
            raise AttributeError(f"{type(self).__name__!r} object has no attribute {name!r}")
        if (type(self), name) not in _WARNED:
            _WARNED.add((type(self), name))
            logger.warning(f"{type(self).__name__}.{name} is now .{new}")
        value: Any = self
        for part in new.split("."):
            value = getattr(value, part)
        return value


_WARNED: set[tuple[type, str]] = set()


def build_conf(cls: type[Conf], conf: Conf | str | Mapping[str, Any] | None = None,
               overrides: Mapping[str, Any] | None = None, *, what: str,
               presets: Mapping[str, Mapping[str, Any]] | None = None, default: str | None = None) -> Conf:
    """The one way every stage's conf is made: ``cls`` from None (the ``default`` preset, else the dataclass's
    defaults), a preset name of ``presets``, a dict of fields (its ``"preset"`` picks the base) or an instance; then
    ``overrides`` (None ones ignored, so that unset CLI options keep the preset's values). Nested dataclass fields
    (sections) take a dict of their own fields; a renamed field (``cls.renamed``: old -> new, the new one maybe a
    dotted path into a section) is still accepted, with a warning, and so is a removed option
    (``cls.removed``: name -> the value whose behaviour remains) given that value. Every field is checked against
    its annotation, then ``validate()`` checks the ranges.

    Raises:
        InputError: an unknown preset or field (named, with the closest valid name), a value of the wrong type, or
            one that ``validate()`` refuses; ``what`` says which configuration.
    """
    presets = presets or {}
    if isinstance(conf, cls):
        fields = dataclasses.asdict(conf)
    elif conf is None or isinstance(conf, str):
        fields = canonical_fields(cls, preset_fields(what, conf or default, presets), what)
    elif isinstance(conf, Mapping):
        fields = dict(conf)
        preset = fields.pop("preset", default)
        fields = merge(canonical_fields(cls, preset_fields(what, preset, presets), what),
                       canonical_fields(cls, fields, what))
    else:
        raise InputError(f"a {what} conf is a preset name, a dict of fields or a {cls.__name__}, "
                         f"not {type(conf).__name__}")
    overrides = {k: v for k, v in (overrides or {}).items() if v is not None}
    fields = merge(fields, canonical_fields(cls, overrides, what))
    out = _instantiate(cls, fields, what)
    out.validate()
    return out


def preset_fields(what: str, name: str | None, presets: Mapping[str, Mapping[str, Any]]) -> dict[str, Any]:
    """A copy of preset ``name``'s fields ({} for None).

    Raises:
        InputError: an unknown name, with the valid ones.
    """
    if name is None:
        return {}
    if name not in presets:
        raise unknown_name(f"{what} preset", name, presets)
    return copy.deepcopy(dict(presets[name]))


def canonical_fields(cls: type, fields: Mapping[str, Any], what: str, warn: bool = True) -> dict[str, Any]:
    """``fields`` under their current names: the names that ``cls.renamed`` maps (old -> new) moved to the new ones
    (a dotted new name into its section's dict; an old name that is now a section's moves there only with a value
    that is not a dict), the options of ``cls.removed`` left out, sections' dicts likewise (each with a warning).

    Raises:
        InputError: a removed option given another value than the one whose behaviour remains.
    """
    renamed: Mapping[str, str] = getattr(cls, "renamed", {})
    removed: Mapping[str, Any] = getattr(cls, "removed", {})
    hints = typing.get_type_hints(cls) if dataclasses.is_dataclass(cls) else {}
    out: dict[str, Any] = {}
    for name, value in fields.items():
        if name in removed:
            if value != removed[name]:
                raise InputError(f"{what} option {name!r} was removed: only {name}={removed[name]!r} remains")
            if warn:
                logger.warning(f"{what} option {name!r} was removed; its value {value!r} is the default, ignored")
            continue
        section = hints.get(name)
        is_section = dataclasses.is_dataclass(section)
        if is_section and isinstance(value, Mapping):
            out = merge(out, {name: canonical_fields(section, value, f"{what} {name}", warn)})
        elif name in renamed and (section is None or is_section and not isinstance(value, section)):
            if warn:
                logger.warning(f"{what} option {name!r} is now {renamed[name]!r}")
            *parents, leaf = renamed[name].split(".")
            nested: dict[str, Any] = {leaf: value}
            for parent in reversed(parents):
                nested = {parent: nested}
            out = merge(out, nested)
        else:
            out[name] = value
    return out


renamed_fields = canonical_fields  # checkpoints read their confs' fields through it (mapping.trainer)


def _instantiate(cls: type[Conf], fields: Mapping[str, Any], what: str) -> Conf:
    error = unknown_fields(what, fields, (f.name for f in dataclasses.fields(cls)), getattr(cls, "renamed", {}))
    if error:
        raise error
    hints = typing.get_type_hints(cls)
    values = {}
    for name, value in fields.items():
        hint = hints[name]
        if dataclasses.is_dataclass(hint):  # a nested conf: its own fields, checked the same way
            value = value if isinstance(value, hint) else _instantiate(
                hint, value if isinstance(value, Mapping) else _type_error(what, name, hint, value), f"{what} {name}")
        else:
            value = _checked(value, hint, lambda: _type_error(what, name, hint, value))
        values[name] = value
    return cls(**values)


def _type_error(what: str, name: str, hint: Any, value: Any) -> Any:
    expected = getattr(hint, "__name__", None) or str(hint).replace("typing.", "")
    raise InputError(f"{what} option {name!r} expects {expected}, got {value!r}")


def _checked(value: Any, hint: Any, fail: Callable[[], Any]) -> Any:
    """``value`` as annotation ``hint`` wants it (lists as tuples, ints as floats), or ``fail()``."""
    origin, args = typing.get_origin(hint), typing.get_args(hint)
    if hint is Any:
        return value
    if origin in (typing.Union, types.UnionType):
        for option in args:
            try:
                return _checked(value, option, _Mismatch.raise_)
            except _Mismatch:
                pass
        return fail()
    if hint is type(None):
        return value if value is None else fail()
    if hint is bool:
        return value if isinstance(value, bool) else fail()
    if hint is int:
        return value if isinstance(value, int) and not isinstance(value, bool) else fail()
    if hint is float:
        return float(value) if isinstance(value, (int, float)) and not isinstance(value, bool) else fail()
    if hint is str:
        return value if isinstance(value, str) else fail()
    if origin is tuple or hint is tuple:
        if not isinstance(value, (list, tuple)):
            return fail()
        item = args[0] if args else Any
        return tuple(_checked(v, item, fail) for v in value)
    if origin in (list, dict) or hint in (list, dict):
        return value if isinstance(value, origin or hint) else fail()
    return value


class _Mismatch(Exception):
    @staticmethod
    def raise_() -> Any:
        raise _Mismatch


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


def resolve_named(what: str, conf: str | Mapping[str, Any] | None, registry: Mapping[str, Mapping[str, Any]],
                  default: str) -> dict[str, Any]:
    """The full conf of one entry of a registry of named dict confs (``{"name": ..., entries}``: segmenters,
    instance encoders): its name (None: ``default``), or a dict naming it with ``"name"`` (default ``default``)
    and overriding its entries.

    Raises:
        InputError: an unknown name or entry (with the closest valid one), a conf neither a name nor a dict.
    """
    if conf is None or isinstance(conf, str):
        overrides: dict[str, Any] = {"name": conf or default}
    elif isinstance(conf, Mapping):
        overrides = dict(conf)
    else:
        raise InputError(f"a {what} conf is a preset name or a dict, not {type(conf).__name__}")
    name = overrides.get("name", default)
    entries = preset_fields(what, name, registry)
    error = unknown_fields(f"{what} {name!r}", overrides, entries)
    if error:
        raise error
    return {**entries, **overrides}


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
    """Each field's documentation (:func:`doc_field`), by name."""
    return {f.name: f.metadata.get("doc", "") for f in dataclasses.fields(cls)}


def describe(conf: Any, prefix: str = "") -> list[str]:
    """``field = value  # doc`` lines of a conf dataclass, each doc whole (wrapped onto further ``#`` lines); a
    section's fields as ``section.field``, after a ``# section: doc`` line."""
    lines = []
    for f in dataclasses.fields(conf):
        value, doc = getattr(conf, f.name), f.metadata.get("doc", "")
        if dataclasses.is_dataclass(value):
            lines += textwrap.wrap(f"{prefix}{f.name}: {doc}", LINE_WIDTH, initial_indent="# ",
                                   subsequent_indent="#   ", break_on_hyphens=False)
            lines += describe(value, f"{prefix}{f.name}.")
            continue
        head = f"{prefix}{f.name} = {json.dumps(value, default=str)}"
        lines += _commented(head, doc) if doc else [head]
    return lines


LINE_WIDTH = 118


def _commented(head: str, doc: str) -> list[str]:
    """``head  # doc``, the doc wrapped onto ``#`` lines under its first one (under a long head: indented by 4)."""
    column = len(head) + 2 if len(head) <= 48 else 4
    wrapped = textwrap.wrap(doc, max(40, LINE_WIDTH - column - 2), break_on_hyphens=False)
    first, rest = (wrapped[0], wrapped[1:]) if len(head) <= 48 else ("", wrapped)
    return [f"{head}  # {first}".rstrip(), *(f"{' ' * column}# {line}" for line in rest)]


def check_threads(threads: int | str | None, name: str) -> None:
    """Raise InputError unless ``threads`` is a thread count a conf can hold: an int >= 1, "auto" or None."""
    if threads is not None and threads != "auto" and not (isinstance(threads, int) and threads >= 1):
        raise InputError(f"{name} must be an int >= 1, 'auto' or None, got {threads!r}")
