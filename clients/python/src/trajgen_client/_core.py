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
from trajgen_client._types import (
    CONTROL_COLUMNS,
    COST_TERMS,
    GOAL_COLUMNS,
    PARAM_COLUMNS,
    SPEED_PROFILE_KINDS,
    STATE_COLUMNS,
    Cost,
    CostTerms,
    GenerateResult,
    ModelRef,
    OptimizeResult,
    Priority,
    SpeedProfile,
    Timing,
    Vehicle,
)

try:  # optional (`pip install trajgen-client[orjson]`): several times faster for big bodies
    import orjson
except ImportError:  # pragma: no cover - depends on the environment
    orjson = None

T = TypeVar("T")
PROTOBUF = "application/x-protobuf"
JSON = "application/json"
_PRIORITY = {None: pb.PRIORITY_UNSPECIFIED, "realtime": pb.PRIORITY_REALTIME,
             "bulk": pb.PRIORITY_BULK}
_KIND = {kind: pb.SpeedProfileKind.Value(f"SPEED_PROFILE_KIND_{kind.upper()}")
         for kind in SPEED_PROFILE_KINDS}


def _enum_names(enum: Any, prefix: str) -> dict[int, str]:
    """{number: REST name} of a proto enum: PROFILE_LIMIT_LATERAL_ACCEL -> "lateral_accel"."""
    return {v.number: v.name.removeprefix(prefix).lower() for v in enum.DESCRIPTOR.values}


# gRPC enums as the names REST uses (0, NONE / UNSPECIFIED, is no name)
_LIMIT_NAME = {**_enum_names(pb.ProfileLimit, "PROFILE_LIMIT_"), pb.PROFILE_LIMIT_NONE: None}
_STOP_NAME = _enum_names(pb.OptimizeStop, "OPTIMIZE_STOP_")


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


def _goal_fields(rows: np.ndarray, packed: bool) -> dict[str, Any]:
    """A GenerateRequest's goals: `goals_float64_le` (the `(n, 5)` rows as little-endian float64
    bytes, 40 a goal) when packed, else one Goal message a goal."""
    if packed:
        return {"goals_float64_le": np.ascontiguousarray(rows, "<f8").tobytes()}
    return {"goals": _goal_messages(rows)}


def dumps(body: Any) -> bytes:
    """JSON bytes. NaN and inf are sent (stdlib: `NaN`; orjson: null) for the server to reject
    with the field named, rather than checked twice."""
    if orjson is not None:
        return orjson.dumps(body)
    return json.dumps(body, separators=(",", ":")).encode()


def loads(content: bytes) -> Any:
    return orjson.loads(content) if orjson is not None else json.loads(content)


def generate_operation(goals: Any, *, num_samples: int, jacobians: bool, refine_steps: int,
                       vehicle: Vehicle | None, speed_profile: SpeedProfile | None,
                       timeout_ms: float | None, priority: Priority | None,
                       default_timeout_s: float,
                       packed_goals: bool) -> Operation[GenerateResult]:
    """POST /v1/trajectories:generate (JSON in, protobuf out) and Generate (float32 states and
    controls; the goals packed into one bytes field when `packed_goals`)."""
    rows = goal_rows(goals)
    if priority not in _PRIORITY:
        raise InvalidRequest(f"priority must be 'realtime' or 'bulk', got {priority!r}",
                             field="priority")
    _check_profile(speed_profile)
    options: dict[str, Any] = {"num_samples": _int(num_samples, "num_samples"),
                               "jacobians": bool(jacobians),
                               "refine_steps": _int(refine_steps, "refine_steps")}

    def body(ms: float) -> dict[str, Any]:
        data = {"goals": _goal_dicts(rows), **options, "timeout_ms": ms,
                **_vehicle_and_profile_body(vehicle, speed_profile)}
        if priority is not None:
            data["priority"] = priority
        return data

    def message(ms: float) -> pb.GenerateRequest:
        request = pb.GenerateRequest(**_goal_fields(rows, packed_goals), **options, timeout_ms=ms,
                                     priority=_PRIORITY[priority],
                                     states_encoding=pb.STATES_ENCODING_FLOAT32_LE)
        _set_vehicle_and_profile(request, vehicle, speed_profile)
        return request

    def decode_http(response: httpx.Response) -> GenerateResult:
        _expect(response, PROTOBUF)
        return result_from_message(pb.GenerateResponse.FromString(response.content))

    return Operation(deadline_s=deadline_s(timeout_ms, default_timeout_s), http_method="POST",
                     http_path="/v1/trajectories:generate", http_accept=PROTOBUF, http_body=body,
                     http_decode=decode_http, grpc_method="Generate", grpc_request=message,
                     grpc_decode=result_from_message)


