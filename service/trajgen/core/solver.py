"""The exact cubic-spiral solver: batched damped Newton on (kappa1, kappa2, arc_length).

For a goal (x, y, theta, kappa0, kappa_f) the boundary curvatures are fixed (kappa0 = goal kappa0,
kappa3 = kappa_f) and the three unknowns z = (kappa1, kappa2, sf) solve endpoint(params) = goal pose
(Kelly & Nagy). The 3x3 Jacobian comes from `jax.jacfwd` of the quadrature (tests compare it with
finite differences); each Newton step is damped by a backtracking line search on |r|^2 that also
keeps sf inside (0, 4 d].

Inside jit failure is a value (`Status`), never an exception. `solve` is the host-level driver: it
pads batches to a few fixed sizes (no recompiles), runs a short first pass, continues only the goals
still iterating, and retries the failed ones from fallback initial guesses.
"""

from __future__ import annotations

import enum
import functools
import math
from collections.abc import Callable
from typing import NamedTuple

import jax
import jax.numpy as jnp
import numpy as np

from trajgen.core import spiral
from trajgen.errors import InvalidRequest
from trajgen.limits import (
    DEFAULT_VEHICLE,
    GOAL_COLUMNS,
    MIN_GOAL_COLUMNS,
    SOLVER_MAX_ITERATIONS,
    SOLVER_TOLERANCE,
    VehicleProfile,
)

Array = jax.Array
# params (5,) -> (endpoint (3,), d endpoint / d params (3, 5)), as spiral.endpoint_and_jacobian
EndpointFn = Callable[[Array], tuple[Array, Array]]


class Status(enum.IntEnum):
    """Per-goal outcome of the solver (diffrax-style: failure is a value)."""

    CONVERGED = 0  # max |endpoint residual| <= tolerance with 0 < sf <= 4 d
    MAX_ITERATIONS = 1  # still improving when the iteration budget ran out
    STALLED = 2  # no step length along the Newton direction reduced the residual
    SINGULAR = 3  # the 3x3 Jacobian was (numerically) singular
    NOT_FINITE = 4  # the iterate or residual became NaN/inf
    BAD_LENGTH = 5  # the solution needs sf <= 0 or sf > MAX_LENGTH_RATIO * d (a loop)
    UNRESOLVED = 6  # the spiral curls too fast for the verification quadrature to vouch for it


_RUNNING = -1
# Backtracking spread over iterations: each iteration tries ONE step, scale * Newton step. If it does
# not reduce |r|^2 enough (Armijo) the iterate stays and the scale shrinks by STEP_SHRINK; after a
# success the scale doubles back towards 1. The residual and Jacobian at the trial point come from
# one quadrature pass, so an iteration costs one evaluation (a vectorised multi-step line search
# cost five). A goal whose scale falls below MIN_STEP_SCALE has stalled.
STEP_SHRINK = 0.25
MIN_STEP_SCALE = 1e-4
# Armijo constant on |r|^2 (its directional derivative along the Newton step is -2 |r|^2).
ARMIJO = 1e-4
# A spiral longer than this many times the straight distance is a loop, not an answer.
MAX_LENGTH_RATIO = 4.0
# Iterate until the residual is this far below the tolerance, a margin for the independent
# re-check in the tests (the working quadrature itself is exact to ~1e-13 where it is trusted).
STOP_FACTOR = 0.1
# Iteration budgets of successive passes (the last one gets whatever is left of max_iterations);
# after each pass only the goals still improving continue, on a compacted batch. Tuned on the
# measured distribution (most goals converge in 4-6 iterations from the first guess, a tail in 20).
PASS_ITERATIONS = (5, 3, 3, 4, 6, 9)
# Fallback starts get this many iterations at most: they are tried on the few goals the first guess
# did not solve, most of which have no solution at all and would otherwise spend the full budget
# five times over; goals a fallback rescues converge in well under this (measured).
FALLBACK_ITERATIONS = 20
# Converged goals whose spiral is longer than this many times the straight distance are retried
# from SHORTER_FALLBACKS too: about half of them have a shorter solution (measured on the paper's
# grid), and the shortest is what a planner wants and what keeps a LUT on one branch.
RETRY_LENGTH_RATIO = 2.0
# The working quadrature is exact to round-off when the heading turns at most this much per panel
# (8-point Gauss-Legendre: 2.5 rad -> ~1e-15); converged goals beyond it are re-checked with a
# finer quadrature (VERIFY_PANELS resolves max |kappa| sf <= 48 rad, see spiral.MAX_TURN_PER_PANEL)
# and polished with up to POLISH_ITERATIONS Newton steps on it.
EXACT_TURN_PER_PANEL = 2.5
VERIFY_PANELS = 12
POLISH_ITERATIONS = 8
# Rows are padded to a power of two up to PAD_QUANTUM, then to a multiple of PAD_QUANTUM, in
# chunks of at most MAX_BATCH: few compiled shapes, little padding.
PAD_QUANTUM = 1024
MAX_BATCH = 16384


