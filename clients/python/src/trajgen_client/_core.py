"""The transport-neutral core: an `Operation` says, without doing any I/O, what a call sends over
REST and over gRPC and how each answer decodes; `run_sync` / `run_async` drive its attempts.

All four clients build their calls here, so encoding, decoding, deadlines and retries exist once;
a client only sends one attempt (`_once`).
"""

from __future__ import annotations

import asyncio
import json
import operator
import time
from collections.abc import Awaitable, Callable, Sequence
from dataclasses import dataclass
from typing import Any, Generic, TypeVar

import httpx
import numpy as np
from google.protobuf import json_format

from trajgen_client._config import MAX_TIMEOUT_MS, RetryPolicy
from trajgen_client._errors import DeadlineExceeded, InvalidRequest, ServerError, TrajgenClientError
from trajgen_client._proto.trajgen.v1 import trajgen_pb2 as pb
from trajgen_client._types import GOAL_COLUMNS, GenerateResult, ModelRef, Priority, Timing, Vehicle

try:  # optional (`pip install trajgen-client[orjson]`): several times faster for big bodies
    import orjson
except ImportError:  # pragma: no cover - depends on the environment
    orjson = None

T = TypeVar("T")
PROTOBUF = "application/x-protobuf"
JSON = "application/json"
_PRIORITY = {None: pb.PRIORITY_UNSPECIFIED, "realtime": pb.PRIORITY_REALTIME,
             "bulk": pb.PRIORITY_BULK}


@dataclass(frozen=True)
class Operation(Generic[T]):
    """One logical call, without I/O.

    The body and message builders take the attempt's `timeout_ms` (what is left of the caller's
    deadline, capped at the server's limit), so the server drops the work when the caller stops
    waiting, and a retried request carries a shorter deadline than the first.

    Attributes:
      deadline_s: the caller's time for all attempts together, seconds.
      http_method, http_path, http_accept: the REST request line and Accept header.
      http_body: timeout_ms -> JSON-ready body, or None (GET).
      http_decode: a 2xx httpx.Response -> T.
      grpc_method: the TrajectoryService method name.
      grpc_request: timeout_ms -> request message.
      grpc_decode: response message -> T.
    """

    deadline_s: float
    http_method: str
    http_path: str
    http_accept: str
    http_body: Callable[[float], Any] | None
    http_decode: Callable[[httpx.Response], T]
    grpc_method: str
    grpc_request: Callable[[float], Any]
    grpc_decode: Callable[[Any], T]

    def content(self, timeout_s: float) -> bytes | None:
        """The REST body of an attempt with `timeout_s` left (None for a GET)."""
        return None if self.http_body is None else dumps(self.http_body(_field_ms(timeout_s)))

    def message(self, timeout_s: float) -> Any:
        """The gRPC request of an attempt with `timeout_s` left."""
        return self.grpc_request(_field_ms(timeout_s))


def _field_ms(timeout_s: float) -> float:
    return min(timeout_s * 1e3, MAX_TIMEOUT_MS)


# ------------------------------------------------------------------------------ attempts


class Attempts:
    """The attempts of one call: time left, and whether and how long to wait after a failure."""

    def __init__(self, policy: RetryPolicy, deadline_s: float) -> None:
        self.policy = policy
        self.deadline = time.monotonic() + deadline_s
        self.made = 0

    def next_timeout_s(self) -> float:
        """Seconds left for the next attempt; DeadlineExceeded when nothing is left."""
        left = self.deadline - time.monotonic()
        if left <= 0:
            raise DeadlineExceeded(f"the deadline passed after {self.made} attempt(s)")
        self.made += 1
        return left

    def delay_s(self, error: TrajgenClientError) -> float | None:
        """Seconds to wait before trying again, or None: give up and raise `error`."""
        if not error.retryable or self.made >= self.policy.max_attempts:
            return None
        delay = self.policy.backoff_s(self.made, retry_after_s=error.retry_after_s)
        if time.monotonic() + delay >= self.deadline:  # the next attempt could not finish in time
            return None
        return delay


def run_sync(policy: RetryPolicy, op: Operation[T],
             once: Callable[[Operation[T], float], T]) -> T:
    """`once(op, timeout_s)` until it succeeds or `Attempts` gives up (then its error is raised)."""
    attempts = Attempts(policy, op.deadline_s)
    while True:
        timeout_s = attempts.next_timeout_s()
        try:
            return once(op, timeout_s)
        except TrajgenClientError as error:
            delay = attempts.delay_s(error)
            if delay is None:
                raise
        time.sleep(delay)


async def run_async(policy: RetryPolicy, op: Operation[T],
                    once: Callable[[Operation[T], float], Awaitable[T]]) -> T:
    """`run_sync` for coroutines (sleeps with asyncio.sleep)."""
    attempts = Attempts(policy, op.deadline_s)
    while True:
        timeout_s = attempts.next_timeout_s()
        try:
            return await once(op, timeout_s)
        except TrajgenClientError as error:
            delay = attempts.delay_s(error)
            if delay is None:
                raise
        await asyncio.sleep(delay)