def _check_profile(speed_profile: SpeedProfile | None) -> None:
    """The one check the client makes: a kind it can name on both transports (gRPC has an enum)."""
    if speed_profile is not None and speed_profile.kind not in _KIND:
        raise InvalidRequest(f"speed_profile.kind must be one of {', '.join(SPEED_PROFILE_KINDS)}"
                             f", got {speed_profile.kind!r}", field="speed_profile.kind")


def _present(pairs: Sequence[tuple[str, float | None]]) -> dict[str, float]:
    return {k: float(v) for k, v in pairs if v is not None}


def _vehicle_and_profile_body(vehicle: Vehicle | None,
                              speed_profile: SpeedProfile | None) -> dict[str, Any]:
    """The REST "vehicle" and "speed_profile" members (absent when None)."""
    data: dict[str, Any] = {}
    if vehicle is not None:
        data["vehicle"] = _present((
            ("wheelbase", vehicle.wheelbase_m),
            ("max_steering_angle", vehicle.max_steering_angle_rad),
            ("max_steering_rate", vehicle.max_steering_rate_rad_s),
            ("max_lateral_accel", vehicle.max_lateral_accel_mps2)))
    if speed_profile is not None:
        p = speed_profile
        data["speed_profile"] = {"kind": p.kind, **_present((
            ("v0", p.v0), ("vf", p.vf), ("a_max", p.a_max), ("v_max", p.v_max)))}
    return data


def _set_vehicle_and_profile(request: Any, vehicle: Vehicle | None,
                             speed_profile: SpeedProfile | None) -> None:
    """Set `request.vehicle` and `request.speed_profile` (optional fields only when given)."""
    if vehicle is not None:
        request.vehicle.CopyFrom(pb.Vehicle(**_present((
            ("wheelbase_m", vehicle.wheelbase_m),
            ("max_steering_angle_rad", vehicle.max_steering_angle_rad),
            ("max_steering_rate_rad_s", vehicle.max_steering_rate_rad_s),
            ("max_lateral_accel_mps2", vehicle.max_lateral_accel_mps2)))))
    if speed_profile is not None:
        p = speed_profile
        request.speed_profile.CopyFrom(pb.SpeedProfile(kind=_KIND[p.kind], **_present((
            ("v0_mps", p.v0), ("vf_mps", p.vf), ("a_max_mps2", p.a_max),
            ("v_max_mps", p.v_max)))))