class SolveResult(NamedTuple):
    """What `solve` returns, numpy arrays for n goals.

    Attributes:
      params: `(n, 5)` (kappa0, kappa1, kappa2, kappa3, arc_length); meaningful where converged.
      residual: `(n,)` max |endpoint - goal| over (x, y, theta), metres / radians.
      status: `(n,)` int8 `Status` values.
      iterations: `(n,)` Newton iterations used, over all attempts.
      converged: `(n,)` bool, status == CONVERGED.
      feasible: `(n,)` bool, converged and max |kappa| within the vehicle's limit.
    """

    params: np.ndarray
    residual: np.ndarray
    status: np.ndarray
    iterations: np.ndarray
    converged: np.ndarray
    feasible: np.ndarray


# Up to this many values, `_all_finite` sums them in Python (0.25 us for one goal row) rather than
# running numpy's isfinite and all (1 us): it runs for every request.
SMALL_FINITE_CHECK = 64


def _all_finite(values: np.ndarray) -> bool:
    """No NaN or infinity in `values`.

    A finite sum has none (NaN and infinities propagate, and +inf and -inf together make NaN);
    a sum that is not finite may also have overflowed, so numpy then decides.
    """
    if values.size <= SMALL_FINITE_CHECK and math.isfinite(sum(values.ravel().tolist())):
        return True
    return bool(np.isfinite(values).all())


# dtype argument -> the dtype object whose arrays take as_goal_array's fast path (compared by
# identity: `is` costs a third of `==` against a type, once per request)
_DTYPES = {np.float32: np.dtype(np.float32), np.float64: np.dtype(np.float64)}
_GOAL_WIDTH = len(GOAL_COLUMNS)


def as_goal_array(goals: object, *, dtype: type = np.float64) -> np.ndarray:
    """Validate goals and pad them to 5 columns.

    Args:
      goals: array-like `(n, 3..5)` rows (x, y, theta[, kappa0[, kappa_f]]), or one row `(3..5,)`.
    Returns:
      `(n, 5)` array of `dtype`; missing curvatures are 0.
    Raises:
      InvalidRequest: wrong shape, or a value that is not a finite number (names row and column).
    """
    if (type(goals) is np.ndarray and goals.dtype is _DTYPES.get(dtype) and goals.ndim == 2
            and goals.shape[1] == _GOAL_WIDTH and len(goals) and _all_finite(goals)):
        return goals.copy()  # already what this returns (the common case of the batcher's callers)
    try:
        arr = np.asarray(goals, dtype=np.float64)
    except (TypeError, ValueError) as exc:
        raise InvalidRequest(f"goals must be numbers: {exc}", field="goals") from exc
    if arr.ndim == 1:
        arr = arr[None, :]
    if arr.ndim != 2 or not MIN_GOAL_COLUMNS <= arr.shape[1] <= len(GOAL_COLUMNS) or not len(arr):
        raise InvalidRequest(
            f"goals must have shape (n, 3..5), n >= 1, with columns {','.join(GOAL_COLUMNS)}; "
            f"got {arr.shape}", field="goals")
    bad = ~np.isfinite(arr)
    if bad.any():
        row, col = np.argwhere(bad)[0]
        raise InvalidRequest(
            f"goals[{row}].{GOAL_COLUMNS[col]} is {arr[row, col]}; every value must be finite",
            field=f"goals[{row}].{GOAL_COLUMNS[col]}")
    out = np.zeros((arr.shape[0], len(GOAL_COLUMNS)), dtype=dtype)
    out[:, : arr.shape[1]] = arr
    return out


