"""Speed profiles through the planner: controls, flags, Jacobians, VJP, compile counts, validation,
and the batcher carrying the profile's per-row numbers with the goal rows."""

from __future__ import annotations

import asyncio
import math

import jax
import jax.numpy as jnp
import numpy as np
import pytest

from trajgen import InvalidRequest, VehicleProfile
from trajgen.core import profile
from trajgen.core.profile import Kind
from trajgen.engine.batcher import Batcher, BatcherConfig, BatchOutput
from trajgen.engine.controls import SpeedProfile, columns_for, widen
from trajgen.engine.planner import Planner, Variant, build_plan_fn

GOALS = np.array([
    [5.0, 1.0, 0.2, 0.0, 0.0],
    [3.0, -2.0, -0.5, 0.3, 0.0],
    [8.5, 4.0, 0.9, -0.6, 0.0],
])
TRAPEZOID = SpeedProfile("trapezoidal", v0=0.0, vf=0.5, a_max=1.0, v_max=2.0)
LINEAR = SpeedProfile("linear", v0=1.0, vf=3.0)


@pytest.fixture(scope="module")
def planner():
    return Planner.load(buckets=(1, 8))


def test_plan_carries_controls_consistent_with_its_states(planner):
    plan = planner.generate(GOALS, num_samples=40, speed_profile=TRAPEZOID, refine_steps=2)
    assert plan.controls.shape == (3, 40, 5) and plan.controls.dtype == np.float32
    assert plan.profile_feasible.all() and (plan.limit_violated == 0).all()
    assert np.isnan(plan.violation_arc_length).all()
    s, kappa = plan.states[..., 0], plan.states[..., 4]
    t, v, a, delta, rate = np.moveaxis(plan.controls.astype(np.float64), -1, 0)
    np.testing.assert_allclose(v[:, 0], 0.0, atol=1e-6)
    np.testing.assert_allclose(v[:, -1], 0.5, rtol=1e-5)
    assert v.max() <= 2.0 + 1e-5 and set(np.unique(a).round(5)) <= {-1.0, 0.0, 1.0}
    np.testing.assert_allclose(delta, np.arctan(0.33 * kappa), rtol=1e-5, atol=1e-6)
    np.testing.assert_allclose(np.diff(t), 2 * np.diff(s) / (v[:, 1:] + v[:, :-1]), rtol=2e-2)
    # the same as the core functions on the returned params
    for i in range(3):
        row = profile.inputs_from(jnp.asarray(columns_for(TRAPEZOID)))
        expected = profile.sample_controls(jnp.asarray(plan.params[i]), row, 40,
                                           kind=Kind.TRAPEZOIDAL, wheelbase=0.33)
        np.testing.assert_allclose(plan.controls[i], expected, rtol=1e-5, atol=1e-6)
    plain = planner.generate(GOALS, num_samples=40, refine_steps=2)
    assert plain.controls is None and plain.profile_feasible is None
    np.testing.assert_array_equal(plain.states, plan.states)


def test_dynamic_limits_are_flagged_with_where(planner):
    fast = SpeedProfile("constant", v0=8.0)
    plan = planner.generate(GOALS, num_samples=10, speed_profile=fast, max_lateral_accel=3.0,
                            max_steering_rate=0.5)
    assert not plan.profile_feasible.any()
    assert set(plan.limit_violated.tolist()) <= {1, 2}
    assert (plan.violation_arc_length >= 0).all()
    assert (plan.violation_arc_length <= plan.params[:, 4] * (1 + 1e-6)).all()
    slow = planner.generate(GOALS[:1], num_samples=10, speed_profile=SpeedProfile("constant", 0.5),
                            max_lateral_accel=3.0, max_steering_rate=0.5)
    assert slow.profile_feasible.all()


def test_jacobian_controls_match_finite_differences(planner):
    variant = Variant(num_samples=6, jacobians=True, refine_steps=2, speed_profile=Kind.LINEAR)
    columns = columns_for(LINEAR, max_lateral_accel=2.0)
    with jax.enable_x64(True):
        weights = jax.tree.map(lambda a: jnp.asarray(a, jnp.float64), planner.weights)
        fn = build_plan_fn(planner.config, variant)
        rows = jnp.asarray(widen(GOALS.astype(np.float32), columns), jnp.float64)
        out = fn(weights, rows)
        assert out["jacobian_controls"].shape == (3, 6, 5, 5)
        h = 1e-5
        for j in range(5):
            e = jnp.zeros(rows.shape[1]).at[j].set(h)
            up, down = fn(weights, rows + e), fn(weights, rows - e)
            fd = (up["controls"] - down["controls"]) / (2 * h)
            np.testing.assert_allclose(out["jacobian_controls"][..., j], fd, rtol=1e-4, atol=1e-5)
    plan = planner.generate(GOALS, num_samples=6, jacobians=True, refine_steps=2,
                            speed_profile=LINEAR, max_lateral_accel=2.0)
    np.testing.assert_allclose(plan.jacobian_controls, np.asarray(out["jacobian_controls"]),
                               rtol=2e-2, atol=2e-3)