# ------------------------------------------------------------------------------ requests


def goal_rows(goals: np.ndarray | Sequence[Sequence[float]]) -> np.ndarray:
    """`(n, 5)` float64 rows (x, y, theta, kappa0, kappa_f) from `(n, 3..5)` goals.

    Missing kappa columns are 0. Values are not range-checked here: the server does that and
    names the field ("goals[3].theta") the same way on both transports.
    """
    try:
        rows = np.asarray(goals, dtype=np.float64)
    except (TypeError, ValueError) as exc:
        raise InvalidRequest(f"goals must be numbers of shape (n, 3..5): {exc}",
                             field="goals") from None
    if rows.ndim != 2 or rows.shape[0] == 0 or not 3 <= rows.shape[1] <= 5:
        raise InvalidRequest(f"goals must have shape (n, 3..5) with n >= 1, got {rows.shape}",
                             field="goals")
    return np.pad(rows, ((0, 0), (0, 5 - rows.shape[1])))


def deadline_s(timeout_ms: float | None, default_timeout_s: float) -> float:
    """The call's whole deadline: timeout_ms if given, else the client's timeout_s."""
    if timeout_ms is None:
        return default_timeout_s
    if not timeout_ms > 0:  # also NaN
        raise InvalidRequest(f"timeout_ms must be positive, got {timeout_ms}", field="timeout_ms")
    return timeout_ms / 1e3


def _int(value: Any, field: str) -> int:
    """An integer option (numpy integers too; 2.5 or "2" are refused, not rounded)."""
    try:
        return operator.index(value)
    except TypeError:
        raise InvalidRequest(f"{field} must be an integer, got {value!r}", field=field) from None


def _goal_dicts(rows: np.ndarray) -> list[dict[str, float]]:
    return [dict(zip(GOAL_COLUMNS, row, strict=True)) for row in rows.tolist()]


def _goal_messages(rows: np.ndarray) -> list[pb.Goal]:
    return [pb.Goal(x=r[0], y=r[1], theta=r[2], kappa0=r[3], kappa_f=r[4]) for r in rows.tolist()]


def dumps(body: Any) -> bytes:
    """JSON bytes. NaN and inf are sent (stdlib: `NaN`; orjson: null) for the server to reject
    with the field named, rather than checked twice."""
    if orjson is not None:
        return orjson.dumps(body)
    return json.dumps(body, separators=(",", ":")).encode()


def loads(content: bytes) -> Any:
    return orjson.loads(content) if orjson is not None else json.loads(content)


def generate_operation(goals: Any, *, num_samples: int, jacobians: bool, refine_steps: int,
                       vehicle: Vehicle | None, timeout_ms: float | None,
                       priority: Priority | None,
                       default_timeout_s: float) -> Operation[GenerateResult]:
    """POST /v1/trajectories:generate (JSON in, protobuf out) and Generate (float32 states)."""
    rows = goal_rows(goals)
    if priority not in _PRIORITY:
        raise InvalidRequest(f"priority must be 'realtime' or 'bulk', got {priority!r}",
                             field="priority")
    options: dict[str, Any] = {"num_samples": _int(num_samples, "num_samples"),
                               "jacobians": bool(jacobians),
                               "refine_steps": _int(refine_steps, "refine_steps")}

    def body(ms: float) -> dict[str, Any]:
        data = {"goals": _goal_dicts(rows), **options, "timeout_ms": ms}
        if vehicle is not None:
            data["vehicle"] = {"wheelbase": float(vehicle.wheelbase_m),
                               "max_steering_angle": float(vehicle.max_steering_angle_rad)}
        if priority is not None:
            data["priority"] = priority
        return data

    def message(ms: float) -> pb.GenerateRequest:
        request = pb.GenerateRequest(goals=_goal_messages(rows), **options, timeout_ms=ms,
                                     priority=_PRIORITY[priority],
                                     states_encoding=pb.STATES_ENCODING_FLOAT32_LE)
        if vehicle is not None:
            request.vehicle.wheelbase_m = float(vehicle.wheelbase_m)
            request.vehicle.max_steering_angle_rad = float(vehicle.max_steering_angle_rad)
        return request

    def decode_http(response: httpx.Response) -> GenerateResult:
        _expect(response, PROTOBUF)
        return result_from_message(pb.GenerateResponse.FromString(response.content))

    return Operation(deadline_s=deadline_s(timeout_ms, default_timeout_s), http_method="POST",
                     http_path="/v1/trajectories:generate", http_accept=PROTOBUF, http_body=body,
                     http_decode=decode_http, grpc_method="Generate", grpc_request=message,
                     grpc_decode=result_from_message)