def straight_distance(goal: Array) -> Array:
    """`goal: (5,)` -> `()` distance d from the origin to the goal position."""
    return jnp.hypot(goal[0], goal[1])


def _quadratic_curvature_guess(goal: Array, sf: Array) -> Array:
    """z = (kappa1, kappa2, sf) of the quadratic kappa(s) = k0 + B s + C s^2 meeting k0, kf, theta.

    B = 6 theta / sf^2 - (4 k0 + 2 kf) / sf and C = 3 (k0 + kf) / sf^2 - 6 theta / sf^3.
    """
    theta, k0, kf = goal[2], goal[3], goal[4]
    b = 6 * theta / sf**2 - (4 * k0 + 2 * kf) / sf
    c = 3 * (k0 + kf) / sf**2 - 6 * theta / sf**3
    s1, s2 = sf / 3, 2 * sf / 3
    return jnp.stack([k0 + b * s1 + c * s1**2, k0 + b * s2 + c * s2**2, sf])


def guess_length(goal: Array) -> Array:
    """`goal: (5,)` -> `()` sf0 = d (dtheta^2 / 5 + 1) + 2 |dtheta| / 5 (start heading is 0)."""
    theta = goal[2]
    return straight_distance(goal) * (theta**2 / 5 + 1) + 2 * jnp.abs(theta) / 5


def initial_guess(goal: Array) -> Array:
    """The first start: sf0 with the quadratic curvature that meets kappa0, kappa_f and theta.

    Checked on the paper's grid (every kappa0 = 0 goal converges from it); published versions of
    this guess carry sign errors. `goal: (5,)` -> `(3,)` z = (kappa1, kappa2, sf).
    """
    return _quadratic_curvature_guess(goal, guess_length(goal))


def _straight_guess(length_ratio: float):
    def guess(goal: Array) -> Array:
        zero = jnp.zeros_like(goal[0])
        return jnp.stack([zero, zero, length_ratio * straight_distance(goal)])

    guess.__name__ = f"straight_guess_{length_ratio:g}"
    guess.__doc__ = f"Fallback start: kappa1 = kappa2 = 0, sf = {length_ratio:g} d. `(5,)` -> `(3,)`."
    return guess


def _stretched_guess(factor: float):
    def guess(goal: Array) -> Array:
        return _quadratic_curvature_guess(goal, factor * guess_length(goal))

    guess.__name__ = f"stretched_guess_{factor:g}"
    guess.__doc__ = f"Fallback start: the quadratic-curvature guess with {factor:g} x sf0 (for loops)."
    return guess


# Tried in order on the goals that are not converged yet (each later start costs only the goals that
# are left). The first two are DESIGN.md's guess and its straight-line fallback; sharp goals whose
# start curvature points away from the goal need long, looping spirals (sf about 3 d), which the
# stretched and long straight starts find.
GUESSES = (
    initial_guess,
    _straight_guess(1.1),
    *(_stretched_guess(f) for f in (1.6, 2.4)),
    *(_straight_guess(r) for r in (2.0, 3.0)),
)


# Indices into GUESSES tried on the goals still failing, stage by stage: the straight start rescues
# 57 % of the first guess's failures on the paper's domain, all the others together 6 % more
# (measured on 40,000 random goals), so they only see what the straight start left. Long answers
# are retried from every fallback: a LUT built with the straight start alone keeps more loops and
# trains to a 3x larger error (measured).
FALLBACK_STAGES = ((1,), tuple(range(2, len(GUESSES))))
SHORTER_FALLBACKS = tuple(range(1, len(GUESSES)))


