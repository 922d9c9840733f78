"""The one request model of both transports (REST bodies; gRPC messages converted to dicts), the
documented response shapes, and the conversions to and from the engine's arrays.

Every number is finite and in the ranges of `trajgen.limits`; a failure names its field the same
way on both transports ("goals[3].theta", "vehicle.wheelbase").
"""

from __future__ import annotations

import math
from typing import Any, Literal

import numpy as np
from pydantic import BaseModel, ConfigDict, Field, ValidationError, field_validator

from trajgen import limits
from trajgen.engine.batcher import Priority
from trajgen.engine.planner import Plan, Variant
from trajgen.errors import InvalidRequest
from trajgen.transports.errors import field_path

_STRICT = ConfigDict(extra="forbid", strict=True, allow_inf_nan=False)
_XY = limits.MAX_GOAL_XY_M
_TH = limits.MAX_GOAL_THETA_RAD
_K = limits.MAX_GOAL_KAPPA


class Goal(BaseModel):
    """A goal pose relative to the start (start at the origin heading along +x)."""

    model_config = _STRICT
    x: float = Field(ge=-_XY, le=_XY, description="goal x, metres")
    y: float = Field(ge=-_XY, le=_XY, description="goal y, metres")
    theta: float = Field(ge=-_TH, le=_TH, description="goal heading, radians")
    kappa0: float = Field(0.0, ge=-_K, le=_K, description="curvature at the start, 1/m")
    kappa_f: float = Field(0.0, ge=-_K, le=_K, description="curvature at the goal, 1/m")


class Vehicle(BaseModel):
    """Steering geometry for the feasibility flag (default F1TENTH)."""

    model_config = _STRICT
    wheelbase: float = Field(limits.DEFAULT_VEHICLE.wheelbase_m, gt=0, le=100,
                             description="distance between the axles, metres")
    max_steering_angle: float = Field(limits.DEFAULT_VEHICLE.max_steering_angle_rad, gt=0,
                                      lt=math.pi / 2, description="largest wheel angle, radians")


class _Options(BaseModel):
    model_config = _STRICT
    goals: list[Goal] = Field(min_length=1, max_length=limits.MAX_GOALS_PER_REQUEST,
                              description=f"1 to {limits.MAX_GOALS_PER_REQUEST} goals")
    refine_steps: int = Field(0, ge=0, le=limits.MAX_REFINE_STEPS,
                              description="damped Newton steps after the network (0 = raw network)")
    timeout_ms: float | None = Field(None, gt=0, le=limits.MAX_TIMEOUT_MS,
                                     description="deadline from arrival, ms (default: server's)")

    def goal_array(self) -> np.ndarray:
        """`(n, 5)` float32 rows (x, y, theta, kappa0, kappa_f)."""
        return np.array([(g.x, g.y, g.theta, g.kappa0, g.kappa_f) for g in self.goals], np.float32)

    @property
    def timeout_s(self) -> float | None:
        return None if self.timeout_ms is None else self.timeout_ms / 1e3


class GenerateRequest(_Options):
    """POST /v1/trajectories:generate and gRPC Generate."""

    num_samples: int = Field(100, ge=0, le=limits.MAX_NUM_SAMPLES,
                             description="states per trajectory: 0 (none) or 2 to "
                                         f"{limits.MAX_NUM_SAMPLES}")
    jacobians: bool = Field(False, description="also return d(params, states)/d(goal)")
    vehicle: Vehicle | None = Field(None, description="feasibility profile (default F1TENTH)")
    priority: Literal["realtime", "bulk"] = Field(
        "realtime", description="queue class: realtime rows go before bulk rows")

    @field_validator("num_samples")
    @classmethod
    def _not_one(cls, value: int) -> int:
        if value == 1:
            raise ValueError("num_samples must be 0 or at least 2")
        return value

    def variant(self) -> Variant:
        v = self.vehicle or Vehicle()
        return Variant(self.num_samples, self.jacobians, self.refine_steps,
                       limits.VehicleProfile(v.wheelbase, v.max_steering_angle))

    def priority_level(self) -> Priority:
        return Priority.REALTIME if self.priority == "realtime" else Priority.BULK


