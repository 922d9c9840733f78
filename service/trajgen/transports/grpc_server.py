"""gRPC transport: `create_server(settings, engine) -> (server, port)`; a thin servicer.

Each RPC converts its message to a dict (goals stay messages, read by attribute), validates it
with the same pydantic model as REST
(`schema.py`), awaits the engine and encodes. Errors go through the one ERROR_TABLE via
`context.abort`, with the failing field in the details and in "trajgen-field" trailing metadata.
Also served: grpc.health.v1 (NOT_SERVING until warm-up is done and during drain; the health
servicer is `server.trajgen_health`) and server reflection.
"""

from __future__ import annotations

import functools
import hmac
from collections.abc import AsyncIterator
from typing import Any, NamedTuple

import grpc
import numpy as np
from google.protobuf import json_format, struct_pb2
from google.protobuf.message import DecodeError
from grpc_health.v1 import health_pb2, health_pb2_grpc
from grpc_health.v1._async import HealthServicer
from grpc_reflection.v1alpha import reflection

from trajgen import limits
from trajgen.config import Settings
from trajgen.engine.engine import Engine
from trajgen.errors import (
    DeadlineExceeded,
    InvalidRequest,
    Overloaded,
    StartupError,
    TrajgenError,
    Unauthenticated,
)
from trajgen.transports import schema
from trajgen.transports.errors import lookup
from trajgen.transports.proto_codec import encode_optimize, model_ref_message, serialize_plan
from trajgen.transports.proto.trajgen.v1 import trajgen_pb2 as pb
from trajgen.transports.proto.trajgen.v1 import trajgen_pb2_grpc as pb_grpc

SERVICE_NAME = pb.DESCRIPTOR.services_by_name["TrajectoryService"].full_name
_PRIORITY = {pb.PRIORITY_UNSPECIFIED: "realtime", pb.PRIORITY_REALTIME: "realtime",
             pb.PRIORITY_BULK: "bulk"}


def _goals(message: Any) -> list[Any]:
    """The Goal messages themselves: `schema.validate(..., from_attributes=True)` reads their
    fields (names as in schema.Goal) in pydantic's core, three times faster than dicts built here,
    with the same errors (Generate checks them faster still, with `schema.goal_rows`)."""
    return list(message.goals)


def _timeout_ms(message: Any, context: grpc.aio.ServicerContext) -> float | None:
    """The request's timeout_ms, or the earlier of it and the gRPC deadline."""
    remaining = context.time_remaining()
    asked = message.timeout_ms if message.HasField("timeout_ms") else None
    if remaining is None:
        return asked
    # A deadline already past still reaches the engine as a tiny positive timeout: it expires.
    deadline_ms = min(max(remaining * 1e3, 1e-3), limits.MAX_TIMEOUT_MS)
    return deadline_ms if asked is None else min(asked, deadline_ms)


def generate_options_dict(message: pb.GenerateRequest,
                          context: grpc.aio.ServicerContext) -> dict[str, Any]:
    """The fields of a GenerateRequest other than its goals, as the REST body would give them
    (validated by schema.GenerateOptions; the goals by schema.goal_rows)."""
    data: dict[str, Any] = {"jacobians": message.jacobians,
                            "refine_steps": message.refine_steps,
                            "priority": _PRIORITY.get(message.priority, str(message.priority))}
    if message.HasField("num_samples"):
        data["num_samples"] = message.num_samples
    if message.HasField("vehicle"):
        data["vehicle"] = _vehicle(message.vehicle)
    if message.HasField("speed_profile"):
        data["speed_profile"] = _speed_profile(message.speed_profile)
    timeout = _timeout_ms(message, context)
    if timeout is not None:
        data["timeout_ms"] = timeout
    return data


_SPEED_PROFILE_KINDS = {pb.SPEED_PROFILE_KIND_CONSTANT: "constant",
                        pb.SPEED_PROFILE_KIND_TRAPEZOIDAL: "trapezoidal",
                        pb.SPEED_PROFILE_KIND_LINEAR: "linear"}


def _optional(message: Any, names: tuple[tuple[str, str], ...]) -> dict[str, Any]:
    """{rest_name: value} of the (proto_name, rest_name) optional fields that are set."""
    return {rest: getattr(message, name) for name, rest in names if message.HasField(name)}


def _vehicle(message: pb.Vehicle) -> dict[str, Any]:
    return {"wheelbase": message.wheelbase_m, "max_steering_angle": message.max_steering_angle_rad,
            **_optional(message, (("max_steering_rate_rad_s", "max_steering_rate"),
                                  ("max_lateral_accel_mps2", "max_lateral_accel")))}


