"""One error table for both transports (DESIGN.md section 3): exception class -> statuses.

Lookup walks the exception's MRO (Starlette's handler lookup), so a subclass such as
InputFileError gets its parent's row; anything unmapped is a bug: INTERNAL / 500.
"""

from __future__ import annotations

import http
from typing import Any, NamedTuple

import grpc

from trajgen.errors import (
    DeadlineExceeded,
    InvalidRequest,
    NotReady,
    Overloaded,
    PayloadTooLarge,
    TrajgenError,
    Unauthenticated,
)


class ErrorRow(NamedTuple):
    """How one error class surfaces: gRPC code, HTTP status, problem title."""

    grpc_code: grpc.StatusCode
    http_status: int
    title: str


ERROR_TABLE: dict[type[BaseException], ErrorRow] = {
    InvalidRequest: ErrorRow(grpc.StatusCode.INVALID_ARGUMENT, 400, "Invalid request"),
    PayloadTooLarge: ErrorRow(grpc.StatusCode.RESOURCE_EXHAUSTED, 413, "Payload too large"),
    Overloaded: ErrorRow(grpc.StatusCode.RESOURCE_EXHAUSTED, 429, "Overloaded"),
    DeadlineExceeded: ErrorRow(grpc.StatusCode.DEADLINE_EXCEEDED, 504, "Deadline exceeded"),
    NotReady: ErrorRow(grpc.StatusCode.UNAVAILABLE, 503, "Not ready"),
    Unauthenticated: ErrorRow(grpc.StatusCode.UNAUTHENTICATED, 401, "Unauthenticated"),
}
INTERNAL = ErrorRow(grpc.StatusCode.INTERNAL, 500, "Internal error")
PROBLEM_CONTENT_TYPE = "application/problem+json"


def lookup(exc: BaseException) -> ErrorRow:
    """The row of the most specific class in the table that `exc` is an instance of."""
    for cls in type(exc).__mro__:
        row = ERROR_TABLE.get(cls)
        if row is not None:
            return row
    return INTERNAL


def problem(status: int, detail: str, *, field: str | None = None,
            title: str | None = None) -> dict[str, Any]:
    """An RFC 9457 problem document."""
    title = title or http.HTTPStatus(status).phrase
    slug = title.lower().replace(" ", "-")
    return {"type": f"urn:trajgen:problem:{slug}", "title": title, "status": status,
            "detail": detail, "field": field}


def problem_for(exc: BaseException) -> dict[str, Any]:
    """The problem document of an exception (a bug reveals no internals)."""
    row = lookup(exc)
    if row is INTERNAL or not isinstance(exc, TrajgenError):
        return problem(500, "internal error", title=INTERNAL.title)
    return problem(row.http_status, str(exc), field=getattr(exc, "field", None), title=row.title)


def field_path(loc: tuple[Any, ...]) -> str:
    """A pydantic error location as a field path: ("goals", 0, "x") -> "goals[0].x"."""
    out = ""
    for part in loc:
        if isinstance(part, int):
            out += f"[{part}]"
        else:
            out += ("." if out else "") + str(part)
    return out or "body"
