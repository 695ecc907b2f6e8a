"""Typed configurations: dataclasses built from a dict of fields, with overrides and one error for typos."""

from __future__ import annotations

import dataclasses
from collections.abc import Mapping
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
