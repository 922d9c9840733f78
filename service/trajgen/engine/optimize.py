"""Goal selection by gradient: costs on planned trajectories and a bounded Adam loop on the goals.

For each candidate goal g the planner's differentiable trajectory (network -> optional Newton
refinement -> states, and with a speed profile the controls) is scored by

    cost(g) = w_track * tracking + w_obs * obstacles + w_curv * curvature
              + w_rate * steering_rate + w_pref * preferred_goal

(the terms are in `cost_terms`; each is a mean over the S sampled states where it is one), and
`optimize_goals` takes a bounded number of Adam steps on (x, y, theta) of every goal with
`jax.grad` through the planner: the reverse mode the VJP route uses. kappa0 (the vehicle's
current curvature) and kappa_f stay as given. Each goal keeps the lowest-cost iterate it reached.

Compilation: one jitted step per planner `Variant` (num_samples, refine_steps, vehicle, speed
profile kind), and within it one executable per (goal bucket, polyline bucket, obstacle bucket):
polylines and obstacles are padded to `limits.POLYLINE_BUCKETS` / `limits.OBSTACLE_BUCKETS` with a
mask, and weights, speeds, limits and the step size are runtime inputs, so requests do not
recompile.
"""

from __future__ import annotations

import math
import numbers
import threading
import time
from collections.abc import Callable
from typing import NamedTuple

import jax
import jax.numpy as jnp
import numpy as np
import optax

from trajgen import limits
from trajgen.engine.controls import SpeedProfile, columns_for, kind_of, widen
from trajgen.engine.planner import (
    Plan,
    Planner,
    Variant,
    _trajectory,
    bucket_for,
    controls_fn,
)
from trajgen.errors import InvalidRequest
from trajgen.limits import DEFAULT_VEHICLE, GOAL_COLUMNS, VehicleProfile
from trajgen.model import irbfn

Array = jax.Array

# Names of the cost terms, in the order of `cost_terms` and `Scenario.weights`.
TERM_NAMES: tuple[str, ...] = ("tracking", "obstacles", "curvature", "steering_rate",
                               "preferred_goal")
# Temperature of the smooth minimum over polyline segments, m^2: -tau log sum exp(-d_j^2 / tau).
# Far below any squared distance that matters, it still blends the two segments at a vertex (the
# minimum's kink) instead of switching; it underestimates d^2 by at most tau log(segments).
TRACKING_SOFTMIN_M2 = 1e-3
# Softness of the obstacle barrier, m: beta * softplus((r + margin - d) / beta) is about the
# penetration r + margin - d inside the inflated circle and falls to ~0 within a few beta outside.
BARRIER_SOFTNESS_M = 0.05
# Goal columns the optimiser moves: x, y, theta (kappa0 is the vehicle's present curvature).
FREE_COLUMNS = np.array([1.0, 1.0, 1.0, 0.0, 0.0], np.float32)
# Bounds the moved goals are clipped to (those a request may name).
GOAL_LOW = np.array([-limits.MAX_GOAL_XY_M, -limits.MAX_GOAL_XY_M, -limits.MAX_GOAL_THETA_RAD,
                     -np.inf, -np.inf], np.float32)
GOAL_HIGH = -GOAL_LOW
# A masked-out (padding) segment or circle contributes this instead of -inf to a logsumexp, which
# keeps the gradients finite.
_MASKED_LOGIT = -1e30


# ---------------------------------------------------------------------------------- cost spec


class Tracking(NamedTuple):
    """Stay near a reference polyline: mean over states of the squared distance to it.

    Attributes:
      polyline: `(P, 2)` points (x, y), metres, 2 <= P <= MAX_POLYLINE_POINTS.
      weight: >= 0.
    """

    polyline: np.ndarray
    weight: float = 1.0


class Obstacles(NamedTuple):
    """Keep clear of circles: mean over states of the summed smooth barrier.

    Attributes:
      circles: `(K, 3)` rows (x, y, radius), metres, radius > 0, K <= MAX_OBSTACLES.
      margin: clearance added to every radius, metres (>= 0).
      weight: >= 0.
    """

    circles: np.ndarray
    margin: float = limits.DEFAULT_OBSTACLE_MARGIN_M
    weight: float = 1.0


