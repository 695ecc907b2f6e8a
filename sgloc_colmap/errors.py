"""User-facing errors: one line that names the file (and line) and the problem."""

from __future__ import annotations

from pathlib import Path


class InputError(ValueError):
    """Bad input supplied by the user; the CLI prints it as one line, without a traceback."""

    def __init__(self, problem: str, path: str | Path | None = None, line: int | None = None):
        self.problem = problem
        self.path = None if path is None else Path(path)
        self.line = line
        where = ""
        if path is not None:
            where = f"{path}:{line}: " if line is not None else f"{path}: "
        super().__init__(where + problem)


def user_checkpoint(path: str | Path | None, name: str, usage: str) -> Path:
    """The weights file a user supplied for an optional model (SAM, CLIP, a point-cloud encoder), checked before
    its package is imported or the model built.

    Raises:
        InputError: no path (the message is ``usage``: how to give one), or no such file.
    """
    if path is None:
        raise InputError(usage)
    if not Path(path).is_file():
        raise InputError(f"{name} checkpoint not found", path)
    return Path(path)
