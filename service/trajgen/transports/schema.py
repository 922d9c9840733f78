"""The one request model of both transports (REST bodies; gRPC messages converted to dicts), the
documented response shapes, and the conversions to and from the engine's arrays.

Every number is finite and in the ranges of `trajgen.limits`; a failure names its field the same
way on both transports ("goals[3].theta", "vehicle.wheelbase").
"""

from __future__ import annotations

import itertools
import math
import operator
from typing import Any, Literal, NamedTuple

import numpy as np
from pydantic import BaseModel, ConfigDict, Field, ValidationError, field_validator

from trajgen import limits
from trajgen.engine import controls, optimize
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
    max_steering_rate: float | None = Field(
        None, gt=0, le=limits.MAX_STEERING_RATE_RAD_S,
        description="limit on |d delta/dt|, rad/s, checked along a speed profile (needs one)")
    max_lateral_accel: float | None = Field(
        None, gt=0, le=limits.MAX_LATERAL_ACCEL_MPS2,
        description="limit on v^2 |kappa|, m/s^2, checked along a speed profile (needs one)")

    def profile(self) -> limits.VehicleProfile:
        return limits.VehicleProfile(self.wheelbase, self.max_steering_angle)


class SpeedProfile(BaseModel):
    """A speed profile along each trajectory: the states then carry controls (t, v, a, delta,
    delta_rate). constant: v0 > 0. linear (in arc length): v0, vf > 0, a_max an optional limit.
    trapezoidal: accelerate at a_max from v0, cruise at v_max (default max(v0, vf)), brake at a_max
    to vf (default v0) at the goal; speeds may be 0."""

    model_config = _STRICT
    kind: Literal["constant", "trapezoidal", "linear"] = Field(description="profile kind")
    v0: float = Field(ge=0, le=limits.MAX_SPEED_MPS, description="speed at the start, m/s")
    vf: float | None = Field(None, ge=0, le=limits.MAX_SPEED_MPS,
                             description="speed at the goal, m/s (linear, trapezoidal)")
    a_max: float | None = Field(None, gt=0, le=limits.MAX_ACCEL_MPS2,
                                description="acceleration of the ramps (trapezoidal, required) or "
                                            "longitudinal limit (linear, optional), m/s^2")
    v_max: float | None = Field(None, ge=0, le=limits.MAX_SPEED_MPS,
                                description="cruise speed, m/s (trapezoidal)")

    def value(self) -> controls.SpeedProfile:
        return controls.SpeedProfile(self.kind, self.v0, self.vf, self.a_max, self.v_max)


def _profile_columns(speed_profile: SpeedProfile | None, vehicle: Vehicle | None) -> Any:
    v = vehicle or Vehicle()
    return controls.columns_for(None if speed_profile is None else speed_profile.value(),
                                max_steering_rate=v.max_steering_rate,
                                max_lateral_accel=v.max_lateral_accel)


class _Goals(BaseModel):
    model_config = _STRICT
    goals: list[Goal] = Field(min_length=1, max_length=limits.MAX_GOALS_PER_REQUEST,
                              description=f"1 to {limits.MAX_GOALS_PER_REQUEST} goals")

    def goal_array(self) -> np.ndarray:
        """`(n, 5)` float32 rows (x, y, theta, kappa0, kappa_f)."""
        return _goal_values(self.goals).astype(np.float32)


_GOAL_FIELDS = operator.attrgetter("x", "y", "theta", "kappa0", "kappa_f")


def _goal_values(goals: list[Any]) -> np.ndarray:
    """`(n, 5)` float64 (x, y, theta, kappa0, kappa_f) of objects with Goal's float attributes
    (one flat iterator into numpy: a list of tuples costs numpy about 30 % more to take apart)."""
    flat = itertools.chain.from_iterable(map(_GOAL_FIELDS, goals))
    return np.fromiter(flat, np.float64, 5 * len(goals)).reshape(-1, 5)


# Goal's bounds in the order of goal_array's columns, for goal_rows.
_GOAL_HIGH = np.array([_XY, _XY, _TH, _K, _K])


