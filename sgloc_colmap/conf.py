"""Typed configurations: dataclasses built from a dict of fields, with overrides and one error for typos."""

from __future__ import annotations

import dataclasses
from collections.abc import Callable, Mapping
from typing import Any, TypeVar

from .errors import InputError

Conf = TypeVar("Conf")


def make_dataclass_conf(cls: type[Conf], conf: Conf | Mapping[str, Any] | None, overrides: Mapping[str, Any],
                        what: str) -> Conf:
    """``cls`` from None (its defaults), a dict of fields or an instance, plus ``overrides`` (None ones ignored),
    then ``validate()``d.

    Raises:
        InputError: unknown fields (named, with ``what`` saying which configuration), or invalid values.
    """
    base = dataclasses.asdict(conf) if isinstance(conf, cls) else dict(conf or {})
    base.update({k: v for k, v in overrides.items() if v is not None})
    unknown = sorted(set(base) - {f.name for f in dataclasses.fields(cls)})
    if unknown:
        raise InputError(f"unknown {what} option(s): {', '.join(unknown)}")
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
    except InputError as e:
        raise InputError(f"{field}: {e}") from None
    except (ValueError, TypeError) as e:
        raise InputError(f"{field}: {e}") from None
