"""The one exception tree of the client, and how HTTP and gRPC answers map onto it.

    TrajgenClientError       any failure of a call; `http_status` / `grpc_code` say what came back
     ├── InvalidRequest      400 / INVALID_ARGUMENT: `field` names the input ("goals[0].theta")
     ├── Unauthenticated     401 / UNAUTHENTICATED: token missing or wrong
     ├── PayloadTooLarge     413 / RESOURCE_EXHAUSTED without retry-after-ms
     ├── Overloaded          429 / RESOURCE_EXHAUSTED with retry-after: `retry_after_s`   retried
     ├── Unavailable         503 / UNAVAILABLE, or unreachable (warming, draining, down)   retried
     ├── DeadlineExceeded    504 / DEADLINE_EXCEEDED, or no answer before the caller's deadline
     └── ServerError         500 / INTERNAL, and any other answer the table does not know

The mapping mirrors the server's ERROR_TABLE (trajgen.transports.errors); `ERROR_TABLE` below is
its client side, and both reverse lookups are built from it.
"""

from __future__ import annotations

import email.utils
import time
from typing import Any, ClassVar

import grpc
import httpx


class TrajgenClientError(Exception):
    """A call that failed; the subclass says how.

    Attributes:
      field: the request field at fault, e.g. "goals[0].theta" (InvalidRequest), else None.
      retry_after_s: the server's hint of when to try again (Overloaded, maybe Unavailable).
      http_status: the REST status, or None (gRPC, or no answer).
      grpc_code: the gRPC status code, or None (REST, or no answer).
    """

    retryable: ClassVar[bool] = False

    def __init__(self, message: str, *, field: str | None = None,
                 retry_after_s: float | None = None, http_status: int | None = None,
                 grpc_code: grpc.StatusCode | None = None) -> None:
        super().__init__(message)
        self.field = field
        self.retry_after_s = retry_after_s
        self.http_status = http_status
        self.grpc_code = grpc_code


class InvalidRequest(TrajgenClientError, ValueError):
    """Malformed or out-of-range input; `field` names it. Never retried."""


class Unauthenticated(TrajgenClientError):
    """The bearer token is missing or wrong while the service has auth on. Never retried."""


class PayloadTooLarge(TrajgenClientError):
    """The request is over the service's body or message size limit. Never retried."""


class Overloaded(TrajgenClientError):
    """The service's queue is full; retried after at least `retry_after_s`."""

    retryable = True


class Unavailable(TrajgenClientError):
    """The service is warming up, draining, or cannot be reached; retried with backoff."""

    retryable = True


class DeadlineExceeded(TrajgenClientError):
    """The caller's deadline passed (queued on the server, or waiting for it). Never retried."""


class ServerError(TrajgenClientError):
    """A server bug (500 / INTERNAL) or an answer this client does not understand."""


ERROR_TABLE: dict[type[TrajgenClientError], tuple[int, grpc.StatusCode]] = {
    InvalidRequest: (400, grpc.StatusCode.INVALID_ARGUMENT),
    Unauthenticated: (401, grpc.StatusCode.UNAUTHENTICATED),
    PayloadTooLarge: (413, grpc.StatusCode.RESOURCE_EXHAUSTED),
    Overloaded: (429, grpc.StatusCode.RESOURCE_EXHAUSTED),
    Unavailable: (503, grpc.StatusCode.UNAVAILABLE),
    DeadlineExceeded: (504, grpc.StatusCode.DEADLINE_EXCEEDED),
    ServerError: (500, grpc.StatusCode.INTERNAL),
}
_BY_HTTP_STATUS = {status: cls for cls, (status, _) in ERROR_TABLE.items()}
# RESOURCE_EXHAUSTED means both "overloaded" and "message too large"; only the first carries
# retry-after-ms, and that decides (see from_grpc). The table's later row wins here: Overloaded.
_BY_GRPC_CODE = {code: cls for cls, (_, code) in ERROR_TABLE.items()}


def from_http(response: httpx.Response) -> TrajgenClientError:
    """The exception for an error response (an RFC 9457 problem document, or anything else)."""
    status = response.status_code
    problem = _problem(response)
    cls = _BY_HTTP_STATUS.get(status) or (ServerError if status >= 500 else TrajgenClientError)
    detail = problem.get("detail") or response.reason_phrase or "error"
    return cls(f"HTTP {status}: {detail}", field=problem.get("field"), http_status=status,
               retry_after_s=retry_after_seconds(response.headers.get("retry-after")))


def from_grpc(error: grpc.RpcError) -> TrajgenClientError:
    """The exception for a failed RPC (sync `grpc.RpcError` or `grpc.aio.AioRpcError`)."""
    code = error.code() if callable(getattr(error, "code", None)) else None
    details = error.details() if callable(getattr(error, "details", None)) else str(error)
    metadata = _metadata(error)
    retry_ms = _float(metadata.get("retry-after-ms"))
    retry_after_s = None if retry_ms is None else max(0.0, retry_ms / 1e3)
    cls = _BY_GRPC_CODE.get(code, ServerError)
    if cls is Overloaded and retry_after_s is None:
        cls = PayloadTooLarge
    name = code.name if code is not None else "UNKNOWN"
    return cls(f"{name}: {details}", field=metadata.get("trajgen-field") or None,
               retry_after_s=retry_after_s, grpc_code=code)


def from_httpx(error: httpx.TransportError) -> TrajgenClientError:
    """No HTTP answer: a timeout is the caller's deadline, anything else an unreachable service."""
    if isinstance(error, httpx.TimeoutException):
        return DeadlineExceeded(f"no answer before the deadline ({type(error).__name__})")
    return Unavailable(f"cannot reach the service: {type(error).__name__}: {error}")


def retry_after_seconds(value: str | None) -> float | None:
    """A Retry-After header (delay-seconds or an HTTP-date, RFC 9110) in seconds from now."""
    if value is None:
        return None
    seconds = _float(value)
    if seconds is not None:
        return max(0.0, seconds)
    try:
        when = email.utils.parsedate_to_datetime(value)
    except (TypeError, ValueError):
        return None
    return max(0.0, when.timestamp() - time.time())


def _problem(response: httpx.Response) -> dict[str, Any]:
    try:
        body = response.json()
    except ValueError:
        return {}
    return body if isinstance(body, dict) else {}


def _metadata(error: Any) -> dict[str, str]:
    try:
        pairs = error.trailing_metadata() or ()
    except Exception:  # noqa: BLE001 - some RpcErrors (channel closed) carry no call
        return {}
    return {k: v.decode() if isinstance(v, bytes) else str(v) for k, v in pairs}


def _float(value: Any) -> float | None:
    try:
        return float(value)
    except (TypeError, ValueError):
        return None