def _within_bounds(rows: np.ndarray) -> bool:
    """1 to the limit of goal rows `(n, 5)`, every value finite and within Goal's bounds."""
    return (1 <= len(rows) <= limits.MAX_GOALS_PER_REQUEST
            and bool(np.all(np.abs(rows) <= _GOAL_HIGH)))  # NaN and inf fail


def goal_rows(goals: Any) -> np.ndarray:
    """`_Goals(goals=goals).goal_array()` for objects with Goal's attributes (gRPC's Goal
    messages, whose fields are always floats), checked in bulk with numpy: 0.21 ms for 500
    goals against 0.93 ms through pydantic here. When any goal fails, pydantic validates the
    list, so the error names the field exactly as it would ("goals[3].theta").

    Returns:
      `(n, 5)` float32.
    """
    goals = list(goals)
    rows = _goal_values(goals)
    if _within_bounds(rows):
        return rows.astype(np.float32)
    return validate(_Goals, {"goals": goals}, from_attributes=True).goal_array()


# Bytes of one packed goal (`goals_float64_le`): five little-endian float64 values.
PACKED_GOAL_BYTES = 8 * len(limits.GOAL_COLUMNS)


def packed_goal_rows(data: bytes) -> np.ndarray:
    """`goal_rows` for gRPC's packed goals: `(n, 5)` little-endian float64 rows, checked in bulk;
    when a goal fails, pydantic validates them as `goal_rows` does, with the same errors.

    Raises:
      InvalidRequest: a length that is not whole rows, or no rows or more than the limit (field
        goals_float64_le); a value that is not finite or outside Goal's bounds (field
        goals[i].column, as for the message goals).
    Returns:
      `(n, 5)` float32.
    """
    if len(data) % PACKED_GOAL_BYTES:
        raise InvalidRequest(f"goals_float64_le has {len(data)} bytes, not whole goals of "
                             f"{PACKED_GOAL_BYTES} (5 float64 each)", field="goals_float64_le")
    rows = np.frombuffer(data, "<f8").reshape(-1, len(limits.GOAL_COLUMNS))
    if not 1 <= len(rows) <= limits.MAX_GOALS_PER_REQUEST:
        raise InvalidRequest(f"goals_float64_le holds {len(rows)} goals; 1 to "
                             f"{limits.MAX_GOALS_PER_REQUEST} are allowed",
                             field="goals_float64_le")
    if _within_bounds(rows):
        return rows.astype(np.float32)
    goals = [dict(zip(limits.GOAL_COLUMNS, row)) for row in rows.tolist()]
    return validate(_Goals, {"goals": goals}).goal_array()


class _Settings(BaseModel):
    model_config = _STRICT
    refine_steps: int = Field(0, ge=0, le=limits.MAX_REFINE_STEPS,
                              description="damped Newton steps after the network (0 = raw network)")
    timeout_ms: float | None = Field(None, gt=0, le=limits.MAX_TIMEOUT_MS,
                                     description="deadline from arrival, ms (default: server's)")

    @property
    def timeout_s(self) -> float | None:
        return None if self.timeout_ms is None else self.timeout_ms / 1e3


class _Options(_Goals, _Settings):
    """Goals and the settings every planning request has."""


class GenerateOptions(_Settings):
    """Everything of a GenerateRequest but the goals (gRPC validates those with `goal_rows`)."""

    num_samples: int = Field(limits.DEFAULT_NUM_SAMPLES, ge=0, le=limits.MAX_NUM_SAMPLES,
                             description="states per trajectory: 0 (none) or 2 to "
                                         f"{limits.MAX_NUM_SAMPLES}")
    jacobians: bool = Field(False, description="also return d(params, states)/d(goal)")
    vehicle: Vehicle | None = Field(None, description="feasibility profile (default F1TENTH)")
    priority: Literal["realtime", "bulk"] = Field(
        "realtime", description="queue class: realtime rows go before bulk rows")
    speed_profile: SpeedProfile | None = Field(
        None, description="with one, each trajectory carries controls and dynamic-limit flags")

    @field_validator("num_samples")
    @classmethod
    def _not_one(cls, value: int) -> int:
        if value == 1:
            raise ValueError("num_samples must be 0 or at least 2")
        return value

    def variant(self) -> Variant:
        v = self.vehicle or Vehicle()
        return Variant(self.num_samples, self.jacobians, self.refine_steps, v.profile(),
                       controls.kind_of(None if self.speed_profile is None
                                        else self.speed_profile.value()))

    def profile_columns(self) -> np.ndarray | None:
        """The speed profile's per-row numbers (None without one); InvalidRequest names fields."""
        return _profile_columns(self.speed_profile, self.vehicle)

    def priority_level(self) -> Priority:
        return Priority.REALTIME if self.priority == "realtime" else Priority.BULK


