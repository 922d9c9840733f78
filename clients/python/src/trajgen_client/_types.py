"""The typed values of the API: results as frozen dataclasses of numpy arrays, and options."""

from __future__ import annotations

from collections.abc import Sequence
from dataclasses import dataclass, fields
from typing import Literal

import numpy as np

Priority = Literal["realtime", "bulk"]
SpeedProfileKind = Literal["constant", "trapezoidal", "linear"]
StopReason = Literal["steps", "time_budget", "cancelled"]
GOAL_COLUMNS = ("x", "y", "theta", "kappa0", "kappa_f")
PARAM_COLUMNS = ("kappa0", "kappa1", "kappa2", "kappa3", "arc_length")
STATE_COLUMNS = ("s", "x", "y", "theta", "kappa")
CONTROL_COLUMNS = ("t", "v", "a", "delta", "delta_rate")
SPEED_PROFILE_KINDS: tuple[str, ...] = ("constant", "trapezoidal", "linear")
# The names in `GenerateResult.limit_violated`: REST's strings; gRPC's ProfileLimit 1, 2, 3.
PROFILE_LIMITS: tuple[str, ...] = ("steering_rate", "lateral_accel", "longitudinal_accel")
# The unweighted terms of an optimisation's cost, as in `CostTerms`.
COST_TERMS: tuple[str, ...] = ("tracking", "obstacles", "curvature", "steering_rate",
                               "preferred_goal")

Table = np.ndarray | Sequence[Sequence[float]]


def _freeze(value: object) -> None:
    """Make every numpy array field of a dataclass read-only."""
    for f in fields(value):  # type: ignore[arg-type]
        array = getattr(value, f.name)
        if isinstance(array, np.ndarray):
            array.setflags(write=False)


@dataclass(frozen=True)
class Vehicle:
    """Steering geometry and dynamic limits (None in a call: the server's F1TENTH default).

    The defaults are the server's (`trajgen.limits.DEFAULT_VEHICLE`), so `Vehicle(
    max_steering_rate_rad_s=0.5)` changes only the limit, and reuses the compiled default variant.

    Attributes:
      wheelbase_m: distance between the axles, metres (> 0); also steers delta = atan(L kappa).
      max_steering_angle_rad: largest wheel angle, radians, in (0, pi/2): the `feasible` flag.
      max_steering_rate_rad_s: limit on |d delta/dt| along a speed profile, rad/s (needs one;
        None: not checked). REST and error fields: `vehicle.max_steering_rate`.
      max_lateral_accel_mps2: limit on v^2 |kappa| along a speed profile, m/s^2 (needs one;
        None: not checked). REST and error fields: `vehicle.max_lateral_accel`.
    """

    wheelbase_m: float = 0.33
    max_steering_angle_rad: float = 0.4189
    max_steering_rate_rad_s: float | None = None
    max_lateral_accel_mps2: float | None = None


@dataclass(frozen=True)
class SpeedProfile:
    """A speed along each trajectory; results then carry controls (t, v, a, delta, delta_rate).

    The fields are the service's (`speed_profile` in docs/service.md, "Speed profiles and
    controls"); the server checks them and names the field ("speed_profile.vf").

    Attributes:
      kind: "constant" (v = v0 > 0), "linear" (v linear in arc length from v0 to vf, both > 0) or
        "trapezoidal" (ramps at a_max from v0 up to v_max and down to vf; speeds may be 0).
      v0: speed at the start, m/s.
      vf: speed at the goal, m/s (linear: required; trapezoidal: default v0).
      a_max: ramp acceleration (trapezoidal, required) or longitudinal limit (linear, optional),
        m/s^2.
      v_max: cruise speed of a trapezoidal profile, m/s (default max(v0, vf)).
    """

    kind: SpeedProfileKind
    v0: float
    vf: float | None = None
    a_max: float | None = None
    v_max: float | None = None


# ------------------------------------------------------------------------------ cost (optimize)
# Weights and the margin default to None: the server's default (1; margin 0.2 m) applies.


@dataclass(frozen=True, eq=False)
class TrackingCost:
    """Stay near a reference polyline: mean squared distance of the states to it.

    Attributes:
      polyline: `(P, 2)` points (x, y), metres, 2 <= P <= 512.
      weight: >= 0 (None: 1).
    """

    polyline: Table
    weight: float | None = None


@dataclass(frozen=True, eq=False)
class ObstacleCost:
    """Keep clear of circles: mean over states of a soft barrier on radius + margin - distance.

    Attributes:
      circles: `(K, 3)` rows (x, y, radius), metres, radius > 0, 1 <= K <= 256.
      margin: clearance added to every radius, metres (None: 0.2).
      weight: >= 0 (None: 1).
    """

    circles: Table
    margin: float | None = None
    weight: float | None = None


@dataclass(frozen=True)
class SmoothnessCost:
    """Mean squared curvature (1/m^2) and mean squared steering rate ((rad/s)^2; the latter needs
    a speed profile). Both weights default to 0."""

    curvature_weight: float = 0.0
    steering_rate_weight: float = 0.0


@dataclass(frozen=True)
class PreferredGoalCost:
    """Stay near a preferred goal: (x - xp)^2 + (y - yp)^2 + wrap(theta - thetap)^2 of the goal.

    Attributes:
      x, y: metres; theta: radians.
      weight: >= 0 (None: 1).
    """

    x: float
    y: float
    theta: float = 0.0
    weight: float | None = None