def test_vjp_with_control_cotangents_is_the_transposed_jacobian(planner):
    rng = np.random.default_rng(4)
    cot = rng.normal(size=(3, 8, 4)).astype(np.float32)
    ccot = rng.normal(size=(3, 8, 5)).astype(np.float32)
    plan = planner.generate(GOALS, num_samples=8, jacobians=True, refine_steps=1,
                            speed_profile=LINEAR)
    expected = (np.einsum("nsk,nskj->nj", cot, plan.jacobian_states)
                + np.einsum("nsk,nskj->nj", ccot, plan.jacobian_controls))
    got = planner.vjp(GOALS, cot, refine_steps=1, control_cotangents=ccot, speed_profile=LINEAR)
    # Both are float32 derivatives through one Newton step, whose 3x3 solve amplifies rounding:
    # for the third goal the batched forward mode's d arc_length / d kappa_f is 0.2 % from a
    # float64 reference (-2.3335 against -2.3382; unbatched float32 jacfwd or jacrev: 0.07 %), so
    # 0.5 % relative.
    np.testing.assert_allclose(got, expected, rtol=5e-3, atol=1e-3)
    with pytest.raises(InvalidRequest) as info:
        planner.vjp(GOALS, cot, control_cotangents=ccot)
    assert info.value.field == "control_cotangents"
    with pytest.raises(InvalidRequest) as info:
        planner.vjp(GOALS, cot, control_cotangents=ccot[:, :, :4], speed_profile=LINEAR)
    assert info.value.field == "control_cotangents"


def test_new_speeds_and_limits_do_not_recompile():
    planner = Planner.load(buckets=(1, 8))
    planner.warmup([Variant(num_samples=12, speed_profile=Kind.TRAPEZOIDAL)])
    compiled = planner.compiles
    for v0, vf, a_max, v_max, rate in ((0.0, 0.0, 1.0, 2.0, None), (1.0, 3.0, 0.5, 4.0, 0.2),
                                       (2.5, 0.0, 2.0, 2.5, 1.0)):
        plan = planner.generate(GOALS, num_samples=12,
                                speed_profile=SpeedProfile("trapezoidal", v0, vf, a_max, v_max),
                                max_steering_rate=rate)
        assert plan.controls[:, 0, 1] == pytest.approx(v0, abs=1e-6)
    assert planner.compiles == compiled


@pytest.mark.parametrize("speed_profile,limits_,field", [
    (SpeedProfile("constant", 0.0), {}, "speed_profile.v0"),
    (SpeedProfile("constant", 2.0, vf=1.0), {}, "speed_profile.vf"),
    (SpeedProfile("constant", math.nan), {}, "speed_profile.v0"),
    (SpeedProfile("constant", 1000.0), {}, "speed_profile.v0"),
    (SpeedProfile("linear", 1.0), {}, "speed_profile.vf"),
    (SpeedProfile("linear", 1.0, vf=0.0), {}, "speed_profile.vf"),
    (SpeedProfile("linear", 1.0, vf=2.0, a_max=-1.0), {}, "speed_profile.a_max"),
    (SpeedProfile("trapezoidal", 1.0, vf=2.0), {}, "speed_profile.a_max"),
    (SpeedProfile("trapezoidal", 3.0, vf=2.0, a_max=1.0, v_max=2.0), {}, "speed_profile.v_max"),
    (SpeedProfile("trapezoidal", 0.0, vf=0.0, a_max=1.0), {}, "speed_profile.v_max"),
    (SpeedProfile("fast", 1.0), {}, "speed_profile.kind"),
    (SpeedProfile("constant", 1.0), {"max_steering_rate": -1.0}, "vehicle.max_steering_rate"),
    (SpeedProfile("constant", 1.0), {"max_lateral_accel": math.inf}, "vehicle.max_lateral_accel"),
    (None, {"max_lateral_accel": 2.0}, "vehicle.max_lateral_accel"),
])
def test_bad_profiles_are_rejected_naming_the_field(planner, speed_profile, limits_, field):
    with pytest.raises(InvalidRequest) as info:
        planner.generate(GOALS, num_samples=5, speed_profile=speed_profile, **limits_)
    assert info.value.field == field


def test_profile_variant_keeps_the_vehicle_check():
    with pytest.raises(InvalidRequest) as info:
        Variant(speed_profile=Kind.CONSTANT, vehicle=VehicleProfile(0.0, 0.4)).check()
    assert info.value.field == "vehicle.wheelbase"
    assert Variant(speed_profile=Kind.LINEAR).row_width == 11 and Variant().row_width == 5


def test_batcher_carries_wide_rows_and_keeps_one_width_per_key():
    def device(rows: np.ndarray, key) -> BatchOutput:
        width = np.full(len(rows), rows.shape[1])
        return BatchOutput({"speeds": rows[:, 5:9].sum(axis=1), "width": width}, len(rows))

    async def scenario():
        batcher = Batcher(device, BatcherConfig(max_delay_s=0.2, max_queue_rows=64))
        await batcher.start()
        try:
            wide = widen(GOALS.astype(np.float32), columns_for(TRAPEZOID))
            first = asyncio.ensure_future(batcher.submit(wide, "k", timeout_s=5))
            await asyncio.sleep(0.01)  # queued, waiting for more rows of "k"
            with pytest.raises(InvalidRequest) as info:
                await batcher.submit(GOALS.astype(np.float32), "k", timeout_s=5)
            assert info.value.field == "goals"
            narrow = await batcher.submit(GOALS.astype(np.float32), "other", timeout_s=5)
            result = await first
            return result, narrow
        finally:
            await batcher.stop(grace_s=1.0)

    result, narrow = asyncio.run(scenario())
    np.testing.assert_allclose(result.arrays["speeds"], 0.0 + 0.5 + 1.0 + 2.0)  # v0, vf, a, v_max
    assert (result.arrays["width"] == 11).all() and (narrow.arrays["width"] == 5).all()
