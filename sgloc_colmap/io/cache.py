"""Entries of the on-disk caches (photo features, render views): one ``.npz`` per entry with the version it was
made for, written atomically and read back only for that version."""

from __future__ import annotations

import io
import zipfile
from collections.abc import Mapping
from pathlib import Path

import numpy as np

from .. import logger
from .hloc_files import atomic_write


def folder_stamp(folder: str | Path) -> list[tuple[str, int, int]]:
    """(name, size, modification time in ns) of each file directly in ``folder``, sorted by name: what a cache
    made from the folder's files is versioned by (a replaced file changes its size or time)."""
    return sorted((f.name, f.stat().st_size, f.stat().st_mtime_ns) for f in Path(folder).iterdir() if f.is_file())


def read_entry(path: str | Path, version: str) -> dict[str, np.ndarray] | None:
    """The arrays of the entry at ``path`` when it was made for ``version``; None when it is missing, stale or
    damaged (then made again by the caller)."""
    try:
        with np.load(path) as f:
            return {name: f[name] for name in f.files} if str(f["version"]) == version else None
    except FileNotFoundError:
        return None
    except (OSError, ValueError, KeyError, EOFError, zipfile.BadZipFile) as e:
        logger.debug(f"cache entry {path} unreadable ({e}): made again")
        return None


def write_entry(path: str | Path, version: str, arrays: Mapping[str, np.ndarray]) -> None:
    """Write the entry at ``path`` (replacing one of another version). Raises OSError where it cannot be written."""
    buffer = io.BytesIO()
    np.savez(buffer, version=np.array(version), **arrays)
    atomic_write(path, buffer.getvalue())