def vjp_operation(goals: Any, state_cotangents: Any, *, control_cotangents: Any,
                  speed_profile: SpeedProfile | None, vehicle: Vehicle | None,
                  refine_steps: int, timeout_ms: float | None,
                  default_timeout_s: float) -> Operation[np.ndarray]:
    """POST /v1/trajectories:vjp and ComputeVjp; the answer is `(n, 5)` float32."""
    rows = goal_rows(goals)
    n = rows.shape[0]
    cot = _cotangents(state_cotangents, "state_cotangents", (n, None, 4))
    ccot = (None if control_cotangents is None else
            _cotangents(control_cotangents, "control_cotangents", (n, cot.shape[1], 5)))
    refine_steps = _int(refine_steps, "refine_steps")
    _check_profile(speed_profile)

    def body(ms: float) -> dict[str, Any]:
        data = {"goals": _goal_dicts(rows), "state_cotangents": cot.tolist(),
                "refine_steps": refine_steps, "timeout_ms": ms,
                **_vehicle_and_profile_body(vehicle, speed_profile)}
        if ccot is not None:
            data["control_cotangents"] = ccot.tolist()
        return data

    def message(ms: float) -> pb.ComputeVjpRequest:
        request = pb.ComputeVjpRequest(goals=_goal_messages(rows), num_samples=cot.shape[1],
                                       state_cotangents=cot.ravel().tolist(),
                                       refine_steps=refine_steps, timeout_ms=ms)
        if ccot is not None:
            request.control_cotangents[:] = ccot.ravel().tolist()
        _set_vehicle_and_profile(request, vehicle, speed_profile)
        return request

    def decode_http(response: httpx.Response) -> np.ndarray:
        _expect(response, JSON)
        return np.asarray(loads(response.content)["goal_gradients"], np.float32).reshape(n, 5)

    def decode_grpc(message: pb.ComputeVjpResponse) -> np.ndarray:
        return np.asarray(message.goal_gradients, np.float32).reshape(n, 5)

    return Operation(deadline_s=deadline_s(timeout_ms, default_timeout_s), http_method="POST",
                     http_path="/v1/trajectories:vjp", http_accept=JSON, http_body=body,
                     http_decode=decode_http, grpc_method="ComputeVjp", grpc_request=message,
                     grpc_decode=decode_grpc)


def _cotangents(value: Any, field: str, shape: tuple[int | None, ...]) -> np.ndarray:
    """float32 cotangents of `shape` (None: any size); InvalidRequest names the field."""
    try:
        array = np.asarray(value, dtype=np.float32)
    except (TypeError, ValueError) as exc:
        raise InvalidRequest(f"{field} must be numbers: {exc}", field=field) from None
    if array.ndim != len(shape) or any(want is not None and got != want
                                       for got, want in zip(array.shape, shape, strict=True)):
        wanted = ", ".join("S" if want is None else str(want) for want in shape)
        raise InvalidRequest(f"{field} must have shape ({wanted}), got {array.shape}",
                             field=field)
    return array


def optimize_operation(goals: Any, cost: Cost, *, num_samples: int | None,
                       refine_steps: int, steps: int | None, step_size: float | None,
                       time_budget_ms: float | None, speed_profile: SpeedProfile | None,
                       vehicle: Vehicle | None, timeout_ms: float | None,
                       default_timeout_s: float) -> Operation[OptimizeResult]:
    """POST /v1/goals:optimize (JSON both ways) and OptimizeGoals."""
    rows = goal_rows(goals)
    _check_profile(speed_profile)
    cost_body = _cost_body(cost)
    loop: dict[str, Any] = {"refine_steps": _int(refine_steps, "refine_steps")}
    if num_samples is not None:
        loop["num_samples"] = _int(num_samples, "num_samples")
    if steps is not None:
        loop["steps"] = _int(steps, "steps")
    loop.update(_present((("step_size", step_size), ("time_budget_ms", time_budget_ms))))

    def body(ms: float) -> dict[str, Any]:
        return {"goals": _goal_dicts(rows), "cost": cost_body, **loop, "timeout_ms": ms,
                **_vehicle_and_profile_body(vehicle, speed_profile)}

    def message(ms: float) -> pb.OptimizeGoalsRequest:
        request = pb.OptimizeGoalsRequest(goals=_goal_messages(rows),
                                          cost=_cost_message(cost_body), **loop, timeout_ms=ms)
        _set_vehicle_and_profile(request, vehicle, speed_profile)
        return request

    def decode_http(response: httpx.Response) -> OptimizeResult:
        _expect(response, JSON)
        return optimize_from_json(loads(response.content))

    return Operation(deadline_s=deadline_s(timeout_ms, default_timeout_s), http_method="POST",
                     http_path="/v1/goals:optimize", http_accept=JSON, http_body=body,
                     http_decode=decode_http, grpc_method="OptimizeGoals", grpc_request=message,
                     grpc_decode=optimize_from_message)