def params_from(goal: Array, z: Array) -> Array:
    """`goal: (5,)`, `z: (3,)` -> `(5,)` params (goal kappa0, kappa1, kappa2, goal kappa_f, sf)."""
    return jnp.stack([goal[3], z[0], z[1], goal[4], z[2]])


def endpoint_residual(goal: Array, z: Array, *, panels: int = spiral.ENDPOINT_PANELS) -> Array:
    """`(3,)` endpoint pose minus the goal pose (x, y, theta), with a `panels`-panel quadrature."""
    return spiral.endpoint(params_from(goal, z), panels=panels) - goal[:3]


def residual_and_jacobian(
    goal: Array, z: Array, *, panels: int = spiral.ENDPOINT_PANELS,
    endpoint_and_jacobian: EndpointFn | None = None,
) -> tuple[Array, Array]:
    """`endpoint_residual` and its `(3, 3)` Jacobian with respect to z = (kappa1, kappa2, sf).

    endpoint_and_jacobian: `params (5,) -> (pose (3,), d pose / d params (3, 5))`; default
    `spiral.endpoint_and_jacobian` with `panels` panels.
    """
    params = params_from(goal, z)
    if endpoint_and_jacobian is None:
        pose, jac = spiral.endpoint_and_jacobian(params, panels=panels)
    else:
        pose, jac = endpoint_and_jacobian(params)
    return pose - goal[:3], jac[:, jnp.array([1, 2, 4])]


def solve_3x3(a: Array, b: Array) -> tuple[Array, Array]:
    """Solve a x = b by the adjugate (faster than LAPACK for one 3x3 under vmap).

    Args:
      a: `(3, 3)`; b: `(3,)`.
    Returns:
      x `(3,)` and ok `()`: False when a is singular relative to its scale.
    """
    cof = jnp.stack([
        jnp.cross(a[1], a[2]),
        jnp.cross(a[2], a[0]),
        jnp.cross(a[0], a[1]),
    ])  # rows of the cofactor matrix; a @ cof.T = det * I
    det = a[0] @ cof[0]
    scale = jnp.prod(jnp.linalg.norm(a, axis=1))
    ok = jnp.abs(det) > 1e-13 * scale
    x = (cof.T @ b) / jnp.where(ok, det, 1.0)
    return x, ok


class _NewtonState(NamedTuple):
    z: Array  # (3,) current iterate
    residual: Array  # (3,) at z
    jacobian: Array  # (3, 3) at z
    step_scale: Array  # () fraction of the Newton step to try next, in (0, 1]
    status: Array  # () int32, _RUNNING while iterating
    iterations: Array  # () int32


def _length_ok(goal: Array, sf: Array) -> Array:
    return (sf > 0) & (sf <= MAX_LENGTH_RATIO * straight_distance(goal))


def newton_step(goal: Array, state: _NewtonState, *, panels: int,
                endpoint_and_jacobian: EndpointFn | None = None) -> _NewtonState:
    """One damped Newton iteration: try z + scale * step, keep it if |r|^2 drops enough.

    Args:
      goal: `(5,)`; state: the iterate; panels: static quadrature panels;
      endpoint_and_jacobian: as in `residual_and_jacobian`.
    Returns:
      The next state (status _RUNNING, STALLED or SINGULAR; iterations + 1).
    """
    step, ok = solve_3x3(state.jacobian, -state.residual)
    trial = state.z + state.step_scale * step
    trial_res, trial_jac = residual_and_jacobian(goal, trial, panels=panels,
                                                 endpoint_and_jacobian=endpoint_and_jacobian)
    merit0 = state.residual @ state.residual
    accept = (
        ok
        & (trial_res @ trial_res <= (1 - 2 * ARMIJO * state.step_scale) * merit0)
        & _length_ok(goal, trial[2])
        & jnp.all(jnp.isfinite(trial_res))
        & jnp.all(jnp.isfinite(trial_jac))
    )
    scale = jnp.where(accept, jnp.minimum(1.0, 2 * state.step_scale), STEP_SHRINK * state.step_scale)
    status = jnp.where(scale >= MIN_STEP_SCALE, _RUNNING, Status.STALLED)
    status = jnp.where(ok, status, Status.SINGULAR)
    return _NewtonState(
        jnp.where(accept, trial, state.z),
        jnp.where(accept, trial_res, state.residual),
        jnp.where(accept, trial_jac, state.jacobian),
        scale,
        status.astype(jnp.int32),
        state.iterations + 1,
    )


