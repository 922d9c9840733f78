"""The one error tree of trajgen, raised outside jit (inside jit, failure is a status value).

    TrajgenError
     ├── InvalidRequest      bad input: names the field (and row / column for tables)
     │    └── InputFileError a goal or LUT file that cannot be read or parsed
     ├── PayloadTooLarge     a request body or message over the size limit
     ├── Overloaded          queue full, or the request cannot meet its deadline (retry later)
     ├── DeadlineExceeded    the deadline passed while the request waited
     ├── NotReady            not ready yet (loading, compiling) or draining on shutdown
     ├── Unauthenticated     missing or wrong token when auth is on
     ├── ModelFileError      a model file that is missing, truncated, corrupt or mismatched
     └── StartupError        the service cannot start: a port in use, an unwritable compile cache

The transports map each class to a status through one table (DESIGN.md section 3).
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


class PayloadTooLarge(TrajgenError):
    """A request body or message larger than the configured limit."""


class Overloaded(TrajgenError):
    """The queue is full or the request cannot be served before its deadline; retry later."""

    def __init__(self, message: str, *, retry_after_s: float) -> None:
        super().__init__(message)
        self.retry_after_s = retry_after_s


class DeadlineExceeded(TrajgenError):
    """The request's deadline passed while it was queued; it was dropped before running."""


class NotReady(TrajgenError):
    """The service is not ready (model loading or compiling) or is draining for shutdown."""


class Unauthenticated(TrajgenError):
    """A missing or wrong bearer token while authentication is on."""


class ModelFileError(TrajgenError):
    """A model file that is missing, truncated, corrupt or does not match its description."""


class StartupError(TrajgenError):
    """The service cannot start (a port in use, an unwritable compile cache); nothing is served."""
