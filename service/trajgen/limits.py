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
# States per trajectory when a request does not say.
DEFAULT_NUM_SAMPLES = 100
MAX_REFINE_STEPS = 10
# Row counts the planner compiles for (ahead of time at start-up), the powers of two to 4096;
# larger requests are split. A batch pads to at most twice its rows: in powers of 8, 600 goals
# ran in the 4096 bucket at 2.3x the time of the 1024 bucket (params + 100 states), 2.9x with
# Jacobians (docs/service.md); 13 buckets took the default variant's warm-up from 0.7 to 1.9 s.
BUCKET_SIZES: tuple[int, ...] = tuple(2**k for k in range(13))
# Which implementation the planner compiles: "auto" = the native CPU kernels (trajgen.native) when
# they are built and the backend is the CPU, else pure JAX; "native" = the kernels or an error at
# start-up; "jax" = pure JAX (the reference functions, any backend).
KERNEL_CHOICES: tuple[str, ...] = ("auto", "native", "jax")
DEFAULT_KERNELS = "auto"
# JAX's asynchronous dispatch on the CPU backend (jax_cpu_enable_async_dispatch). Off: a planner
# call runs on the thread that makes it. The planner waits for every result anyway, and a handoff
# to JAX's worker thread and back cost about 0.1 ms a call here (docs/benchmarks.md).
DEFAULT_CPU_ASYNC_DISPATCH = False
# Whether the engine pins its event-loop thread and its device thread to one CPU. Faster for small
# requests in process (trajgen.engine.affinity says why; docs/benchmarks.md measures both ways),
# but a pin does not move when other work comes to its CPU (served on a 2-core machine shared with
# its clients it was slower under load, docs/service.md): for processes with CPUs of their own.
DEFAULT_COLOCATE_THREADS = False
# The asyncio event loop `trajgen serve` runs on: "auto" = uvloop where it is installed (uvicorn's
# standard extra brings it on Linux and macOS), else asyncio's own; "uvloop" = it or an error at
# start-up; "asyncio" = the standard library's. uvloop schedules callbacks and wakes tasks in C:
# served gRPC 1-goal requests at 16-64 callers +15-30 %; in process the engine's batched 1-goal
# path +3-12 % and its max_batch_rows=1 path +25 % (docs/service.md, docs/benchmarks.md).
EVENT_LOOP_CHOICES: tuple[str, ...] = ("auto", "uvloop", "asyncio")
DEFAULT_EVENT_LOOP = "auto"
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
# Planning requests one transport works on at once (body received, not yet answered). A request
# arriving beyond it is rejected at once (429 / RESOURCE_EXHAUSTED) before its body is parsed: the
# device is rarely the bottleneck, the event loop is, and without this bound overload becomes an
# unbounded queue in front of the loop in which every request misses its deadline.
MAX_IN_FLIGHT_REQUESTS = 128
# The Retry-After hint of that rejection (s): a slot frees within a few requests' time.
IN_FLIGHT_RETRY_AFTER_S = 0.05

# Speed profiles and dynamic limits (trajgen.core.profile). Kinds a request may name:
SPEED_PROFILE_KINDS: tuple[str, ...] = ("constant", "trapezoidal", "linear")
# Per-row inputs that travel with the goal rows (goals (n, 5) -> rows (n, 11)) when a request has
# a speed profile: runtime numbers of one compiled function, so a new speed never recompiles.
PROFILE_COLUMNS: tuple[str, ...] = ("v0", "vf", "a_max", "v_max", "max_steering_rate",
                                    "max_lateral_accel")
# Controls at each sampled state: time s, speed m/s, acceleration m/s^2, steering angle rad and
# steering rate rad/s.
CONTROL_COLUMNS: tuple[str, ...] = ("t", "v", "a", "delta", "delta_rate")
# Dynamic limits a trajectory may violate, as responses name them (profile.Limit codes 1, 2, 3).
PROFILE_LIMIT_NAMES: tuple[str, ...] = ("steering_rate", "lateral_accel", "longitudinal_accel")
# Speeds (m/s) and accelerations (m/s^2) of a speed profile; far beyond any car-like robot.
MAX_SPEED_MPS = 100.0
MAX_ACCEL_MPS2 = 100.0
# Optional vehicle limits checked along a profiled trajectory.
MAX_STEERING_RATE_RAD_S = 100.0
MAX_LATERAL_ACCEL_MPS2 = 1000.0

# Goal optimisation (POST /v1/goals:optimize, gRPC OptimizeGoals; trajgen.engine.optimize).
MAX_OPTIMIZE_GOALS = 512  # candidate goals per request
DEFAULT_OPTIMIZE_NUM_SAMPLES = 32  # states per trajectory the cost is evaluated on
MAX_OPTIMIZE_STEPS = 200  # gradient steps per request
DEFAULT_OPTIMIZE_STEPS = 20
MAX_OPTIMIZE_STEP_SIZE = 10.0  # Adam learning rate, metres / radians per step
DEFAULT_OPTIMIZE_STEP_SIZE = 0.05
MAX_OPTIMIZE_TIME_MS = 30_000.0  # wall-clock budget of the gradient loop
DEFAULT_OPTIMIZE_TIME_MS = 5_000.0
# Reference polyline points and circular obstacles; both are padded to these sizes so that
# requests of any length share a few compiled functions.
MAX_POLYLINE_POINTS = 512
POLYLINE_BUCKETS: tuple[int, ...] = (8, 64, 512)
MAX_OBSTACLES = 256
OBSTACLE_BUCKETS: tuple[int, ...] = (8, 64, 256)
MAX_COST_WEIGHT = 1e6
DEFAULT_OBSTACLE_MARGIN_M = 0.2
MAX_OBSTACLE_MARGIN_M = 100.0
