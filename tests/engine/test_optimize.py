"""Goal selection by gradient: the cost terms, the cost falling on a fixed scenario, the gradient
against finite differences of the cost, bounds, compile reuse and rejected cost specifications."""

from __future__ import annotations

import itertools
import math
import threading

import jax
import jax.numpy as jnp
import numpy as np
import pytest

from trajgen import InvalidRequest
from trajgen.core.profile import Kind
from trajgen.engine import optimize as opt
from trajgen.engine.controls import SpeedProfile, columns_for
from trajgen.engine.planner import Planner, Variant

# Candidates around a lane at y = 0.5 with an obstacle on it at x = 4, preferring (6, 0.5, 0).
GOALS = np.array([
    [5.0, 1.2, 0.3, 0.0, 0.0],
    [4.5, -0.8, -0.2, 0.1, 0.0],
    [6.5, 1.8, 0.4, 0.0, 0.0],
    [7.0, 0.0, -0.1, -0.2, 0.0],
])
LANE = np.array([[0.0, 0.5], [4.0, 0.5], [8.0, 0.5], [10.0, 0.8]])
COST = opt.CostSpec(
    tracking=opt.Tracking(LANE, 1.0),
    obstacles=opt.Obstacles(np.array([[4.0, 1.5, 0.4], [2.5, -1.0, 0.3]]), 0.2, 2.0),
    smoothness=opt.Smoothness(curvature_weight=0.2, steering_rate_weight=0.05),
    preferred_goal=opt.PreferredGoal(6.0, 0.5, 0.0, 0.1),
)
PROFILE = SpeedProfile("linear", v0=1.0, vf=2.0)


@pytest.fixture(scope="module")
def planner():
    return Planner.load(buckets=(1, 8))


def test_cost_terms_on_known_geometry():
    xy = jnp.array([[1.0, 0.5], [4.0, 0.5], [9.0, 0.65]])  # on the lane (the last on its bend)
    scenario = opt.scenario_from(COST, has_profile=True)
    d = opt.tracking_cost(xy, jnp.asarray(scenario.polyline), jnp.asarray(scenario.segment_mask))
    assert -opt.TRACKING_SOFTMIN_M2 * math.log(2) <= float(d) < 1e-6
    one_metre_off = xy + jnp.array([0.0, 1.0])
    off = opt.tracking_cost(one_metre_off[:2], jnp.asarray(scenario.polyline),
                            jnp.asarray(scenario.segment_mask))
    assert float(off) == pytest.approx(1.0, abs=2e-3)
    # an obstacle: about the penetration inside the inflated circle, about 0 well outside
    circles, mask = jnp.asarray(scenario.circles), jnp.asarray(scenario.circle_mask)
    inside = opt.obstacle_cost(jnp.array([[4.0, 1.5]]), circles, mask, jnp.float32(0.2))
    assert float(inside) == pytest.approx(0.6, abs=0.01)
    far = opt.obstacle_cost(jnp.array([[20.0, 20.0]]), circles, mask, jnp.float32(0.2))
    assert float(far) < 1e-6
    goal = jnp.array([6.0, 0.5, 2 * math.pi - 0.1, 0.0, 0.0])  # heading wraps
    preferred = opt.preferred_goal_cost(goal, jnp.array([6.0, 0.5, 0.0]))
    assert float(preferred) == pytest.approx(0.01, rel=1e-4)


def test_optimisation_lowers_the_cost(planner):
    result = opt.optimize_goals(planner, GOALS, COST, num_samples=16, refine_steps=1,
                                speed_profile=PROFILE, steps=25, step_size=0.1)
    assert result.steps == 25 and result.stopped == "steps"
    assert result.cost_history.shape == (26, len(GOALS))
    initial = result.cost_history[0]
    np.testing.assert_allclose(initial, opt.scenario_from(COST, has_profile=True).weights
                               @ result.initial_terms.T, rtol=1e-5)
    assert (result.final_cost < initial).all()
    assert result.final_cost.sum() < 0.6 * initial.sum()
    assert result.best_index == int(np.argmin(result.final_cost))
    np.testing.assert_array_equal(result.goals[:, 3:], GOALS[:, 3:].astype(np.float32))
    # the returned plan is that of the returned goals
    again = planner.generate(result.goals, num_samples=16, refine_steps=1, speed_profile=PROFILE)
    np.testing.assert_allclose(result.plan.states, again.states, rtol=1e-6, atol=1e-6)
    assert result.plan.controls.shape == (len(GOALS), 16, 5)