def _table(value: Any, field: str, columns: tuple[str, ...]) -> list[dict[str, float]]:
    """`(k, len(columns))` numbers as REST point objects; the server checks counts and ranges."""
    try:
        array = np.asarray(value, dtype=np.float64)
    except (TypeError, ValueError) as exc:
        raise InvalidRequest(f"{field} must be numbers: {exc}", field=field) from None
    if array.ndim != 2 or array.shape[1] != len(columns):
        raise InvalidRequest(f"{field} must have shape (k, {len(columns)}) rows "
                             f"({', '.join(columns)}), got {array.shape}", field=field)
    return [dict(zip(columns, row, strict=True)) for row in array.tolist()]


def _cost_body(cost: Cost) -> dict[str, Any]:
    """The REST "cost" member; gRPC's GoalCost is built from it (_cost_message)."""
    if not isinstance(cost, Cost):
        raise InvalidRequest(f"cost must be a trajgen_client.Cost, got {type(cost).__name__}",
                             field="cost")
    data: dict[str, Any] = {}
    if (t := cost.tracking) is not None:
        data["tracking"] = {"polyline": _table(t.polyline, "cost.tracking.polyline", ("x", "y")),
                            **_present((("weight", t.weight),))}
    if (o := cost.obstacles) is not None:
        data["obstacles"] = {
            "circles": _table(o.circles, "cost.obstacles.circles", ("x", "y", "radius")),
            **_present((("margin", o.margin), ("weight", o.weight)))}
    if (m := cost.smoothness) is not None:
        data["smoothness"] = _present((("curvature_weight", m.curvature_weight),
                                       ("steering_rate_weight", m.steering_rate_weight)))
    if (p := cost.preferred_goal) is not None:
        data["preferred_goal"] = _present((("x", p.x), ("y", p.y), ("theta", p.theta),
                                           ("weight", p.weight)))
    return data


def _cost_message(body: dict[str, Any]) -> pb.GoalCost:
    """The REST "cost" member as a GoalCost (same names; the point lists become messages)."""
    cost = pb.GoalCost()
    if "tracking" in body:
        t = body["tracking"]
        cost.tracking.CopyFrom(pb.TrackingCost(polyline=[pb.Point(**q) for q in t["polyline"]],
                                               **_present((("weight", t.get("weight")),))))
    if "obstacles" in body:
        o = body["obstacles"]
        cost.obstacles.CopyFrom(pb.ObstacleCost(
            circles=[pb.Circle(**c) for c in o["circles"]],
            **_present((("margin", o.get("margin")), ("weight", o.get("weight"))))))
    if "smoothness" in body:
        cost.smoothness.CopyFrom(pb.SmoothnessCost(**body["smoothness"]))
    if "preferred_goal" in body:
        cost.preferred_goal.CopyFrom(pb.PreferredGoalCost(**body["preferred_goal"]))
    return cost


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
    """A GenerateResponse (states and controls as float32 bytes or packed columns)."""
    return _result_from_trajectories(
        message.trajectories, message.num_samples, message.states_float32_le,
        message.controls_float32_le,
        Timing(message.timing.queue_ms, message.timing.compute_ms, message.timing.batch_rows),
        ModelRef(message.model.name, message.model.version))


