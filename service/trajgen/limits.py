"""Every bound and default a user can hit, stated once; transports, CLI and engine import it."""

from __future__ import annotations

import math
from typing import NamedTuple


class VehicleProfile(NamedTuple):
    """A car-like robot's steering geometry.

    Attributes:
      wheelbase_m: distance between the axles, metres (> 0).
      max_steering_angle_rad: largest front-wheel angle, radians, in (0, pi/2).
    """

    wheelbase_m: float
    max_steering_angle_rad: float

    @property
    def max_curvature(self) -> float:
        """Largest |kappa| (1/m) the vehicle can follow: tan(delta_max) / L."""
        return math.tan(self.max_steering_angle_rad) / self.wheelbase_m


# F1TENTH: L = 0.33 m, delta_max = 0.4189 rad -> |kappa| <= 1.349 1/m.
DEFAULT_VEHICLE = VehicleProfile(wheelbase_m=0.33, max_steering_angle_rad=0.4189)

# Goal rows are (x, y, theta, kappa0, kappa_f); the last two default to 0 when a row has 3 or 4 columns.
GOAL_COLUMNS: tuple[str, ...] = ("x", "y", "theta", "kappa0", "kappa_f")
MIN_GOAL_COLUMNS = 3

# Trajectory parameters: curvature at s = 0, sf/3, 2sf/3, sf and the arc length sf.
PARAM_COLUMNS: tuple[str, ...] = ("kappa0", "kappa1", "kappa2", "kappa3", "arc_length")

# State columns of a sampled trajectory.
STATE_COLUMNS: tuple[str, ...] = ("s", "x", "y", "theta", "kappa")

# Exact solver defaults (float64): a goal is converged when max |endpoint residual| <= this.
SOLVER_TOLERANCE = 1e-6
SOLVER_MAX_ITERATIONS = 30

# Serving: a planned trajectory is "converged" when its endpoint is this close to the goal (m, rad).
SERVING_TOLERANCE = 1e-3
# Per-request limits of the planner (and so of both transports).
MAX_NUM_SAMPLES = 1000
MAX_REFINE_STEPS = 10
# Row counts the planner compiles for (ahead of time at start-up); larger requests are split.
BUCKET_SIZES: tuple[int, ...] = (1, 8, 64, 512, 4096)
# Compiled planner variants kept at once (each holds one executable per bucket); the least
# recently used one beyond this is dropped and compiles again on its next use.
MAX_COMPILED_VARIANTS = 32

# Service limits (both transports validate against these; GET /v1/model reports them).
MAX_GOALS_PER_REQUEST = 4096
# |x|, |y| of a goal (m); beyond this a spiral of that length is no local plan.
MAX_GOAL_XY_M = 1000.0
# |theta| of a goal (rad): a heading is given in [-pi, pi].
MAX_GOAL_THETA_RAD = math.pi
# |kappa0|, |kappa_f| of a goal (1/m): a turning radius of 10 cm; no car-like robot steers tighter.
MAX_GOAL_KAPPA = 10.0
# Per-request deadline bound (ms) a client may ask for.
MAX_TIMEOUT_MS = 60_000.0
# REST request bodies; the gRPC server receives messages up to the same size.
MAX_BODY_BYTES = 16 * 1024 * 1024
# gRPC responses: 4096 goals x 1000 states with Jacobians (4 x 5 floats each) is about 400 MB;
# clients must raise their receive limit (grpc default 4 MiB) to take large responses.
GRPC_MAX_SEND_MESSAGE_BYTES = 512 * 1024 * 1024
GRPC_MAX_RECEIVE_MESSAGE_BYTES = MAX_BODY_BYTES