def _speed_profile(message: pb.SpeedProfile) -> dict[str, Any]:
    # An unknown or unset kind stays a number, which the REST model rejects naming the field.
    return {"kind": _SPEED_PROFILE_KINDS.get(message.kind, str(message.kind)),
            "v0": message.v0_mps,
            **_optional(message, (("vf_mps", "vf"), ("a_max_mps2", "a_max"),
                                  ("v_max_mps", "v_max")))}


def _points(points: Any, names: tuple[str, ...]) -> list[dict[str, float]]:
    return [{k: getattr(p, k) for k in names} for p in points]


def optimize_request_dict(message: pb.OptimizeGoalsRequest,
                          context: grpc.aio.ServicerContext) -> dict[str, Any]:
    """An OptimizeGoalsRequest as the REST body it means (validated by schema.OptimizeRequest)."""
    data: dict[str, Any] = {"goals": _goals(message), "refine_steps": message.refine_steps,
                            **_optional(message, (("num_samples", "num_samples"),
                                                  ("steps", "steps"), ("step_size", "step_size"),
                                                  ("time_budget_ms", "time_budget_ms")))}
    if message.HasField("vehicle"):
        data["vehicle"] = _vehicle(message.vehicle)
    if message.HasField("speed_profile"):
        data["speed_profile"] = _speed_profile(message.speed_profile)
    cost: dict[str, Any] = {}
    c = message.cost
    if c.HasField("tracking"):
        cost["tracking"] = {"polyline": _points(c.tracking.polyline, ("x", "y")),
                            **_optional(c.tracking, (("weight", "weight"),))}
    if c.HasField("obstacles"):
        cost["obstacles"] = {"circles": _points(c.obstacles.circles, ("x", "y", "radius")),
                             **_optional(c.obstacles, (("margin", "margin"), ("weight", "weight")))}
    if c.HasField("smoothness"):
        cost["smoothness"] = {"curvature_weight": c.smoothness.curvature_weight,
                              "steering_rate_weight": c.smoothness.steering_rate_weight}
    if c.HasField("preferred_goal"):
        pg = c.preferred_goal
        cost["preferred_goal"] = {"x": pg.x, "y": pg.y, "theta": pg.theta,
                                  **_optional(pg, (("weight", "weight"),))}
    data["cost"] = cost
    timeout = _timeout_ms(message, context)
    if timeout is not None:
        data["timeout_ms"] = timeout
    return data


def vjp_request_dict(message: pb.ComputeVjpRequest,
                     context: grpc.aio.ServicerContext) -> dict[str, Any]:
    """A ComputeVjpRequest as the REST body it means (cotangents reshaped to (n, S, 4))."""
    n, s = len(message.goals), message.num_samples
    cot = np.asarray(message.state_cotangents, np.float64)
    if s < 2 or cot.size != n * s * 4:
        raise InvalidRequest(f"state_cotangents must hold n x num_samples x 4 = {n} x {s} x 4 "
                             f"numbers (num_samples >= 2), got {cot.size}", field="state_cotangents")
    data: dict[str, Any] = {"goals": _goals(message), "refine_steps": message.refine_steps,
                            "state_cotangents": cot.reshape(n, s, 4).tolist()}
    if message.HasField("speed_profile"):
        data["speed_profile"] = _speed_profile(message.speed_profile)
    if message.HasField("vehicle"):
        data["vehicle"] = _vehicle(message.vehicle)
    if len(message.control_cotangents):
        ccot = np.asarray(message.control_cotangents, np.float64)
        if ccot.size != n * s * 5:
            raise InvalidRequest(f"control_cotangents must hold n x num_samples x 5 = {n} x {s} x "
                                 f"5 numbers, got {ccot.size}", field="control_cotangents")
        data["control_cotangents"] = ccot.reshape(n, s, 5).tolist()
    timeout = _timeout_ms(message, context)
    if timeout is not None:
        data["timeout_ms"] = timeout
    return data


async def _abort(context: grpc.aio.ServicerContext, exc: BaseException) -> None:
    row = lookup(exc)
    metadata: list[tuple[str, str]] = []
    field = getattr(exc, "field", None)
    if field:
        metadata.append(("trajgen-field", field))
    retry = getattr(exc, "retry_after_s", None)
    if retry is not None:
        metadata.append(("retry-after-ms", str(max(1, round(retry * 1e3)))))
    if metadata:
        context.set_trailing_metadata(tuple(metadata))
    detail = str(exc) if isinstance(exc, TrajgenError) else "internal error"
    await context.abort(row.grpc_code, detail)


class _Undecodable(NamedTuple):
    """Request bytes that do not parse as the method's message; the handler answers
    INVALID_ARGUMENT (a raising deserializer makes gRPC answer UNKNOWN, or fail a stream)."""

    type_name: str