@dataclass(frozen=True, eq=False)
class Cost:
    """The cost of a trajectory: any of the terms (absent: weight 0); one weight must be > 0.

    `cost(g) = w_track tracking + w_obs obstacles + w_curv curvature + w_rate steering_rate +
    w_pref preferred_goal` (docs/goal-selection.md). Error fields: "cost.tracking.weight", ...
    """

    tracking: TrackingCost | None = None
    obstacles: ObstacleCost | None = None
    smoothness: SmoothnessCost | None = None
    preferred_goal: PreferredGoalCost | None = None


# ------------------------------------------------------------------------------ results


@dataclass(frozen=True)
class ModelRef:
    """Which model answered: its name and the first 12 hex digits of its weights' SHA-256."""

    name: str
    version: str


@dataclass(frozen=True)
class Timing:
    """Server-side time of a generate call (zeros for the trajectories of an optimize call)."""

    queue_ms: float  # admission to execution
    compute_ms: float  # device time
    batch_rows: int  # rows of the largest batch the request ran in


@dataclass(frozen=True, eq=False)
class GenerateResult:
    """Trajectories for n goals, in request order; every array is read-only.

    Attributes:
      params: `(n, 5)` float32 kappa0, kappa1, kappa2, kappa3 (1/m) and arc_length (m).
      states: `(n, S, 5)` float32 s, x, y, theta, kappa at S = num_samples points (S may be 0).
      endpoint_error: `(n, 3)` float32 |endpoint - goal| in x, y (m) and theta (rad).
      in_domain: `(n,)` bool, the goal lies in the model's trained domain.
      feasible: `(n,)` bool, max |kappa| within the vehicle's steering limit.
      converged: `(n,)` bool, endpoint within the serving tolerance (1 mm / 1 mrad).
      jacobian_params: `(n, 5, 5)` float32 d params / d goal (x, y, theta, kappa0, kappa_f),
        or None unless asked for.
      jacobian_states: `(n, S, 4, 5)` float32 d (x, y, theta, kappa) / d goal, or None.
      timing: server-side queue and compute time.
      model: the model that answered.
      controls: `(n, S, 5)` float32 t (s), v (m/s), a (m/s^2), delta (rad), delta_rate (rad/s)
        at the states; None without a speed profile.
      profile_feasible: `(n,)` bool, no dynamic limit violated; None without a speed profile.
      limit_violated: `(n,)` object array, the limit violated first along the arc length (one of
        PROFILE_LIMITS: "steering_rate", "lateral_accel", "longitudinal_accel") or None; None
        without a speed profile.
      violation_arc_length: `(n,)` float32 arc length of that violation, m (NaN where none);
        None without a speed profile.
      jacobian_controls: `(n, S, 5, 5)` float32 d controls / d goal, with jacobians and a speed
        profile (else None).
    """

    params: np.ndarray
    states: np.ndarray
    endpoint_error: np.ndarray
    in_domain: np.ndarray
    feasible: np.ndarray
    converged: np.ndarray
    jacobian_params: np.ndarray | None
    jacobian_states: np.ndarray | None
    timing: Timing
    model: ModelRef
    controls: np.ndarray | None = None
    profile_feasible: np.ndarray | None = None
    limit_violated: np.ndarray | None = None
    violation_arc_length: np.ndarray | None = None
    jacobian_controls: np.ndarray | None = None

    def __post_init__(self) -> None:
        _freeze(self)

    def __len__(self) -> int:
        return self.params.shape[0]


@dataclass(frozen=True, eq=False)
class CostTerms:
    """The unweighted cost terms of n goals, each `(n,)` float32 (read-only)."""

    tracking: np.ndarray  # mean squared distance to the polyline, m^2
    obstacles: np.ndarray  # mean summed obstacle barrier, m
    curvature: np.ndarray  # mean squared curvature, 1/m^2
    steering_rate: np.ndarray  # mean squared steering rate, (rad/s)^2
    preferred_goal: np.ndarray  # squared distance of the goal to the preferred one

    def __post_init__(self) -> None:
        _freeze(self)


@dataclass(frozen=True, eq=False)
class OptimizeResult:
    """What `optimize_goals` returns: improved goals and their trajectories; arrays read-only.

    Attributes:
      goals: `(n, 5)` float32 the improved goals (x, y, theta, kappa0, kappa_f), each one's
        lowest-cost iterate; kappa0 and kappa_f as given.
      trajectories: of those goals, as `generate` returns them (controls with a speed profile;
        no Jacobians; timing zeros).
      cost_history: `(steps + 1, n)` float32 each goal's cost before every step and after the last.
      initial_terms: the unweighted terms at the given goals.
      final_terms: the unweighted terms at the improved goals.
      final_cost: `(n,)` float32 weighted cost of the improved goals (never above cost_history[0]).
      best_index: the goal with the lowest final cost (the selection).
      steps: gradient steps taken.
      stopped: why the loop ended: "steps" (all taken) or "time_budget" (the schema also names
        "cancelled", which only an in-process caller sees).
      elapsed_ms: time of the steps on the server, ms (compilation excluded).
      compile_ms: compilation on first use of this shape, ms (else 0).
      model: the model that answered.
    """

    goals: np.ndarray
    trajectories: GenerateResult
    cost_history: np.ndarray
    initial_terms: CostTerms
    final_terms: CostTerms
    final_cost: np.ndarray
    best_index: int
    steps: int
    stopped: StopReason
    elapsed_ms: float
    compile_ms: float
    model: ModelRef

    def __post_init__(self) -> None:
        _freeze(self)

    def __len__(self) -> int:
        return self.goals.shape[0]

    @property
    def best_goal(self) -> np.ndarray:
        """`(5,)` the selected goal, `goals[best_index]`."""
        return self.goals[self.best_index]