class Smoothness(NamedTuple):
    """Mean squared curvature (1/m^2) and steering rate ((rad/s)^2, needs a speed profile)."""

    curvature_weight: float = 0.0
    steering_rate_weight: float = 0.0


class PreferredGoal(NamedTuple):
    """Stay near a preferred goal: (x - xp)^2 + (y - yp)^2 + wrap(theta - thetap)^2 (m^2, rad^2)."""

    x: float
    y: float
    theta: float = 0.0
    weight: float = 1.0


class CostSpec(NamedTuple):
    """The cost of a trajectory: any of the terms (absent = weight 0); one weight must be > 0."""

    tracking: Tracking | None = None
    obstacles: Obstacles | None = None
    smoothness: Smoothness | None = None
    preferred_goal: PreferredGoal | None = None


class Scenario(NamedTuple):
    """A CostSpec as fixed-shape arrays (runtime inputs of the compiled step).

    Attributes:
      polyline: `(P, 2)` padded to a POLYLINE_BUCKETS size (copies of the last point).
      segment_mask: `(P - 1,)` the segment from point j to j + 1 is real.
      circles: `(K, 3)` (x, y, radius) padded to an OBSTACLE_BUCKETS size.
      circle_mask: `(K,)` real circles.
      margin: `()` metres.
      preferred: `(3,)` preferred (x, y, theta).
      weights: `(5,)` in the order of TERM_NAMES.
    """

    polyline: Array
    segment_mask: Array
    circles: Array
    circle_mask: Array
    margin: Array
    preferred: Array
    weights: Array


def _weight(value: object, field: str) -> float:
    ok = isinstance(value, (int, float, np.floating, np.integer)) and not isinstance(value, bool)
    number = float(value) if ok else math.nan
    if not (math.isfinite(number) and 0 <= number <= limits.MAX_COST_WEIGHT):
        raise InvalidRequest(f"{field} must be a number in [0, {limits.MAX_COST_WEIGHT:g}], got "
                             f"{value!r}", field=field)
    return number


def _table(value: object, field: str, columns: int, low: int, high: int) -> np.ndarray:
    try:
        array = np.asarray(value, np.float64)
    except (TypeError, ValueError):
        raise InvalidRequest(f"{field} must be numbers", field=field) from None
    if array.ndim != 2 or array.shape[1] != columns or not low <= array.shape[0] <= high:
        raise InvalidRequest(f"{field} must have {low} to {high} rows of {columns} numbers, got "
                             f"shape {array.shape}", field=field)
    bad = np.argwhere(~np.isfinite(array) | (np.abs(array) > limits.MAX_GOAL_XY_M))
    if len(bad):
        raise InvalidRequest(f"{field}[{bad[0][0]}] must be finite and within "
                             f"{limits.MAX_GOAL_XY_M:g} m", field=f"{field}[{bad[0][0]}]")
    return array


def _pad_to_bucket(array: np.ndarray, buckets: tuple[int, ...]) -> np.ndarray:
    size = bucket_for(array.shape[0], buckets)
    filler = np.repeat(array[-1:], size - array.shape[0], 0)
    return np.concatenate([array, filler]) if len(filler) else array


