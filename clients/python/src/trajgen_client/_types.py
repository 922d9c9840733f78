"""The typed values of the API: results as frozen dataclasses of numpy arrays, and options."""

from __future__ import annotations

from dataclasses import dataclass, fields
from typing import Literal

import numpy as np

Priority = Literal["realtime", "bulk"]
GOAL_COLUMNS = ("x", "y", "theta", "kappa0", "kappa_f")
PARAM_COLUMNS = ("kappa0", "kappa1", "kappa2", "kappa3", "arc_length")
STATE_COLUMNS = ("s", "x", "y", "theta", "kappa")


@dataclass(frozen=True)
class Vehicle:
    """Steering geometry for the feasibility flag (None in a call: the server's F1TENTH default).

    Attributes:
      wheelbase_m: distance between the axles, metres (> 0).
      max_steering_angle_rad: largest wheel angle, radians, in (0, pi/2).
    """

    wheelbase_m: float
    max_steering_angle_rad: float


@dataclass(frozen=True)
class ModelRef:
    """Which model answered: its name and the first 12 hex digits of its weights' SHA-256."""

    name: str
    version: str


@dataclass(frozen=True)
class Timing:
    """Server-side time of a generate call."""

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

    def __post_init__(self) -> None:
        for f in fields(self):
            value = getattr(self, f.name)
            if isinstance(value, np.ndarray):
                value.setflags(write=False)

    def __len__(self) -> int:
        return self.params.shape[0]