def newton_solve(
    goal: Array, z0: Array, step_scale0: Array, *, max_iterations: Array, tolerance: Array,
    panels: int = spiral.ENDPOINT_PANELS,
) -> _NewtonState:
    """Damped Newton from z0 until max |r| <= tolerance * STOP_FACTOR or max_iterations steps.

    Args:
      goal: `(5,)`; z0: `(3,)`; step_scale0: `()` step scale to start with (1 on a fresh start).
      max_iterations, tolerance: `()` values (traced, so changing them does not recompile).
      panels: static quadrature panels.
    Returns:
      `_NewtonState` with status _RUNNING (budget spent, still improving), CONVERGED, STALLED, ...
    """
    stop = tolerance * STOP_FACTOR

    def running(state: _NewtonState) -> Array:
        return (state.status == _RUNNING) & (state.iterations < max_iterations)

    def body(state: _NewtonState) -> _NewtonState:
        state = newton_step(goal, state, panels=panels)
        done = (state.status == _RUNNING) & (jnp.max(jnp.abs(state.residual)) <= stop)
        return state._replace(status=jnp.where(done, Status.CONVERGED, state.status).astype(jnp.int32))

    state = _start_state(goal, z0, step_scale0, panels=panels)
    r0, j0 = state.residual, state.jacobian
    start_ok = jnp.all(jnp.isfinite(r0)) & jnp.all(jnp.isfinite(j0)) & _length_ok(goal, z0[2])
    status0 = jnp.where(start_ok, _RUNNING, Status.NOT_FINITE)
    status0 = jnp.where(start_ok & (jnp.max(jnp.abs(r0)) <= stop), Status.CONVERGED, status0)
    return jax.lax.while_loop(running, body, state._replace(status=status0.astype(jnp.int32)))


def _start_state(goal: Array, z0: Array, step_scale0: Array, *, panels: int,
                 endpoint_and_jacobian: EndpointFn | None = None) -> _NewtonState:
    """The iteration's state at z0 (status _RUNNING, no iterations yet)."""
    residual, jac = residual_and_jacobian(goal, z0, panels=panels,
                                          endpoint_and_jacobian=endpoint_and_jacobian)
    return _NewtonState(z0, residual, jac, step_scale0, jnp.asarray(_RUNNING, jnp.int32),
                        jnp.zeros((), jnp.int32))


def newton_refine(goal: Array, z0: Array, steps: int, *,
                  endpoint_and_jacobian: EndpointFn | None = None) -> Array:
    """`steps` damped Newton iterations from z0, unrolled (differentiable, for refinement in jit).

    Args:
      goal: `(5,)`; z0: `(3,)`; steps: static count.
      endpoint_and_jacobian: the endpoint and its Jacobian (`residual_and_jacobian`); the default
        is differentiable, another need not be (the planner passes its native kernel's when it
        does not differentiate).
    Returns:
      `(3,)` z after the steps (an iteration that cannot improve leaves z as it is).
    """
    panels = spiral.ENDPOINT_PANELS
    state = _start_state(goal, z0, jnp.ones((), z0.dtype), panels=panels,
                         endpoint_and_jacobian=endpoint_and_jacobian)
    for _ in range(steps):
        state = newton_step(goal, state, panels=panels,
                            endpoint_and_jacobian=endpoint_and_jacobian)
    return state.z