def scenario_from(cost: CostSpec, *, has_profile: bool) -> Scenario:
    """Validate a CostSpec and pad it into a Scenario (numpy float32).

    Raises:
      InvalidRequest naming the field ("cost.tracking.polyline", "cost.smoothness...").
    """
    weights = np.zeros(len(TERM_NAMES))
    polyline = np.zeros((2, 2))
    circles = np.zeros((1, 3))
    n_points = n_circles = 0
    margin = 0.0
    preferred = np.zeros(3)
    if cost.tracking is not None:
        polyline = _table(cost.tracking.polyline, "cost.tracking.polyline", 2, 2,
                          limits.MAX_POLYLINE_POINTS)
        n_points = polyline.shape[0]
        weights[0] = _weight(cost.tracking.weight, "cost.tracking.weight")
    if cost.obstacles is not None:
        circles = _table(cost.obstacles.circles, "cost.obstacles.circles", 3, 1,
                         limits.MAX_OBSTACLES)
        n_circles = circles.shape[0]
        small = np.flatnonzero(circles[:, 2] <= 0)
        if len(small):
            raise InvalidRequest("an obstacle radius must be > 0",
                                 field=f"cost.obstacles.circles[{small[0]}].radius")
        margin = _weight(cost.obstacles.margin, "cost.obstacles.margin")
        if margin > limits.MAX_OBSTACLE_MARGIN_M:
            raise InvalidRequest(f"cost.obstacles.margin must be at most "
                                 f"{limits.MAX_OBSTACLE_MARGIN_M:g} m",
                                 field="cost.obstacles.margin")
        weights[1] = _weight(cost.obstacles.weight, "cost.obstacles.weight")
    if cost.smoothness is not None:
        weights[2] = _weight(cost.smoothness.curvature_weight, "cost.smoothness.curvature_weight")
        weights[3] = _weight(cost.smoothness.steering_rate_weight,
                             "cost.smoothness.steering_rate_weight")
        if weights[3] > 0 and not has_profile:
            raise InvalidRequest("a steering-rate penalty needs a speed_profile (the rate is "
                                 "d delta / dt)", field="cost.smoothness.steering_rate_weight")
    if cost.preferred_goal is not None:
        pg = cost.preferred_goal
        preferred = _table([[pg.x, pg.y]], "cost.preferred_goal", 2, 1, 1)[0]
        theta = float(pg.theta)
        if not (math.isfinite(theta) and abs(theta) <= limits.MAX_GOAL_THETA_RAD):
            raise InvalidRequest("cost.preferred_goal.theta must be in [-pi, pi]",
                                 field="cost.preferred_goal.theta")
        preferred = np.array([preferred[0], preferred[1], theta])
        weights[4] = _weight(pg.weight, "cost.preferred_goal.weight")
    if not (weights > 0).any():
        raise InvalidRequest("the cost needs at least one term with a weight > 0", field="cost")
    padded_line = _pad_to_bucket(polyline, limits.POLYLINE_BUCKETS)
    padded_circles = _pad_to_bucket(circles, limits.OBSTACLE_BUCKETS)
    f32 = np.float32
    return Scenario(
        polyline=padded_line.astype(f32),
        segment_mask=np.arange(padded_line.shape[0] - 1) < n_points - 1,
        circles=padded_circles.astype(f32),
        circle_mask=np.arange(padded_circles.shape[0]) < n_circles,
        margin=np.asarray(margin, f32),
        preferred=preferred.astype(f32),
        weights=weights.astype(f32),
    )


# ---------------------------------------------------------------------------------- cost terms


def tracking_cost(xy: Array, polyline: Array, segment_mask: Array) -> Array:
    """Mean over states of the smooth-min squared distance to the polyline's segments.

    Args:
      xy: `(S, 2)` state positions.
      polyline: `(P, 2)`.
      segment_mask: `(P - 1,)` real segments (at least one, else the term is 0).
    Returns:
      `()` m^2.
    """
    a, b = polyline[:-1], polyline[1:]  # (P-1, 2)
    ab = b - a
    length2 = jnp.sum(ab * ab, axis=-1)
    rel = xy[:, None, :] - a[None]  # (S, P-1, 2)
    # Projection parameter on each segment, safe for zero-length (padding) segments.
    along = jnp.clip(jnp.sum(rel * ab[None], -1) / jnp.maximum(length2, 1e-12)[None], 0.0, 1.0)
    gap = rel - along[..., None] * ab[None]
    d2 = jnp.sum(gap * gap, axis=-1)  # (S, P-1)
    logits = jnp.where(segment_mask[None], -d2 / TRACKING_SOFTMIN_M2, _MASKED_LOGIT)
    soft = -TRACKING_SOFTMIN_M2 * jax.nn.logsumexp(logits, axis=-1)
    return jnp.where(segment_mask.any(), jnp.mean(soft), 0.0)