def vjp_operation(goals: Any, state_cotangents: Any, *, refine_steps: int,
                  timeout_ms: float | None, default_timeout_s: float) -> Operation[np.ndarray]:
    """POST /v1/trajectories:vjp and ComputeVjp; the answer is `(n, 5)` float32."""
    rows = goal_rows(goals)
    n = rows.shape[0]
    try:
        cot = np.asarray(state_cotangents, dtype=np.float32)
    except (TypeError, ValueError) as exc:
        raise InvalidRequest(f"state_cotangents must be numbers: {exc}",
                             field="state_cotangents") from None
    refine_steps = _int(refine_steps, "refine_steps")
    if cot.ndim != 3 or cot.shape[0] != n or cot.shape[2] != 4:
        raise InvalidRequest(f"state_cotangents must have shape ({n}, S, 4), got {cot.shape}",
                             field="state_cotangents")

    def body(ms: float) -> dict[str, Any]:
        return {"goals": _goal_dicts(rows), "state_cotangents": cot.tolist(),
                "refine_steps": refine_steps, "timeout_ms": ms}

    def message(ms: float) -> pb.ComputeVjpRequest:
        return pb.ComputeVjpRequest(goals=_goal_messages(rows), num_samples=cot.shape[1],
                                    state_cotangents=cot.ravel().tolist(),
                                    refine_steps=refine_steps, timeout_ms=ms)

    def decode_http(response: httpx.Response) -> np.ndarray:
        _expect(response, JSON)
        return np.asarray(loads(response.content)["goal_gradients"], np.float32).reshape(n, 5)

    def decode_grpc(message: pb.ComputeVjpResponse) -> np.ndarray:
        return np.asarray(message.goal_gradients, np.float32).reshape(n, 5)

    return Operation(deadline_s=deadline_s(timeout_ms, default_timeout_s), http_method="POST",
                     http_path="/v1/trajectories:vjp", http_accept=JSON, http_body=body,
                     http_decode=decode_http, grpc_method="ComputeVjp", grpc_request=message,
                     grpc_decode=decode_grpc)


def model_operation(*, timeout_ms: float | None,
                    default_timeout_s: float) -> Operation[dict[str, Any]]:
    """GET /v1/model and GetModel: the same document (gRPC's Struct turns every number into a
    float; 4096 == 4096.0, so the two still compare equal)."""

    def decode_http(response: httpx.Response) -> dict[str, Any]:
        _expect(response, JSON)
        return loads(response.content)

    def decode_grpc(message: pb.GetModelResponse) -> dict[str, Any]:
        return json_format.MessageToDict(message.info)

    return Operation(deadline_s=deadline_s(timeout_ms, default_timeout_s), http_method="GET",
                     http_path="/v1/model", http_accept=JSON, http_body=None,
                     http_decode=decode_http, grpc_method="GetModel",
                     grpc_request=lambda ms: pb.GetModelRequest(), grpc_decode=decode_grpc)


# ------------------------------------------------------------------------------ answers


def _expect(response: httpx.Response, media_type: str) -> None:
    got = response.headers.get("content-type", "")
    if not got.startswith(media_type):
        raise ServerError(f"expected {media_type} from {response.request.url.path}, got {got!r}",
                          http_status=response.status_code)


def result_from_message(message: pb.GenerateResponse) -> GenerateResult:
    """A GenerateResponse (states as float32 bytes or packed columns) as a GenerateResult."""
    trajectories = message.trajectories
    n, s = len(trajectories), message.num_samples
    params = np.array([(t.params.kappa0, t.params.kappa1, t.params.kappa2, t.params.kappa3,
                        t.params.arc_length_m) for t in trajectories], np.float32).reshape(n, 5)
    errors = np.array([(t.endpoint_error.x_m, t.endpoint_error.y_m, t.endpoint_error.theta_rad)
                       for t in trajectories], np.float32).reshape(n, 3)
    in_domain, feasible, converged = np.array(
        [(t.in_domain, t.feasible, t.converged) for t in trajectories], bool).reshape(n, 3).T.copy()
    if message.states_float32_le:
        states = np.frombuffer(message.states_float32_le, "<f4").astype(np.float32, copy=False)
        states = states.reshape(n, s, 5)
    elif s:
        columns = [(t.states.s_m, t.states.x_m, t.states.y_m, t.states.theta_rad,
                    t.states.kappa_per_m) for t in trajectories]
        states = np.array(columns, np.float32).reshape(n, 5, s).transpose(0, 2, 1)
    else:
        states = np.zeros((n, 0, 5), np.float32)
    jacobian_params = jacobian_states = None
    if n and trajectories[0].HasField("jacobians"):
        jacobian_params = np.array([t.jacobians.params for t in trajectories],
                                   np.float32).reshape(n, 5, 5)
        jacobian_states = np.array([t.jacobians.states for t in trajectories],
                                   np.float32).reshape(n, s, 4, 5)
    timing = Timing(message.timing.queue_ms, message.timing.compute_ms, message.timing.batch_rows)
    return GenerateResult(params=params, states=np.ascontiguousarray(states),
                          endpoint_error=errors, in_domain=in_domain, feasible=feasible,
                          converged=converged, jacobian_params=jacobian_params,
                          jacobian_states=jacobian_states, timing=timing,
                          model=ModelRef(message.model.name, message.model.version))