def _lenient(message_type: Any):
    """A request deserializer that never raises."""
    def parse(data: bytes) -> Any:
        try:
            return message_type.FromString(data)
        except DecodeError:
            return _Undecodable(message_type.DESCRIPTOR.full_name)

    return parse


def _decoded(request: Any) -> Any:
    if isinstance(request, _Undecodable):
        raise InvalidRequest(f"the request bytes are not a valid {request.type_name} message",
                             field="body")
    return request


def _serialize(response: Any) -> bytes:
    """A response message's bytes; handlers may also return bytes already serialized
    (`serialize_plan`), which go out as they are."""
    return response if isinstance(response, bytes) else response.SerializeToString()


def _add_servicer(servicer: Any, server: grpc.aio.Server) -> None:
    """Like the generated add_TrajectoryServiceServicer_to_server, for every method of the
    service descriptor, but with request parsing that never raises (`_lenient`)."""
    service = pb.DESCRIPTOR.services_by_name["TrajectoryService"]
    factories = {(False, False): grpc.unary_unary_rpc_method_handler,
                 (False, True): grpc.unary_stream_rpc_method_handler,
                 (True, False): grpc.stream_unary_rpc_method_handler,
                 (True, True): grpc.stream_stream_rpc_method_handler}
    handlers = {}
    for method in service.methods:
        factory = factories[(method.client_streaming, method.server_streaming)]
        handlers[method.name] = factory(
            getattr(servicer, method.name),
            request_deserializer=_lenient(getattr(pb, method.input_type.name)),
            response_serializer=_serialize)
    server.add_generic_rpc_handlers((grpc.method_handlers_generic_handler(service.full_name,
                                                                          handlers),))
    server.add_registered_method_handlers(service.full_name, handlers)


class _InFlight:
    """Requests being worked on; entering beyond `limit` raises Overloaded (limits.py says why)
    and counts the refusal in `rejected`."""

    def __init__(self, limit: int, rejected: Any) -> None:
        self.limit = limit
        self.count = 0
        self.rejected = rejected

    def __enter__(self) -> None:
        if self.count >= self.limit:
            self.rejected.inc()
            raise Overloaded(f"{self.count} requests in progress (limit {self.limit}); "
                             "retry shortly", retry_after_s=limits.IN_FLIGHT_RETRY_AFTER_S)
        self.count += 1

    def __exit__(self, *exc_info: object) -> None:
        self.count -= 1


def _rpc(method):
    """Auth check, in-flight bound, then the handler; every exception through the error table."""

    @functools.wraps(method)
    async def wrapper(self: TrajectoryServicer, request: Any, context: grpc.aio.ServicerContext):
        try:
            self._check_token(context)
            remaining = context.time_remaining()
            if remaining is not None and remaining <= 0:
                # It waited in gRPC's queue past its deadline (overload): the caller has given
                # up, so spend nothing on it.
                raise DeadlineExceeded("the deadline passed before the server could read the call")
            with self._in_flight:
                return await method(self, _decoded(request), context)
        except Exception as exc:  # noqa: BLE001 - the table decides; unmapped is INTERNAL
            await _abort(context, exc)

    return wrapper