class VjpRequest(_Options):
    """POST /v1/trajectories:vjp and gRPC ComputeVjp: gradients of a loss of the states."""

    state_cotangents: list[list[list[float]]] = Field(
        description="(n, S, 4): dL/d(x, y, theta, kappa) at the S states of each goal, "
                    f"S in 2..{limits.MAX_NUM_SAMPLES} (the states of num_samples = S)")

    def cotangent_array(self) -> np.ndarray:
        """`(n, S, 4)` float32; raises InvalidRequest for a ragged or wrong shape."""
        n = len(self.goals)
        if len(self.state_cotangents) != n:
            raise InvalidRequest(f"state_cotangents has {len(self.state_cotangents)} rows, goals "
                                 f"has {n}", field="state_cotangents")
        s = len(self.state_cotangents[0])
        if not 2 <= s <= limits.MAX_NUM_SAMPLES:
            raise InvalidRequest(f"state_cotangents must have 2 to {limits.MAX_NUM_SAMPLES} states "
                                 f"per goal, got {s}", field="state_cotangents[0]")
        for i, rows in enumerate(self.state_cotangents):
            if len(rows) != s:
                raise InvalidRequest(f"every goal needs {s} state cotangents, got {len(rows)}",
                                     field=f"state_cotangents[{i}]")
            for j, row in enumerate(rows):
                if len(row) != 4:
                    raise InvalidRequest("a state cotangent has 4 numbers (x, y, theta, kappa)",
                                         field=f"state_cotangents[{i}][{j}]")
        return np.asarray(self.state_cotangents, np.float32)


def validate(model: type[BaseModel], data: Any) -> Any:
    """Validate a dict (a decoded gRPC message) into `model`; InvalidRequest names the field."""
    try:
        return model.model_validate(data)
    except ValidationError as exc:
        raise invalid_from(exc.errors()) from None


def invalid_from(errors: Any) -> InvalidRequest:
    """The first pydantic error as InvalidRequest with a field path ("goals[0].x")."""
    first = list(errors)[0]
    loc = tuple(first.get("loc", ()))
    if loc and loc[0] == "body":
        loc = loc[1:]
    if first.get("type") == "json_invalid":
        loc = ()
    field = field_path(loc)
    return InvalidRequest(f"{field}: {first.get('msg', 'invalid')}", field=field)


# ------------------------------------------------------------------ responses (documented shapes)


class Params(BaseModel):
    kappa0: float = Field(description="curvature at s = 0, 1/m")
    kappa1: float = Field(description="curvature at s = sf/3, 1/m")
    kappa2: float = Field(description="curvature at s = 2 sf/3, 1/m")
    kappa3: float = Field(description="curvature at s = sf, 1/m")
    arc_length: float = Field(description="arc length sf, metres")


class States(BaseModel):
    s: list[float] = Field(description="arc length at each state, metres")
    x: list[float] = Field(description="x, metres")
    y: list[float] = Field(description="y, metres")
    theta: list[float] = Field(description="heading, radians")
    kappa: list[float] = Field(description="curvature, 1/m")


class EndpointError(BaseModel):
    x: float = Field(description="|endpoint x - goal x|, metres")
    y: float = Field(description="|endpoint y - goal y|, metres")
    theta: float = Field(description="|endpoint heading - goal heading|, radians")


class Jacobians(BaseModel):
    params: list[list[float]] = Field(
        description="5 x 5: d(kappa0, kappa1, kappa2, kappa3, arc_length)/d(x, y, theta, kappa0, "
                    "kappa_f) of the goal")
    states: list[list[list[float]]] = Field(
        description="S x 4 x 5: d(x, y, theta, kappa) of each state / d goal")


class Trajectory(BaseModel):
    params: Params
    states: States | None = Field(description="null when num_samples = 0")
    endpoint_error: EndpointError
    in_domain: bool = Field(description="the goal lies in the model's trained domain")
    feasible: bool = Field(description="max |kappa| within the vehicle's limit")
    converged: bool = Field(description=f"endpoint within {limits.SERVING_TOLERANCE} m / rad")
    jacobians: Jacobians | None = Field(description="present when jacobians = true")


class Timing(BaseModel):
    queue_ms: float = Field(description="time from admission to execution, ms")
    compute_ms: float = Field(description="device time, ms")
    batch_rows: int = Field(description="rows of the largest batch the request ran in")


class ModelRef(BaseModel):
    name: str
    version: str


class GenerateResponse(BaseModel):
    model: ModelRef
    trajectories: list[Trajectory] = Field(description="one per goal, in request order")
    timing: Timing