def _result_from_trajectories(trajectories: Sequence[pb.Trajectory], s: int,
                              states_bytes: bytes, controls_bytes: bytes, timing: Timing,
                              model: ModelRef) -> GenerateResult:
    """Trajectory messages (plus a response's float32 bytes, if any) as a GenerateResult."""
    n = len(trajectories)
    params = np.array([(t.params.kappa0, t.params.kappa1, t.params.kappa2, t.params.kappa3,
                        t.params.arc_length_m) for t in trajectories], np.float32).reshape(n, 5)
    errors = np.array([(t.endpoint_error.x_m, t.endpoint_error.y_m, t.endpoint_error.theta_rad)
                       for t in trajectories], np.float32).reshape(n, 3)
    in_domain, feasible, converged = np.array(
        [(t.in_domain, t.feasible, t.converged) for t in trajectories], bool).reshape(n, 3).T.copy()
    states = _samples(states_bytes, n, s, [
        (t.states.s_m, t.states.x_m, t.states.y_m, t.states.theta_rad, t.states.kappa_per_m)
        for t in trajectories])
    jacobian_params = jacobian_states = jacobian_controls = None
    if n and trajectories[0].HasField("jacobians"):
        jacobian_params = np.array([t.jacobians.params for t in trajectories],
                                   np.float32).reshape(n, 5, 5)
        jacobian_states = np.array([t.jacobians.states for t in trajectories],
                                   np.float32).reshape(n, s, 4, 5)
        if len(trajectories[0].jacobians.controls):
            jacobian_controls = np.array([t.jacobians.controls for t in trajectories],
                                         np.float32).reshape(n, s, 5, 5)
    profile: dict[str, Any] = {}
    if n and trajectories[0].HasField("profile_feasible"):  # set exactly with a speed profile
        profile = {
            "controls": _samples(controls_bytes, n, s, [
                (t.controls.t_s, t.controls.v_mps, t.controls.a_mps2, t.controls.delta_rad,
                 t.controls.delta_rate_rad_s) for t in trajectories]),
            "profile_feasible": np.array([t.profile_feasible for t in trajectories], bool),
            "limit_violated": _names([_LIMIT_NAME.get(t.limit_violated, str(t.limit_violated))
                                      for t in trajectories]),
            "violation_arc_length": np.array(
                [t.violation_arc_length_m if t.HasField("violation_arc_length_m") else np.nan
                 for t in trajectories], np.float32)}
    return GenerateResult(params=params, states=states, endpoint_error=errors,
                          in_domain=in_domain, feasible=feasible, converged=converged,
                          jacobian_params=jacobian_params, jacobian_states=jacobian_states,
                          timing=timing, model=model, jacobian_controls=jacobian_controls,
                          **profile)


def _samples(data: bytes, n: int, s: int, columns: Sequence[Sequence[Any]]) -> np.ndarray:
    """`(n, S, 5)` float32 from little-endian bytes, else from per-trajectory packed columns."""
    if data:
        return np.frombuffer(data, "<f4").astype(np.float32, copy=False).reshape(n, s, 5)
    if not s:
        return np.zeros((n, 0, 5), np.float32)
    return np.ascontiguousarray(np.array(columns, np.float32).reshape(n, 5, s).transpose(0, 2, 1))


def _names(values: list[str | None]) -> np.ndarray:
    """An `(n,)` object array (a str or None each), so that `result.limit_violated ==
    "lateral_accel"` and boolean masks work."""
    array = np.empty(len(values), object)
    array[:] = values
    return array


def optimize_from_message(message: pb.OptimizeGoalsResponse) -> OptimizeResult:
    """An OptimizeGoalsResponse (trajectories with packed columns) as an OptimizeResult."""
    model = ModelRef(message.model.name, message.model.version)
    n = len(message.goals)
    return OptimizeResult(
        goals=np.array([(g.x, g.y, g.theta, g.kappa0, g.kappa_f) for g in message.goals],
                       np.float32).reshape(n, 5),
        trajectories=_result_from_trajectories(message.trajectories, message.num_samples, b"",
                                               b"", _NO_TIMING, model),
        cost_history=np.array(message.cost_history, np.float32).reshape(-1, n),
        initial_terms=_terms({k: getattr(message.initial_terms, k) for k in COST_TERMS}),
        final_terms=_terms({k: getattr(message.final_terms, k) for k in COST_TERMS}),
        final_cost=np.array(message.final_cost, np.float32), best_index=message.best_index,
        steps=message.steps, stopped=_STOP_NAME.get(message.stopped, str(message.stopped)),
        elapsed_ms=message.elapsed_ms, compile_ms=message.compile_ms, model=model)