class GenerateRequest(_Goals, GenerateOptions):
    """POST /v1/trajectories:generate (gRPC Generate validates the same fields as GenerateOptions
    and `goal_rows`)."""


class VjpRequest(_Options):
    """POST /v1/trajectories:vjp and gRPC ComputeVjp: gradients of a loss of the states."""

    state_cotangents: list[list[list[float]]] = Field(
        description="(n, S, 4): dL/d(x, y, theta, kappa) at the S states of each goal, "
                    f"S in 2..{limits.MAX_NUM_SAMPLES} (the states of num_samples = S)")
    speed_profile: SpeedProfile | None = Field(
        None, description="the profile of the controls the control_cotangents refer to")
    vehicle: Vehicle | None = Field(None, description="its wheelbase steers the controls")
    control_cotangents: list[list[list[float]]] | None = Field(
        None, description="(n, S, 5): dL/d(t, v, a, delta, delta_rate) at the S states of each "
                          "goal (needs speed_profile)")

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

    def control_options(self) -> dict[str, Any]:
        """Planner.vjp's control keywords; InvalidRequest for a bad shape or profile."""
        _profile_columns(self.speed_profile, self.vehicle)
        if self.speed_profile is None:
            if self.control_cotangents is not None:
                raise InvalidRequest("control_cotangents need a speed_profile",
                                     field="control_cotangents")
            return {}
        out: dict[str, Any] = {"speed_profile": self.speed_profile.value(),
                               "vehicle": (self.vehicle or Vehicle()).profile()}
        if self.control_cotangents is not None:
            n, s = len(self.state_cotangents), len(self.state_cotangents[0])
            cc = self.control_cotangents
            if len(cc) != n or any(len(rows) != s for rows in cc) or \
                    any(len(row) != 5 for rows in cc for row in rows):
                raise InvalidRequest(f"control_cotangents must have shape ({n}, {s}, 5) like "
                                     "state_cotangents with 5 numbers (t, v, a, delta, "
                                     "delta_rate)", field="control_cotangents")
            out["control_cotangents"] = np.asarray(cc, np.float32)
        return out


class Point(BaseModel):
    """A point of a reference polyline, metres."""

    model_config = _STRICT
    x: float = Field(ge=-_XY, le=_XY)
    y: float = Field(ge=-_XY, le=_XY)


class Circle(BaseModel):
    """A circular obstacle, metres."""

    model_config = _STRICT
    x: float = Field(ge=-_XY, le=_XY)
    y: float = Field(ge=-_XY, le=_XY)
    radius: float = Field(gt=0, le=_XY)


_W = Field(1.0, ge=0, le=limits.MAX_COST_WEIGHT, description="weight of the term")


class TrackingCost(BaseModel):
    """Mean over states of the squared distance to the polyline (smooth min over segments)."""

    model_config = _STRICT
    polyline: list[Point] = Field(min_length=2, max_length=limits.MAX_POLYLINE_POINTS,
                                  description=f"2 to {limits.MAX_POLYLINE_POINTS} points")
    weight: float = _W


class ObstacleCost(BaseModel):
    """Mean over states of sum over circles of a softplus barrier on (radius + margin - dist)."""

    model_config = _STRICT
    circles: list[Circle] = Field(min_length=1, max_length=limits.MAX_OBSTACLES,
                                  description=f"1 to {limits.MAX_OBSTACLES} circles")
    margin: float = Field(limits.DEFAULT_OBSTACLE_MARGIN_M, ge=0, le=limits.MAX_OBSTACLE_MARGIN_M,
                          description="clearance added to each radius, metres")
    weight: float = _W