class VjpResponse(BaseModel):
    model: ModelRef
    goal_gradients: list[list[float]] = Field(
        description="(n, 5): dL/d(x, y, theta, kappa0, kappa_f) of each goal")


class Problem(BaseModel):
    """RFC 9457 problem document of every error response."""

    type: str
    title: str
    status: int
    detail: str
    field: str | None = Field(description="the request field that failed, e.g. goals[0].x")


def plan_to_dict(plan: Plan, timing: Any, model: dict[str, str]) -> dict[str, Any]:
    """The GenerateResponse as plain data (numpy arrays inside; encode with orjson)."""
    n = plan.params.shape[0]
    has_states = plan.states is not None and plan.states.shape[1] > 0
    states = np.ascontiguousarray(plan.states.transpose(0, 2, 1)) if has_states else None
    names = limits.STATE_COLUMNS
    trajectories = []
    for i in range(n):
        p, e = plan.params[i].tolist(), plan.endpoint_error[i].tolist()
        t = {
            "params": dict(zip(limits.PARAM_COLUMNS, p)),
            "states": ({k: states[i, j] for j, k in enumerate(names)} if has_states else None),
            "endpoint_error": {"x": e[0], "y": e[1], "theta": e[2]},
            "in_domain": bool(plan.in_domain[i]),
            "feasible": bool(plan.feasible[i]),
            "converged": bool(plan.converged[i]),
            "jacobians": None,
        }
        if plan.jacobian_params is not None:
            t["jacobians"] = {"params": plan.jacobian_params[i],
                              "states": np.ascontiguousarray(plan.jacobian_states[i])}
        trajectories.append(t)
    return {"model": model, "trajectories": trajectories,
            "timing": {"queue_ms": timing.queue_ms, "compute_ms": timing.compute_ms,
                       "batch_rows": int(timing.batch_rows)}}


def model_info(planner: Any, batcher: Any, settings: Any) -> dict[str, Any]:
    """GET /v1/model and gRPC GetModel: what the model is, its domain, accuracy, limits.

    Args:
      planner: the engine's Planner; batcher: its BatcherConfig; settings: the service Settings
        (which may override the transport limits).
    """
    meta = planner.metadata
    cfg = planner.config
    log = meta.get("training", {}).get("log") or [{}]
    return {
        "model": model_ref(planner),
        "trained_domain": meta.get("trained_domain"),
        "architecture": {"kind": "IRBFN", "kernel": cfg.kernel, "head": cfg.head,
                         "inputs": list(cfg.input_names), "outputs": list(cfg.output_names),
                         "centres_per_region": cfg.centres_per_region,
                         "parameters": meta.get("training", {}).get("parameters")},
        "accuracy": {"train_mse": log[-1].get("train_mse"), "validation_mse": log[-1].get("val_mse")},
        "batching": {"bucket_sizes": list(planner.buckets),
                     "max_batch_rows": batcher.max_batch_rows, "max_delay_s": batcher.max_delay_s,
                     "max_queue_rows": batcher.max_queue_rows,
                     "default_timeout_s": batcher.default_timeout_s},
        "limits": {"max_goals_per_request": limits.MAX_GOALS_PER_REQUEST,
                   "max_num_samples": limits.MAX_NUM_SAMPLES,
                   "max_refine_steps": limits.MAX_REFINE_STEPS,
                   "max_goal_xy_m": limits.MAX_GOAL_XY_M,
                   "max_goal_theta_rad": limits.MAX_GOAL_THETA_RAD,
                   "max_goal_kappa": limits.MAX_GOAL_KAPPA,
                   "max_timeout_ms": limits.MAX_TIMEOUT_MS,
                   "max_body_bytes": settings.http.max_body_bytes,
                   "grpc_max_receive_message_bytes": settings.grpc.max_receive_message_bytes,
                   "grpc_max_send_message_bytes": settings.grpc.max_send_message_bytes,
                   "serving_tolerance": limits.SERVING_TOLERANCE},
    }


def model_ref(planner: Any) -> dict[str, str]:
    """{name, version}: the model directory's name and the first 12 hex digits of its weights'
    SHA-256 (from model.json; the package version when the model has no file)."""
    import json

    from trajgen import __version__

    version = __version__
    if planner.path is not None:
        try:
            version = json.loads((planner.path / "model.json").read_text())["weights_sha256"][:12]
        except (OSError, ValueError, KeyError, TypeError):
            pass
    return {"name": planner.path.name if planner.path is not None else "default",
            "version": version}