def _final_status(goal: Array, state: _NewtonState, tolerance: Array, last_pass: Array) -> Array:
    """Map the loop's end state to a `Status`: converged iff within tolerance and length bounds.

    A goal that stalled (round-off) within tolerance is converged all the same; one whose budget
    ran out is left MAX_ITERATIONS for the driver to continue, unless this is the last pass.
    """
    within = jnp.max(jnp.abs(state.residual)) <= tolerance
    length_ok = _length_ok(goal, state.z[2])
    settled = (state.status == Status.STALLED) | (state.status == Status.SINGULAR)
    settled |= last_pass & (state.status == _RUNNING)
    status = jnp.where(state.status == _RUNNING, Status.MAX_ITERATIONS, state.status)
    status = jnp.where(within & settled, Status.CONVERGED, status)
    return jnp.where((status == Status.CONVERGED) & ~length_ok, Status.BAD_LENGTH, status).astype(jnp.int32)


def guess(goal: Array, which: Array) -> Array:
    """Initial guess number `which` (an index into GUESSES): `(5,)` -> `(3,)` z."""
    return jax.lax.switch(which, GUESSES, goal)


@functools.partial(jax.jit, static_argnames="panels")
def _solve_batch(goals: Array, which: Array, z0: Array, step_scale0: Array, max_iterations: Array,
                 tolerance: Array, last_pass: Array, *, panels: int = spiral.ENDPOINT_PANELS):
    """Newton on a batch: goals `(b, 5)`, which `(b,)`, z0 `(b, 3)`, step_scale0 `(b,)`.

    Rows with which >= 0 start from that initial guess, the others from z0.
    max_iterations, tolerance, last_pass: `()`.

    Returns:
      z `(b, 3)`, residual `(b,)` (max abs), step_scale `(b,)`, status `(b,)`, iterations `(b,)`.
    """

    def one(goal: Array, start: Array, z: Array, scale: Array):
        z = jnp.where(start >= 0, guess(goal, jnp.maximum(start, 0)), z)
        state = newton_solve(goal, z, scale, max_iterations=max_iterations, tolerance=tolerance,
                             panels=panels)
        status = _final_status(goal, state, tolerance, last_pass)
        return state.z, jnp.max(jnp.abs(state.residual)), state.step_scale, status, state.iterations

    return jax.vmap(one)(goals, which, z0, step_scale0)


@jax.jit
def _curvature_checks(goals: Array, z: Array, vehicle: VehicleProfile) -> tuple[Array, Array]:
    """goals `(b, 5)`, z `(b, 3)` -> (exact by the working quadrature, feasible), each `(b,)` bool."""

    def one(goal: Array, zz: Array):
        params = params_from(goal, zz)
        turn = spiral.max_abs_curvature(params) * jnp.abs(params[4])
        return turn <= EXACT_TURN_PER_PANEL * spiral.ENDPOINT_PANELS, spiral.is_feasible(params, vehicle)

    return jax.vmap(one)(goals, z)


@jax.jit
def _fine_check(goals: Array, z: Array) -> tuple[Array, Array]:
    """goals `(b, 5)`, z `(b, 3)` -> fine-quadrature max |residual| and resolved, each `(b,)`."""

    def one(goal: Array, zz: Array):
        residual = endpoint_residual(goal, zz, panels=VERIFY_PANELS)
        return jnp.max(jnp.abs(residual)), spiral.is_resolved(params_from(goal, zz), panels=VERIFY_PANELS)

    return jax.vmap(one)(goals, z)