class SmoothnessCost(BaseModel):
    """Mean squared curvature and mean squared steering rate (the latter needs a speed profile)."""

    model_config = _STRICT
    curvature_weight: float = Field(0.0, ge=0, le=limits.MAX_COST_WEIGHT)
    steering_rate_weight: float = Field(0.0, ge=0, le=limits.MAX_COST_WEIGHT)


class PreferredGoalCost(BaseModel):
    """(x - xp)^2 + (y - yp)^2 + wrap(theta - thetap)^2 of the goal itself."""

    model_config = _STRICT
    x: float = Field(ge=-_XY, le=_XY)
    y: float = Field(ge=-_XY, le=_XY)
    theta: float = Field(0.0, ge=-_TH, le=_TH)
    weight: float = _W


class Cost(BaseModel):
    """The cost of a trajectory: any of the terms; at least one with a weight > 0."""

    model_config = _STRICT
    tracking: TrackingCost | None = None
    obstacles: ObstacleCost | None = None
    smoothness: SmoothnessCost | None = None
    preferred_goal: PreferredGoalCost | None = None

    def spec(self) -> optimize.CostSpec:
        t, o, sm, p = self.tracking, self.obstacles, self.smoothness, self.preferred_goal
        return optimize.CostSpec(
            tracking=None if t is None else optimize.Tracking(
                np.array([(q.x, q.y) for q in t.polyline]), t.weight),
            obstacles=None if o is None else optimize.Obstacles(
                np.array([(c.x, c.y, c.radius) for c in o.circles]), o.margin, o.weight),
            smoothness=None if sm is None else optimize.Smoothness(sm.curvature_weight,
                                                                   sm.steering_rate_weight),
            preferred_goal=None if p is None else optimize.PreferredGoal(p.x, p.y, p.theta,
                                                                         p.weight))


class OptimizeRequest(_Options):
    """POST /v1/goals:optimize and gRPC OptimizeGoals: gradient steps on candidate goals."""

    goals: list[Goal] = Field(min_length=1, max_length=limits.MAX_OPTIMIZE_GOALS,
                              description=f"1 to {limits.MAX_OPTIMIZE_GOALS} candidate goals; "
                                          "x, y, theta move, kappa0 and kappa_f stay")
    num_samples: int = Field(limits.DEFAULT_OPTIMIZE_NUM_SAMPLES, ge=2, le=limits.MAX_NUM_SAMPLES,
                             description="states the cost is evaluated on (and returned)")
    vehicle: Vehicle | None = Field(None, description="feasibility profile (default F1TENTH)")
    speed_profile: SpeedProfile | None = Field(None, description="as in generate")
    cost: Cost
    steps: int = Field(limits.DEFAULT_OPTIMIZE_STEPS, ge=1, le=limits.MAX_OPTIMIZE_STEPS,
                       description="at most this many gradient (Adam) steps")
    step_size: float = Field(limits.DEFAULT_OPTIMIZE_STEP_SIZE, gt=0,
                             le=limits.MAX_OPTIMIZE_STEP_SIZE,
                             description="Adam learning rate, metres / radians per step")
    time_budget_ms: float = Field(limits.DEFAULT_OPTIMIZE_TIME_MS, gt=0,
                                  le=limits.MAX_OPTIMIZE_TIME_MS,
                                  description="wall-clock budget of the steps (compilation "
                                              "excluded); the result so far is returned")

    def options(self) -> dict[str, Any]:
        """Engine.optimize's keywords (validated: InvalidRequest names the field)."""
        _profile_columns(self.speed_profile, self.vehicle)
        v = self.vehicle or Vehicle()
        return {"num_samples": self.num_samples, "refine_steps": self.refine_steps,
                "vehicle": v.profile(),
                "speed_profile": None if self.speed_profile is None else self.speed_profile.value(),
                "max_steering_rate": v.max_steering_rate, "max_lateral_accel": v.max_lateral_accel,
                "steps": self.steps, "step_size": self.step_size,
                "time_budget_s": self.time_budget_ms / 1e3}

    def cost_spec(self) -> optimize.CostSpec:
        spec = self.cost.spec()
        optimize.scenario_from(spec, has_profile=self.speed_profile is not None)  # validates
        return spec


