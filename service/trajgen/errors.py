"""The one error tree of trajgen, raised outside jit (inside jit, failure is a status value).

    TrajgenError
     ├── InvalidRequest      bad input: names the field (and row / column for tables)
     │    └── InputFileError a goal or LUT file that cannot be read or parsed
     └── ModelFileError      a model file that is missing, truncated, corrupt or mismatched
"""

from __future__ import annotations


class TrajgenError(Exception):
    """Base class of every error trajgen raises on purpose."""


class InvalidRequest(TrajgenError, ValueError):
    """Input that is malformed or out of range; `field` names what is wrong."""

    def __init__(self, message: str, *, field: str | None = None) -> None:
        super().__init__(message)
        self.field = field


class InputFileError(InvalidRequest):
    """A file that cannot be read or parsed; the message names path, row and column."""


class ModelFileError(TrajgenError):
    """A model file that is missing, truncated, corrupt or does not match its description."""