def _padded_size(n: int) -> int:
    if n <= PAD_QUANTUM:
        return max(64, 1 << (n - 1).bit_length())
    return -(-n // PAD_QUANTUM) * PAD_QUANTUM


def _run_padded(fn, *arrays: np.ndarray) -> list[np.ndarray]:
    """Apply a batched jitted fn over rows in chunks of MAX_BATCH, padded (edge rows repeated)."""
    n = arrays[0].shape[0]
    outs: list[list[np.ndarray]] = []
    step = MAX_BATCH
    for start in range(0, n, step):
        stop = min(start + step, n)
        size = _padded_size(stop - start)
        chunk = [np.concatenate([a[start:stop], np.repeat(a[stop - 1:stop], size - (stop - start), 0)])
                 for a in arrays]
        res = fn(*chunk)
        res = res if isinstance(res, tuple) else (res,)
        outs.append([np.asarray(r)[: stop - start] for r in res])
    return [np.concatenate(parts) for parts in zip(*outs)]


def solve(
    goals: object,
    *,
    tolerance: float = SOLVER_TOLERANCE,
    max_iterations: int = SOLVER_MAX_ITERATIONS,
    vehicle: VehicleProfile = DEFAULT_VEHICLE,
) -> SolveResult:
    """Solve goals exactly (float64).

    Args:
      goals: `(n, 3..5)` rows (x, y, theta[, kappa0[, kappa_f]]), metres and radians.
      tolerance: converged means max |endpoint residual| <= tolerance (m and rad).
      max_iterations: Newton iterations per initial guess.
      vehicle: profile for the `feasible` flag.
    Returns:
      `SolveResult`; goals without a solution come back with converged = False.
    Raises:
      InvalidRequest: goals of the wrong shape or with non-finite values.
    """
    if not (tolerance > 0 and np.isfinite(tolerance)):
        raise InvalidRequest(f"tolerance must be a positive number, got {tolerance}", field="tolerance")
    if max_iterations < 1:
        raise InvalidRequest(f"max_iterations must be at least 1, got {max_iterations}",
                             field="max_iterations")
    goal_rows = as_goal_array(goals)
    n = goal_rows.shape[0]
    with jax.enable_x64(True):
        # First every goal from the first guess; then, from every fallback guess at once (one
        # batch of goals x fallbacks), the goals that failed and those whose answer is a long
        # spiral (a loop may hide a shorter solution). Each goal keeps its shortest solution.
        z, residual, status, iterations = _newton_in_passes(
            goal_rows, np.zeros(n, np.int32), max_iterations, tolerance)
        converged = status == Status.CONVERGED
        long = converged & (z[:, 2] > RETRY_LENGTH_RATIO * np.hypot(goal_rows[:, 0], goal_rows[:, 1]))
        budget = min(max_iterations, FALLBACK_ITERATIONS)
        for guesses in FALLBACK_STAGES:
            rows = np.flatnonzero(status != Status.CONVERGED)
            if rows.size and guesses:
                _try_fallbacks(goal_rows, rows, np.asarray(guesses, np.int32), z, residual, status,
                               iterations, budget, tolerance)
        rows = np.flatnonzero(long)
        if rows.size and SHORTER_FALLBACKS:
            _try_fallbacks(goal_rows, rows, np.asarray(SHORTER_FALLBACKS, np.int32), z, residual,
                           status, iterations, budget, tolerance)
        feasible = _verify(goal_rows, z, residual, status, iterations, tolerance, vehicle)
        params = np.column_stack([goal_rows[:, 3], z[:, 0], z[:, 1], goal_rows[:, 4], z[:, 2]])
        converged = status == Status.CONVERGED
    return SolveResult(params, residual, status.astype(np.int8), iterations, converged,
                       converged & feasible)


def _try_fallbacks(goals: np.ndarray, retry: np.ndarray, fallbacks: np.ndarray, z: np.ndarray,
                   residual: np.ndarray, status: np.ndarray, iterations: np.ndarray,
                   max_iterations: int, tolerance: float) -> None:
    """Solve `retry` goals from the `fallbacks` guesses (indices into GUESSES) in one batch; keep,
    in place, each goal's best answer.

    Best: the shortest converged spiral among the current answer and the fallbacks' (so the
    solution map stays on one branch, the one a planner wants); where none converged, the smallest
    residual.
    """
    rows = np.repeat(retry, len(fallbacks))
    zf, rf, sf, itf = _newton_in_passes(goals[rows], np.tile(fallbacks, retry.size), max_iterations,
                                        tolerance)
    shape = (retry.size, len(fallbacks))
    iterations[retry] += itf.reshape(shape).sum(1)
    conv = (sf == Status.CONVERGED).reshape(shape)
    length = np.where(conv, zf[:, 2].reshape(shape), np.inf)
    current = np.where(status[retry] == Status.CONVERGED, z[retry, 2], np.inf)
    pick = np.where(conv.any(1), length.argmin(1), rf.reshape(shape).argmin(1))
    chosen = np.arange(retry.size) * len(fallbacks) + pick
    better = np.where(conv.any(1), length.min(1) < current * (1 - 1e-9),
                      np.isinf(current) & (rf[chosen] < residual[retry]))
    take = retry[better]
    z[take], residual[take], status[take] = zf[chosen[better]], rf[chosen[better]], sf[chosen[better]]


def _newton_in_passes(goals: np.ndarray, start: np.ndarray, max_iterations: int, tolerance: float,
                      *, panels: int = spiral.ENDPOINT_PANELS):
    """Run Newton in passes of PASS_ITERATIONS, each continuing only the goals still iterating.

    A vmapped while loop runs until its slowest goal stops, so one long pass would make every goal
    of a batch pay for the hardest one; compacting between passes keeps the cost near the mean.

    Args:
      goals: `(n, 5)`.
      start: `(n,)` int32 index into GUESSES per goal, or `(n, 3)` starting iterates z.
    Returns:
      z `(n, 3)`, residual `(n,)`, status `(n,)`, iterations `(n,)` numpy arrays.
    """
    n = goals.shape[0]
    if start.ndim == 1:
        which, z = start, np.zeros((n, 3))
    else:
        which, z = np.full(n, -1, np.int32), start.copy()
    scale = np.ones(n)
    residual = np.full(n, np.inf)
    status = np.full(n, Status.MAX_ITERATIONS, dtype=np.int32)
    iterations = np.zeros(n, dtype=np.int32)
    active = np.arange(n)
    budgets = iter(PASS_ITERATIONS)
    while active.size and iterations[active[0]] < max_iterations:
        left = max_iterations - int(iterations[active[0]])
        budget = min(next(budgets, left), left)
        last = budget == left
        za, ra, sa, st, it = _run_padded(
            lambda g, w, zz, sc: _solve_batch(g, w, zz, sc, budget, tolerance, last, panels=panels),
            goals[active], which[active], z[active], scale[active])
        z[active], residual[active], scale[active], status[active] = za, ra, sa, st
        which[active] = -1  # later passes continue from z
        iterations[active] += it
        active = active[st == Status.MAX_ITERATIONS]
    return z, residual, status, iterations


def _verify(goals: np.ndarray, z: np.ndarray, residual: np.ndarray, status: np.ndarray,
            iterations: np.ndarray, tolerance: float, vehicle: VehicleProfile) -> np.ndarray:
    """Vouch for converged goals, in place: re-check, polish or reject the ones that need it.

    The working quadrature (ENDPOINT_PANELS) is exact to round-off while the heading turns at most
    EXACT_TURN_PER_PANEL per panel, which covers ordinary spirals. Longer, looping or wildly curling
    ones can alias: those are re-checked with the fine quadrature (VERIFY_PANELS), which must
    resolve them, polished with a few fine Newton steps when not exact on it, and then report the
    fine residual.

    Returns:
      `(n,)` bool feasible (meaningful where converged).
    """
    feasible = np.zeros(len(goals), dtype=bool)
    ok = np.flatnonzero(status == Status.CONVERGED)
    if ok.size == 0:
        return feasible
    exact, feasible[ok] = _run_padded(lambda g, zz: _curvature_checks(g, zz, vehicle), goals[ok], z[ok])
    check = ok[~exact]
    if check.size == 0:
        return feasible
    fine, _ = _run_padded(_fine_check, goals[check], z[check])
    polish = check[fine > tolerance * STOP_FACTOR]
    if polish.size:
        zp, _, sp, ip = _newton_in_passes(goals[polish], z[polish], POLISH_ITERATIONS, tolerance,
                                          panels=VERIFY_PANELS)
        z[polish], status[polish] = zp, sp
        iterations[polish] += ip
        (feasible[polish],) = _run_padded(lambda g, zz: _curvature_checks(g, zz, vehicle)[1],
                                          goals[polish], z[polish])
    fine, resolved = _run_padded(_fine_check, goals[check], z[check])
    residual[check] = fine
    status[check] = np.where(fine > tolerance, Status.MAX_ITERATIONS, status[check])
    status[check] = np.where(resolved, status[check], Status.UNRESOLVED)
    return feasible