def validate(model: type[BaseModel], data: Any, *, from_attributes: bool = False) -> Any:
    """Validate a dict (a decoded gRPC message) into `model`; InvalidRequest names the field.

    from_attributes: nested models may be given as objects with those attributes (gRPC's Goal
    messages), read as if they were dicts.
    """
    try:
        return model.model_validate(data, from_attributes=from_attributes)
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


class Controls(BaseModel):
    t: list[float] = Field(description="time from the start at each state, seconds")
    v: list[float] = Field(description="speed, m/s")
    a: list[float] = Field(description="acceleration dv/dt, m/s^2")
    delta: list[float] = Field(description="steering angle atan(L kappa), radians")
    delta_rate: list[float] = Field(description="steering rate d delta/dt, rad/s")


class Jacobians(BaseModel):
    params: list[list[float]] = Field(
        description="5 x 5: d(kappa0, kappa1, kappa2, kappa3, arc_length)/d(x, y, theta, kappa0, "
                    "kappa_f) of the goal")
    states: list[list[list[float]]] = Field(
        description="S x 4 x 5: d(x, y, theta, kappa) of each state / d goal")
    controls: list[list[list[float]]] | None = Field(
        None, description="S x 5 x 5: d(t, v, a, delta, delta_rate) of each state / d goal "
                          "(with a speed profile)")


class Trajectory(BaseModel):
    params: Params
    states: States | None = Field(description="null when num_samples = 0")
    endpoint_error: EndpointError
    in_domain: bool = Field(description="the goal lies in the model's trained domain")
    feasible: bool = Field(description="max |kappa| within the vehicle's limit")
    converged: bool = Field(description=f"endpoint within {limits.SERVING_TOLERANCE} m / rad")
    jacobians: Jacobians | None = Field(description="present when jacobians = true")
    controls: Controls | None = Field(
        None, description="with a speed profile (and num_samples > 0), else null")
    profile_feasible: bool | None = Field(
        None, description="no dynamic limit violated (with a speed profile, else null)")
    limit_violated: Literal["steering_rate", "lateral_accel", "longitudinal_accel"] | None = Field(
        None, description="the limit violated first along the arc length, null when none")
    violation_arc_length: float | None = Field(
        None, description="arc length of that first violation, metres; null when none")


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


class CostTerms(BaseModel):
    tracking: list[float] = Field(description="(n,) mean squared distance to the polyline, m^2")
    obstacles: list[float] = Field(description="(n,) mean summed obstacle barrier, m")
    curvature: list[float] = Field(description="(n,) mean squared curvature, 1/m^2")
    steering_rate: list[float] = Field(description="(n,) mean squared steering rate, (rad/s)^2")
    preferred_goal: list[float] = Field(description="(n,) squared distance to the preferred goal")


class OptimizeResponse(BaseModel):
    model: ModelRef
    goals: list[Goal] = Field(description="the improved goals (each one's lowest-cost iterate)")
    trajectories: list[Trajectory] = Field(description="of the improved goals, in order")
    cost_history: list[list[float]] = Field(
        description="(steps + 1, n): each goal's cost before every step and after the last")
    initial_terms: CostTerms = Field(description="unweighted terms at the given goals")
    final_terms: CostTerms = Field(description="unweighted terms at the improved goals")
    final_cost: list[float] = Field(description="(n,) weighted cost of the improved goals")
    best_index: int = Field(description="the goal with the lowest final cost")
    steps: int = Field(description="gradient steps taken")
    stopped: Literal["steps", "time_budget", "cancelled"] = Field(
        description="why the loop ended: all steps done, or the time budget ran out "
                    "('cancelled' only in-process, when the caller stops the loop; over the "
                    "API a passed deadline is a 504 / DEADLINE_EXCEEDED instead)")
    elapsed_ms: float = Field(description="time of the steps, ms (compilation excluded)")
    compile_ms: float = Field(description="compilation on first use of this shape, ms (else 0)")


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
    controls_t = (np.ascontiguousarray(plan.controls.transpose(0, 2, 1))
                  if has_states and plan.controls is not None else None)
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
            **_NO_PROFILE,
        }
        if plan.jacobian_params is not None:
            t["jacobians"] = {"params": plan.jacobian_params[i],
                              "states": np.ascontiguousarray(plan.jacobian_states[i])}
            if plan.jacobian_controls is not None:
                t["jacobians"]["controls"] = np.ascontiguousarray(plan.jacobian_controls[i])
        if plan.controls is not None:
            t.update(_profile_dict(plan, i, controls_t))
        trajectories.append(t)
    return {"model": model, "trajectories": trajectories,
            "timing": {"queue_ms": timing.queue_ms, "compute_ms": timing.compute_ms,
                       "batch_rows": int(timing.batch_rows)}}