def test_gradient_matches_finite_differences_of_the_cost(planner):
    variant = Variant(num_samples=12, refine_steps=2, speed_profile=Kind.LINEAR)
    with jax.enable_x64(True):
        weights = jax.tree.map(lambda a: jnp.asarray(a, jnp.float64), planner.weights)
        scenario = jax.tree.map(lambda a: jnp.asarray(a, jnp.float64) if a.dtype.kind == "f"
                                else jnp.asarray(a), opt.scenario_from(COST, has_profile=True))
        row = jnp.asarray(columns_for(PROFILE), jnp.float64)
        cost = opt.goal_cost_fn(planner.config, variant)

        # jitted: run op by op, the 33 evaluations in float64 took about a minute
        total = jax.jit(lambda goal: cost(weights, goal, row, scenario)[0])
        gradient = jax.jit(jax.grad(total))

        for goal in GOALS[:3]:
            g = jnp.asarray(goal)
            grad = np.asarray(gradient(g))
            h = 1e-5
            fd = np.array([(total(g.at[j].add(h)) - total(g.at[j].add(-h))) / (2 * h)
                           for j in range(5)])
            np.testing.assert_allclose(grad, fd, rtol=1e-4, atol=1e-6)
            assert np.abs(grad[:3]).max() > 1e-3  # a real gradient, not a flat spot


def test_time_budget_and_stop_bound_the_loop(planner):
    ticks = itertools.count()
    slow_clock = lambda: float(next(ticks))  # noqa: E731 - every reading one second later
    result = opt.optimize_goals(planner, GOALS, COST, num_samples=16, speed_profile=PROFILE,
                                steps=50, time_budget_s=3.0, clock=slow_clock)
    assert result.stopped == "time_budget" and 0 < result.steps < 3
    assert len(result.cost_history) == result.steps + 1
    stop = threading.Event()
    stop.set()
    result = opt.optimize_goals(planner, GOALS, COST, num_samples=16, speed_profile=PROFILE,
                                steps=50, stop=stop)
    assert result.stopped == "cancelled" and result.steps == 0
    np.testing.assert_array_equal(result.goals, GOALS.astype(np.float32))


def test_new_weights_polylines_and_obstacles_do_not_recompile(planner):
    kwargs = dict(num_samples=16, speed_profile=PROFILE, steps=2)
    opt.optimize_goals(planner, GOALS, COST, **kwargs)  # compiled (or already)
    other = opt.CostSpec(
        tracking=opt.Tracking(LANE[:3] + 0.2, 3.0),  # 3 points: same polyline bucket
        obstacles=opt.Obstacles(np.array([[3.0, 0.0, 0.5]]), 0.0, 1.0),  # 1 circle: same bucket
        preferred_goal=opt.PreferredGoal(5.0, 0.0, 0.2, 1.0))
    result = opt.optimize_goals(planner, GOALS[:2], other,
                                **{**kwargs, "speed_profile": SpeedProfile("linear", 2.0, 0.5)})
    assert result.compile_s == 0.0


@pytest.mark.parametrize("change,field", [
    (dict(cost=opt.CostSpec()), "cost"),
    (dict(cost=opt.CostSpec(smoothness=opt.Smoothness(0.0, 0.0))), "cost"),
    (dict(cost=opt.CostSpec(tracking=opt.Tracking(LANE[:1]))), "cost.tracking.polyline"),
    (dict(cost=opt.CostSpec(tracking=opt.Tracking(np.array([[0, 0], [1, np.nan]])))),
     "cost.tracking.polyline[1]"),
    (dict(cost=opt.CostSpec(tracking=opt.Tracking(LANE, -1.0))), "cost.tracking.weight"),
    (dict(cost=opt.CostSpec(tracking=opt.Tracking(LANE, 1e9))), "cost.tracking.weight"),
    (dict(cost=opt.CostSpec(obstacles=opt.Obstacles(np.array([[1.0, 1.0, 0.0]])))),
     "cost.obstacles.circles[0].radius"),
    (dict(cost=opt.CostSpec(obstacles=opt.Obstacles(np.zeros((2, 2))))), "cost.obstacles.circles"),
    (dict(cost=opt.CostSpec(obstacles=opt.Obstacles(np.array([[1.0, 1.0, 1.0]]), -0.5))),
     "cost.obstacles.margin"),
    (dict(cost=opt.CostSpec(smoothness=opt.Smoothness(0.0, 1.0)), speed_profile=None),
     "cost.smoothness.steering_rate_weight"),
    (dict(cost=opt.CostSpec(preferred_goal=opt.PreferredGoal(1.0, 2.0, 4.0))),
     "cost.preferred_goal.theta"),
    (dict(steps=0), "steps"),
    (dict(steps=10_000), "steps"),
    (dict(step_size=0.0), "step_size"),
    (dict(time_budget_s=-1.0), "time_budget_ms"),
    (dict(num_samples=0), "num_samples"),
    (dict(goals=np.tile(GOALS, (200, 1))), "goals"),
    (dict(speed_profile=SpeedProfile("linear", 1.0)), "speed_profile.vf"),
])
def test_bad_specifications_are_rejected_naming_the_field(planner, change, field):
    kwargs = dict(goals=GOALS, cost=COST, num_samples=8, speed_profile=PROFILE, steps=2)
    kwargs.update(change)
    goals, cost = kwargs.pop("goals"), kwargs.pop("cost")
    with pytest.raises(InvalidRequest) as info:
        opt.optimize_goals(planner, goals, cost, **kwargs)
    assert info.value.field == field
