"""gRPC transport: `create_server(settings, engine) -> (server, port)`; a thin servicer.

Each RPC converts its message to a dict, validates it with the same pydantic model as REST
(`schema.py`), awaits the engine and encodes. Errors go through the one ERROR_TABLE via
`context.abort`, with the failing field in the details and in "trajgen-field" trailing metadata.
Also served: grpc.health.v1 (NOT_SERVING until warm-up is done and during drain; the health
servicer is `server.trajgen_health`) and server reflection.
"""

from __future__ import annotations

import functools
import hmac
from collections.abc import AsyncIterator
from typing import Any

import grpc
import numpy as np
from google.protobuf import json_format, struct_pb2
from grpc_health.v1 import health_pb2, health_pb2_grpc
from grpc_health.v1._async import HealthServicer
from grpc_reflection.v1alpha import reflection

from trajgen import limits
from trajgen.config import Settings
from trajgen.engine.engine import Engine
from trajgen.errors import InvalidRequest, TrajgenError, Unauthenticated
from trajgen.transports import schema
from trajgen.transports.errors import lookup
from trajgen.transports.proto_codec import encode_plan, model_ref_message
from trajgen.transports.proto.trajgen.v1 import trajgen_pb2 as pb
from trajgen.transports.proto.trajgen.v1 import trajgen_pb2_grpc as pb_grpc

SERVICE_NAME = pb.DESCRIPTOR.services_by_name["TrajectoryService"].full_name
_PRIORITY = {pb.PRIORITY_UNSPECIFIED: "realtime", pb.PRIORITY_REALTIME: "realtime",
             pb.PRIORITY_BULK: "bulk"}
_GOAL_FIELDS = ("x", "y", "theta", "kappa0", "kappa_f")


def _goals(message: Any) -> list[dict[str, float]]:
    return [{k: getattr(g, k) for k in _GOAL_FIELDS} for g in message.goals]


def _timeout_ms(message: Any, context: grpc.aio.ServicerContext) -> float | None:
    """The request's timeout_ms, or the earlier of it and the gRPC deadline."""
    remaining = context.time_remaining()
    asked = message.timeout_ms if message.HasField("timeout_ms") else None
    if remaining is None:
        return asked
    # A deadline already past still reaches the engine as a tiny positive timeout: it expires.
    deadline_ms = min(max(remaining * 1e3, 1e-3), limits.MAX_TIMEOUT_MS)
    return deadline_ms if asked is None else min(asked, deadline_ms)


def generate_request_dict(message: pb.GenerateRequest,
                          context: grpc.aio.ServicerContext) -> dict[str, Any]:
    """A GenerateRequest as the REST body it means (validated by schema.GenerateRequest)."""
    data: dict[str, Any] = {"goals": _goals(message), "jacobians": message.jacobians,
                            "refine_steps": message.refine_steps,
                            "priority": _PRIORITY.get(message.priority, str(message.priority))}
    if message.HasField("num_samples"):
        data["num_samples"] = message.num_samples
    if message.HasField("vehicle"):
        data["vehicle"] = {"wheelbase": message.vehicle.wheelbase_m,
                           "max_steering_angle": message.vehicle.max_steering_angle_rad}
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


def _rpc(method):
    """Auth check, then the handler; every exception through the error table."""

    @functools.wraps(method)
    async def wrapper(self: TrajectoryServicer, request: Any, context: grpc.aio.ServicerContext):
        try:
            self._check_token(context)
            return await method(self, request, context)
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

    def _check_token(self, context: grpc.aio.ServicerContext) -> None:
        if self._token is None:
            return
        metadata = dict(context.invocation_metadata() or ())
        scheme, _, value = str(metadata.get("authorization", "")).partition(" ")
        if scheme.lower() != "bearer" or not hmac.compare_digest(value.strip().encode(),
                                                                 self._token):
            raise Unauthenticated("missing or wrong bearer token")

    async def _generate(self, request: pb.GenerateRequest,
                        context: grpc.aio.ServicerContext) -> pb.GenerateResponse:
        if request.states_encoding not in pb.StatesEncoding.values():
            raise InvalidRequest(f"unknown states_encoding {request.states_encoding}",
                                 field="states_encoding")
        body = schema.validate(schema.GenerateRequest, generate_request_dict(request, context))
        plan, timing = await self.engine.generate(body.goal_array(), body.variant(),
                                                  timeout_s=body.timeout_s,
                                                  priority=body.priority_level())
        return encode_plan(plan, timing, self.model, request.request_id,
                           states_bytes=request.states_encoding == pb.STATES_ENCODING_FLOAT32_LE)

    @_rpc
    async def Generate(self, request, context):
        return await self._generate(request, context)

    async def GenerateStream(self, request_iterator: AsyncIterator[pb.GenerateRequest],
                             context: grpc.aio.ServicerContext) -> AsyncIterator[pb.GenerateResponse]:
        """One answer per request, in order; an error ends the stream with its status."""
        try:
            self._check_token(context)
            async for request in request_iterator:
                yield await self._generate(request, context)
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
        body = schema.validate(schema.VjpRequest, vjp_request_dict(request, context))
        grads = await self.engine.vjp(body.goal_array(), body.cotangent_array(),
                                      refine_steps=body.refine_steps, timeout_s=body.timeout_s)
        return pb.ComputeVjpResponse(model=model_ref_message(self.model), goal_gradients=grads.ravel())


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
    ])
    pb_grpc.add_TrajectoryServiceServicer_to_server(TrajectoryServicer(settings, engine), server)
    health = Health()
    health_pb2_grpc.add_HealthServicer_to_server(health.servicer, server)
    reflection.enable_server_reflection(
        (SERVICE_NAME, health_pb2.DESCRIPTOR.services_by_name["Health"].full_name,
         reflection.SERVICE_NAME), server)
    host = settings.host
    port = server.add_insecure_port(f"[{host}]:{settings.grpc.port}" if ":" in host
                                    else f"{host}:{settings.grpc.port}")
    server.trajgen_health = health  # type: ignore[attr-defined]
    return server, port