_NO_PROFILE = {"controls": None, "profile_feasible": None, "limit_violated": None,
               "violation_arc_length": None}


def _profile_dict(plan: Plan, i: int, controls_t: np.ndarray | None) -> dict[str, Any]:
    """The speed-profile fields of trajectory i (controls_t: `(n, 5, S)` or None)."""
    code = int(plan.limit_violated[i])
    return {
        "controls": (None if controls_t is None
                     else {k: controls_t[i, j] for j, k in enumerate(limits.CONTROL_COLUMNS)}),
        "profile_feasible": bool(plan.profile_feasible[i]),
        "limit_violated": limits.PROFILE_LIMIT_NAMES[code - 1] if code else None,
        "violation_arc_length": float(plan.violation_arc_length[i]) if code else None,
    }


def optimize_to_dict(result: Any, model: dict[str, str]) -> dict[str, Any]:
    """The OptimizeResponse as plain data (numpy arrays inside; encode with orjson)."""
    names = limits.GOAL_COLUMNS

    def terms(a: np.ndarray) -> dict[str, np.ndarray]:
        return {k: np.ascontiguousarray(a[:, j]) for j, k in enumerate(optimize.TERM_NAMES)}

    trajectories = plan_to_dict(result.plan, _NO_TIMING, model)["trajectories"]
    return {"model": model,
            "goals": [dict(zip(names, g)) for g in result.goals.tolist()],
            "trajectories": trajectories, "cost_history": result.cost_history,
            "initial_terms": terms(result.initial_terms), "final_terms": terms(result.final_terms),
            "final_cost": result.final_cost, "best_index": int(result.best_index),
            "steps": int(result.steps), "stopped": result.stopped,
            "elapsed_ms": result.elapsed_s * 1e3, "compile_ms": result.compile_s * 1e3}


class _NoTiming(NamedTuple):
    queue_ms: float = 0.0
    compute_ms: float = 0.0
    batch_rows: int = 0


_NO_TIMING = _NoTiming()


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
                         "kernels": "native" if planner.native else "jax",
                         "parameters": meta.get("training", {}).get("parameters")},
        "accuracy": {"train_mse": log[-1].get("train_mse"), "validation_mse": log[-1].get("val_mse")},
        "batching": {"bucket_sizes": list(planner.buckets),
                     "max_batch_rows": batcher.max_batch_rows, "max_delay_s": batcher.max_delay_s,
                     "max_queue_rows": batcher.max_queue_rows,
                     "default_timeout_s": batcher.default_timeout_s,
                     "inline_max_rows": batcher.inline_max_rows},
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
                   "serving_tolerance": limits.SERVING_TOLERANCE,
                   "speed_profile_kinds": list(limits.SPEED_PROFILE_KINDS),
                   "max_speed_mps": limits.MAX_SPEED_MPS,
                   "max_accel_mps2": limits.MAX_ACCEL_MPS2,
                   "max_steering_rate_rad_s": limits.MAX_STEERING_RATE_RAD_S,
                   "max_lateral_accel_mps2": limits.MAX_LATERAL_ACCEL_MPS2,
                   "optimize": {"max_goals": limits.MAX_OPTIMIZE_GOALS,
                                "max_steps": limits.MAX_OPTIMIZE_STEPS,
                                "max_step_size": limits.MAX_OPTIMIZE_STEP_SIZE,
                                "max_time_budget_ms": limits.MAX_OPTIMIZE_TIME_MS,
                                "max_polyline_points": limits.MAX_POLYLINE_POINTS,
                                "max_obstacles": limits.MAX_OBSTACLES,
                                "max_cost_weight": limits.MAX_COST_WEIGHT}},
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