def obstacle_cost(xy: Array, circles: Array, circle_mask: Array, margin: Array) -> Array:
    """Mean over states of sum over circles of beta softplus((r + margin - d) / beta).

    Args:
      xy: `(S, 2)`; circles: `(K, 3)` (x, y, r); circle_mask: `(K,)`; margin: `()` metres.
    Returns:
      `()` metres (about the mean penetration into the inflated circles).
    """
    delta = xy[:, None, :] - circles[None, :, :2]
    dist = jnp.sqrt(jnp.sum(delta * delta, axis=-1) + 1e-12)  # (S, K), smooth at the centre
    depth = circles[None, :, 2] + margin - dist
    barrier = BARRIER_SOFTNESS_M * jax.nn.softplus(depth / BARRIER_SOFTNESS_M)
    return jnp.mean(jnp.sum(jnp.where(circle_mask[None], barrier, 0.0), axis=-1))


def curvature_cost(kappa: Array) -> Array:
    """`(S,)` -> `()` mean squared curvature, 1/m^2."""
    return jnp.mean(kappa * kappa)


def steering_rate_cost(delta_rate: Array) -> Array:
    """`(S,)` -> `()` mean squared steering rate, (rad/s)^2."""
    return jnp.mean(delta_rate * delta_rate)


def preferred_goal_cost(goal: Array, preferred: Array) -> Array:
    """`goal (5,)`, `preferred (3,)` -> `()`: squared distance plus squared wrapped heading."""
    dx, dy = goal[0] - preferred[0], goal[1] - preferred[1]
    dtheta = goal[2] - preferred[2]
    wrapped = jnp.arctan2(jnp.sin(dtheta), jnp.cos(dtheta))
    return dx * dx + dy * dy + wrapped * wrapped


def cost_terms(goal: Array, states: Array, controls: Array | None, scenario: Scenario) -> Array:
    """The five terms of one trajectory.

    Args:
      goal: `(5,)`.
      states: `(S, 5)` (s, x, y, theta, kappa).
      controls: `(S, 5)` (t, v, a, delta, delta_rate), or None without a speed profile.
      scenario: the cost's arrays.
    Returns:
      `(5,)` in the order of TERM_NAMES (the steering-rate term is 0 without controls).
    """
    xy = states[:, 1:3]
    rate = (steering_rate_cost(controls[:, 4]) if controls is not None
            else jnp.zeros((), states.dtype))
    return jnp.stack([
        tracking_cost(xy, scenario.polyline, scenario.segment_mask),
        obstacle_cost(xy, scenario.circles, scenario.circle_mask, scenario.margin),
        curvature_cost(states[:, 4]),
        rate,
        preferred_goal_cost(goal, scenario.preferred),
    ])


def goal_cost_fn(config: irbfn.IRBFNConfig, variant: Variant):
    """`(weights, goal (5,), profile row (6,) or (0,), scenario) -> (total (), terms (5,))`.

    The planner's own differentiable trajectory (the function its VJP pulls back through).
    """
    controls_of = controls_fn(variant) if variant.speed_profile else None

    def cost(weights: irbfn.Params, goal: Array, profile_row: Array,
             scenario: Scenario) -> tuple[Array, Array]:
        params, states = _trajectory(config, weights, variant, goal)
        controls = controls_of(params, profile_row) if controls_of is not None else None
        terms = cost_terms(goal, states, controls, scenario)
        return terms @ scenario.weights, terms

    return cost


def build_step_fn(config: irbfn.IRBFNConfig, variant: Variant):
    """The jitted `(weights, rows (B, w), adam, scenario, step_size) -> (rows', adam', cost (B,),
    terms (B, 5))`: the cost of `rows` and one Adam step on their (x, y, theta)."""
    cost_of = goal_cost_fn(config, variant)
    adam = optax.scale_by_adam()
    width = len(GOAL_COLUMNS)
    free = jnp.asarray(FREE_COLUMNS)

    def step(weights: irbfn.Params, rows: Array, state: optax.OptState, scenario: Scenario,
             step_size: Array):
        goals, extra = rows[:, :width], rows[:, width:]
        value_and_grad = jax.value_and_grad(
            lambda g, q: cost_of(weights, g, q, scenario), has_aux=True)
        (total, terms), grads = jax.vmap(value_and_grad)(goals, extra)
        # A goal whose trajectory is not finite (no plan there) stays where it is.
        grads = jnp.where(jnp.isfinite(grads), grads, 0.0) * free
        updates, state = adam.update(grads, state)
        moved = jnp.clip(goals - step_size * updates, GOAL_LOW, GOAL_HIGH)
        return jnp.concatenate([moved, extra], axis=1), state, total, terms

    return jax.jit(step), adam