def optimize_from_json(data: dict[str, Any]) -> OptimizeResult:
    """The JSON OptimizeResponse as an OptimizeResult (equal to optimize_from_message's: every
    number is a float32 on the server)."""
    model = ModelRef(**data["model"])
    n = len(data["goals"])
    return OptimizeResult(
        goals=np.array([[g[k] for k in GOAL_COLUMNS] for g in data["goals"]],
                       np.float32).reshape(n, 5),
        trajectories=_result_from_json(data["trajectories"], model),
        cost_history=np.array(data["cost_history"], np.float32).reshape(-1, n),
        initial_terms=_terms(data["initial_terms"]), final_terms=_terms(data["final_terms"]),
        final_cost=np.array(data["final_cost"], np.float32), best_index=int(data["best_index"]),
        steps=int(data["steps"]), stopped=data["stopped"], elapsed_ms=float(data["elapsed_ms"]),
        compile_ms=float(data["compile_ms"]), model=model)


def _result_from_json(trajectories: list[dict[str, Any]], model: ModelRef) -> GenerateResult:
    """JSON Trajectory objects (REST's shape, docs/service.md) as a GenerateResult."""
    n = len(trajectories)
    first = trajectories[0] if n else {}

    def stack(key: str, columns: Sequence[str]) -> np.ndarray:
        """`(n, S, len(columns))` from each trajectory's {column: [S values]} under `key`."""
        if first.get(key) is None:
            return np.zeros((n, 0, len(columns)), np.float32)
        cols = np.array([[t[key][c] for c in columns] for t in trajectories], np.float32)
        return np.ascontiguousarray(cols.transpose(0, 2, 1))

    params = np.array([[t["params"][k] for k in PARAM_COLUMNS] for t in trajectories],
                      np.float32).reshape(n, 5)
    errors = np.array([[t["endpoint_error"][k] for k in ("x", "y", "theta")]
                       for t in trajectories], np.float32).reshape(n, 3)
    in_domain, feasible, converged = np.array(
        [(t["in_domain"], t["feasible"], t["converged"]) for t in trajectories],
        bool).reshape(n, 3).T.copy()
    states = stack("states", STATE_COLUMNS)
    s = states.shape[1]
    jacobians: dict[str, Any] = {"jacobian_params": None, "jacobian_states": None}
    if first.get("jacobians") is not None:
        jacobians = {
            "jacobian_params": np.array([t["jacobians"]["params"] for t in trajectories],
                                        np.float32).reshape(n, 5, 5),
            "jacobian_states": np.array([t["jacobians"]["states"] for t in trajectories],
                                        np.float32).reshape(n, s, 4, 5)}
        if first["jacobians"].get("controls") is not None:
            jacobians["jacobian_controls"] = np.array(
                [t["jacobians"]["controls"] for t in trajectories], np.float32).reshape(n, s, 5, 5)
    profile: dict[str, Any] = {}
    if first.get("profile_feasible") is not None:
        profile = {
            "controls": stack("controls", CONTROL_COLUMNS),  # null (S = 0): (n, 0, 5)
            "profile_feasible": np.array([t["profile_feasible"] for t in trajectories], bool),
            "limit_violated": _names([t["limit_violated"] for t in trajectories]),
            "violation_arc_length": np.array(
                [np.nan if t["violation_arc_length"] is None else t["violation_arc_length"]
                 for t in trajectories], np.float32)}
    return GenerateResult(params=params, states=states, endpoint_error=errors,
                          in_domain=in_domain, feasible=feasible, converged=converged,
                          timing=_NO_TIMING, model=model, **jacobians, **profile)


def _terms(columns: dict[str, Sequence[float]]) -> CostTerms:
    return CostTerms(**{k: np.array(columns[k], np.float32) for k in COST_TERMS})


_NO_TIMING = Timing(0.0, 0.0, 0)  # an optimize call's trajectories are not timed separately
