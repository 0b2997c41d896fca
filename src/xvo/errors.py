"""Exceptions for user mistakes: the CLI prints their message on one line and exits with 2."""

from __future__ import annotations

from pathlib import Path


class XvoError(Exception):
    """A problem with the user's input or configuration (not a bug in xvo)."""


class InputError(XvoError, ValueError):
    """A file or argument that does not hold what was expected.

    >>> str(InputError("expected 12 numbers, found 11", path="00.txt", line=3))
    '00.txt:3: expected 12 numbers, found 11'
    """

    def __init__(self, message: str, path: str | Path | None = None, line: int | None = None):
        self.path = None if path is None else str(path)
        self.line = line
        where = ""
        if self.path is not None:
            where = self.path if line is None else f"{self.path}:{line}"
            where += ": "
        super().__init__(where + message)


class MissingFileError(XvoError, FileNotFoundError):
    """A required file (data, weights, configuration) is absent; the message says how to get it."""