# ---------------------------------------------------------------------------------- the loop


class OptimizeResult(NamedTuple):
    """What `optimize_goals` returns (numpy arrays).

    Attributes:
      goals: `(n, 5)` the lowest-cost iterate of each goal.
      plan: the trajectories of those goals (as `Planner.generate`).
      cost_history: `(k + 1, n)` cost of each goal's iterate before step 1..k and after step k.
      initial_terms: `(n, 5)` the terms (TERM_NAMES) at the given goals.
      final_terms: `(n, 5)` the terms at the returned goals.
      final_cost: `(n,)` weighted sum of final_terms.
      steps: gradient steps taken (k).
      stopped: "steps" (all done), "time_budget" or "cancelled".
      elapsed_s: wall time of the loop, compilation excluded.
      compile_s: time of the call that compiled the step (0 when it was compiled already).
      best_index: the goal with the lowest final cost.
    """

    goals: np.ndarray
    plan: Plan
    cost_history: np.ndarray
    initial_terms: np.ndarray
    final_terms: np.ndarray
    final_cost: np.ndarray
    steps: int
    stopped: str
    elapsed_s: float
    compile_s: float
    best_index: int


def _check_loop(steps: object, step_size: object,
                time_budget_s: object) -> tuple[int, float, float]:
    if isinstance(steps, bool) or not isinstance(steps, (int, np.integer)) or \
            not 1 <= steps <= limits.MAX_OPTIMIZE_STEPS:
        raise InvalidRequest(f"steps must be an integer in [1, {limits.MAX_OPTIMIZE_STEPS}], got "
                             f"{steps!r}", field="steps")
    size = float(step_size) if isinstance(step_size, numbers.Real) else math.nan
    if not (math.isfinite(size) and 0 < size <= limits.MAX_OPTIMIZE_STEP_SIZE):
        raise InvalidRequest(f"step_size must be in (0, {limits.MAX_OPTIMIZE_STEP_SIZE:g}], got "
                             f"{step_size!r}", field="step_size")
    budget = float(time_budget_s) if isinstance(time_budget_s, numbers.Real) else math.nan
    if not (math.isfinite(budget) and 0 < budget * 1e3 <= limits.MAX_OPTIMIZE_TIME_MS):
        raise InvalidRequest(f"time_budget_ms must be in (0, {limits.MAX_OPTIMIZE_TIME_MS:g}]",
                             field="time_budget_ms")
    return int(steps), size, budget


