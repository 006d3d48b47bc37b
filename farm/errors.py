"""Errors that name what is wrong, so an operator can fix the input and re-queue."""

from __future__ import annotations

from pathlib import Path


class FarmError(Exception):
    """Base of the project's own errors."""


class DataError(FarmError):
    """Malformed input data: names the file, the key and what was expected.

    A job that hits one fails at once (no retry): the same input fails the same way.
    """

    def __init__(self, file: str | Path, key: str | None, expected: str, got: str | None = None):
        self.file = str(file)
        self.key = key
        self.expected = expected
        self.got = got
        where = f"{self.file}" + (f", key {key!r}" if key else "")
        msg = f"{where}: expected {expected}"
        if got is not None:
            msg += f", got {got}"
        super().__init__(msg)


class SettingsError(FarmError):
    """A setting or command-line value that cannot be used."""


class StorageError(FarmError):
    """An output file or the output root could not be read or written (an
    infrastructure fault: the same job on another attempt, or after the disk or the
    store is back, can succeed)."""