class TrajectoryServicer(pb_grpc.TrajectoryServiceServicer):
    """Each RPC: decode + validate (schema.py), one engine call, encode."""

    def __init__(self, settings: Settings, engine: Engine) -> None:
        self.engine = engine
        self.settings = settings
        self.model = schema.model_ref(engine.planner)
        token = settings.api_token.get_secret_value() if settings.api_token else None
        self._token = token.encode() if token else None
        self._in_flight = _InFlight(settings.grpc.max_in_flight,
                                    engine.metrics.in_flight_rejections.labels("grpc"))

    def _check_token(self, context: grpc.aio.ServicerContext) -> None:
        if self._token is None:
            return
        metadata = dict(context.invocation_metadata() or ())
        scheme, _, value = str(metadata.get("authorization", "")).partition(" ")
        if scheme.lower() != "bearer" or not hmac.compare_digest(value.strip().encode(),
                                                                 self._token):
            raise Unauthenticated("missing or wrong bearer token")

    async def _generate(self, request: pb.GenerateRequest,
                        context: grpc.aio.ServicerContext) -> bytes:
        """A GenerateResponse, serialized."""
        if request.states_encoding not in pb.StatesEncoding.values():
            raise InvalidRequest(f"unknown states_encoding {request.states_encoding}",
                                 field="states_encoding")
        if request.goals_float64_le:
            if len(request.goals):
                raise InvalidRequest("give goals or goals_float64_le, not both",
                                     field="goals_float64_le")
            goals = schema.packed_goal_rows(request.goals_float64_le)
        else:
            goals = schema.goal_rows(request.goals)
        body = schema.validate(schema.GenerateOptions, generate_options_dict(request, context))
        plan, timing = await self.engine.generate(goals, body.variant(),
                                                  timeout_s=body.timeout_s,
                                                  priority=body.priority_level(),
                                                  profile=body.profile_columns())
        return serialize_plan(plan, timing, self.model, request.request_id,
                              states_bytes=request.states_encoding == pb.STATES_ENCODING_FLOAT32_LE)

    @_rpc
    async def Generate(self, request, context):
        return await self._generate(request, context)

    async def GenerateStream(self, request_iterator: AsyncIterator[pb.GenerateRequest],
                             context: grpc.aio.ServicerContext) -> AsyncIterator[bytes]:
        """One answer per request, in order; an error ends the stream with its status."""
        try:
            self._check_token(context)
            async for request in request_iterator:
                with self._in_flight:  # per message; not held while the answer waits to be sent
                    response = await self._generate(_decoded(request), context)
                yield response
        except Exception as exc:  # noqa: BLE001
            await _abort(context, exc)

    @_rpc
    async def GetModel(self, request, context):
        info = schema.model_info(self.engine.planner, self.engine.config, self.settings)
        struct = struct_pb2.Struct()
        json_format.ParseDict(info, struct)
        return pb.GetModelResponse(model=model_ref_message(self.model), info=struct)

    @_rpc
    async def ComputeVjp(self, request, context):
        body = schema.validate(schema.VjpRequest, vjp_request_dict(request, context),
                               from_attributes=True)
        grads = await self.engine.vjp(body.goal_array(), body.cotangent_array(),
                                      refine_steps=body.refine_steps, timeout_s=body.timeout_s,
                                      **body.control_options())
        return pb.ComputeVjpResponse(model=model_ref_message(self.model), goal_gradients=grads.ravel())

    @_rpc
    async def OptimizeGoals(self, request, context):
        body = schema.validate(schema.OptimizeRequest, optimize_request_dict(request, context),
                               from_attributes=True)
        result = await self.engine.optimize(body.goal_array(), body.cost_spec(),
                                            timeout_s=body.timeout_s, **body.options())
        return encode_optimize(result, self.model)


class Health:
    """grpc.health.v1 for "" and the TrajectoryService: NOT_SERVING until `serving(True)`."""

    def __init__(self) -> None:
        self.servicer = HealthServicer()

    async def serving(self, on: bool) -> None:
        status = (health_pb2.HealthCheckResponse.SERVING if on
                  else health_pb2.HealthCheckResponse.NOT_SERVING)
        for name in ("", SERVICE_NAME):
            await self.servicer.set(name, status)


def create_server(settings: Settings, engine: Engine) -> tuple[grpc.aio.Server, int]:
    """A grpc.aio server (not started) on settings.host:settings.grpc.port (0: any free port).

    Message limits are set explicitly (gRPC's default receive limit is 4 MiB).
    Returns:
      (server, bound port); `server.trajgen_health` is its `Health`.
    """
    server = grpc.aio.server(options=[
        ("grpc.max_receive_message_length", settings.grpc.max_receive_message_bytes),
        ("grpc.max_send_message_length", settings.grpc.max_send_message_bytes),
        # gRPC sets SO_REUSEPORT by default: a second server on a port in use would then start
        # and share the port silently instead of failing.
        ("grpc.so_reuseport", 0),
        # A flood on one connection is shed before any Python runs: beyond this many concurrent
        # calls HTTP/2 refuses the stream (REFUSED_STREAM: nothing was processed; the client sees
        # UNAVAILABLE at once, safe to retry). Without it every call becomes a task on the event
        # loop, and at twice capacity they all queue there until their deadlines. 4x the
        # in-flight bound leaves room for streams and for cancelled calls not yet retired, so a
        # client below the in-flight bound is never refused.
        ("grpc.max_concurrent_streams", 4 * settings.grpc.max_in_flight),
    ])
    _add_servicer(TrajectoryServicer(settings, engine), server)
    health = Health()
    health_pb2_grpc.add_HealthServicer_to_server(health.servicer, server)
    reflection.enable_server_reflection(
        (SERVICE_NAME, health_pb2.DESCRIPTOR.services_by_name["Health"].full_name,
         reflection.SERVICE_NAME), server)
    host = settings.host
    address = f"[{host}]:{settings.grpc.port}" if ":" in host else f"{host}:{settings.grpc.port}"
    try:
        port = server.add_insecure_port(address)
    except RuntimeError as exc:  # grpc's message only says "Failed to bind"
        raise StartupError(f"gRPC cannot listen on {address}: the port is in use or the address "
                           "is not one of this host's") from exc
    server.trajgen_health = health  # type: ignore[attr-defined]
    return server, port