def optimize_goals(planner: Planner, goals: object, cost: CostSpec, *,
                   num_samples: int = limits.DEFAULT_OPTIMIZE_NUM_SAMPLES, refine_steps: int = 0,
                   vehicle: VehicleProfile | None = None,
                   speed_profile: SpeedProfile | None = None,
                   max_steering_rate: float | None = None, max_lateral_accel: float | None = None,
                   steps: int = limits.DEFAULT_OPTIMIZE_STEPS,
                   step_size: float = limits.DEFAULT_OPTIMIZE_STEP_SIZE,
                   time_budget_s: float = limits.DEFAULT_OPTIMIZE_TIME_MS / 1e3,
                   stop: threading.Event | None = None,
                   clock: Callable[[], float] = time.monotonic) -> OptimizeResult:
    """Improve candidate goals by gradient steps on a trajectory cost.

    Args:
      planner: the loaded planner (its compiled-function cache holds the step function).
      goals: `(n, 3..5)` candidates, 1 <= n <= MAX_OPTIMIZE_GOALS.
      cost: the cost terms and weights.
      num_samples: states the cost is evaluated on (and the returned plan has), 2..MAX.
      refine_steps, vehicle, speed_profile, max_steering_rate, max_lateral_accel: as in
        `Planner.generate`.
      steps: at most this many gradient steps (1..MAX_OPTIMIZE_STEPS).
      step_size: Adam learning rate, metres or radians per step.
      time_budget_s: stop stepping when the next step would end after this much wall time
        (a compilation on first use of a shape is not counted; the first evaluation always runs).
      stop: set it to stop early (the caller gave up); the result so far is returned.
      clock: monotonic seconds (tests pass a fake).
    Returns:
      OptimizeResult. Raises InvalidRequest naming the bad field.
    """
    from trajgen.core.solver import as_goal_array

    rows = as_goal_array(goals, dtype=np.float32)
    if len(rows) > limits.MAX_OPTIMIZE_GOALS:
        raise InvalidRequest(f"at most {limits.MAX_OPTIMIZE_GOALS} candidate goals, got "
                             f"{len(rows)}", field="goals")
    steps, step_size, time_budget_s = _check_loop(steps, step_size, time_budget_s)
    columns = columns_for(speed_profile, max_steering_rate=max_steering_rate,
                          max_lateral_accel=max_lateral_accel)
    variant = Variant(num_samples, False, int(refine_steps), vehicle or DEFAULT_VEHICLE,
                      kind_of(speed_profile))
    variant.check()
    if num_samples < 2:
        raise InvalidRequest("the cost needs states: num_samples must be at least 2",
                             field="num_samples")
    scenario = jax.tree.map(jnp.asarray, scenario_from(cost, has_profile=columns is not None))
    n = len(rows)
    size = bucket_for(n, planner.buckets) if n <= planner.buckets[-1] else n
    wide = widen(rows, columns)
    padded = np.concatenate([wide, np.repeat(wide[-1:], size - n, 0)]) if size > n else wide
    step_fn, adam = planner._compiled(("optimize", variant),
                                      lambda: build_step_fn(planner.config, variant))
    started = clock()
    current = jnp.asarray(padded)
    state = adam.init(current[:, :len(GOAL_COLUMNS)])
    lr = jnp.asarray(step_size, jnp.float32)
    history: list[np.ndarray] = []
    best_cost = np.full(n, np.inf, np.float32)
    best_rows = rows.copy()
    best_terms = np.zeros((n, len(TERM_NAMES)), np.float32)
    initial_terms = None
    stopped, taken, last_step_s = "steps", 0, 0.0
    compile_s = 0.0
    for k in range(steps + 1):
        t0 = clock()
        before = step_fn._cache_size()
        nxt, state, total, terms = step_fn(planner.weights, current, state, scenario, lr)
        total, terms = np.asarray(total)[:n], np.asarray(terms)[:n]
        last_step_s = clock() - t0
        if step_fn._cache_size() != before:  # this call compiled: the budget starts after it
            compile_s, started, last_step_s = last_step_s, clock(), 0.0
        history.append(total)
        if initial_terms is None:
            initial_terms = terms
        better = np.isfinite(total) & (total < best_cost)
        best_cost[better] = total[better]
        best_rows[better] = np.asarray(current)[:n, :len(GOAL_COLUMNS)][better]
        best_terms[better] = terms[better]
        if k == steps:
            break
        if stop is not None and stop.is_set():
            stopped = "cancelled"
            break
        if clock() - started + last_step_s > time_budget_s:
            stopped = "time_budget"
            break
        current = nxt
        taken += 1
    elapsed = clock() - started
    plan = planner.generate(best_rows, num_samples=num_samples, refine_steps=refine_steps,
                            vehicle=vehicle, speed_profile=speed_profile,
                            max_steering_rate=max_steering_rate,
                            max_lateral_accel=max_lateral_accel)
    final_cost = np.where(np.isfinite(best_cost), best_cost, history[-1]).astype(np.float32)
    best_index = int(np.argmin(np.where(np.isfinite(final_cost), final_cost, np.inf)))
    return OptimizeResult(
        goals=best_rows, plan=plan, cost_history=np.stack(history), initial_terms=initial_terms,
        final_terms=best_terms, final_cost=final_cost, steps=taken, stopped=stopped,
        elapsed_s=elapsed, compile_s=compile_s, best_index=best_index)


__all__ = [
    "CostSpec",
    "Obstacles",
    "OptimizeResult",
    "PreferredGoal",
    "Scenario",
    "Smoothness",
    "TERM_NAMES",
    "Tracking",
    "build_step_fn",
    "cost_terms",
    "goal_cost_fn",
    "optimize_goals",
    "scenario_from",
]
