"""The planner on the bundled model: consistency, refinement, Jacobians, VJP, compile counts."""

from __future__ import annotations

import jax
import jax.numpy as jnp
import numpy as np
import pytest

from tests.helpers import reference_endpoint_batch
from trajgen import InvalidRequest, VehicleProfile
from trajgen.core.profile import Kind
from trajgen.engine.controls import SpeedProfile, columns_for, widen
from trajgen.engine.planner import (
    PACKED_MAX_ROW_VALUES,
    Plan,
    Planner,
    Variant,
    build_packed_plan_fn,
    build_plan_fn,
)
from trajgen.limits import DEFAULT_VEHICLE, SERVING_TOLERANCE

GOALS = np.array([
    [5.0, 1.0, 0.2, 0.0, 0.0],
    [3.0, -2.0, -0.5, 0.3, 0.0],
    [8.5, 4.0, 0.9, -0.6, 0.0],
    [2.0, 0.3, 0.0, 0.0, 0.0],
])


@pytest.fixture(scope="module")
def planner():
    return Planner.load()


def test_plan_shapes_and_consistency(planner):
    plan = planner.generate(GOALS, num_samples=50)
    n = len(GOALS)
    assert plan.params.shape == (n, 5) and plan.states.shape == (n, 50, 5)
    assert plan.endpoint_error.shape == (n, 3) and plan.jacobian_params is None
    assert plan.params.dtype == np.float32 and plan.in_domain.all()
    np.testing.assert_array_equal(plan.params[:, 0], GOALS[:, 3].astype(np.float32))
    np.testing.assert_array_equal(plan.params[:, 3], 0.0)
    # states and endpoint error agree with an independent float64 integration of the params
    ref = reference_endpoint_batch(plan.params.astype(np.float64), nodes=2048)
    np.testing.assert_allclose(plan.states[:, -1, 1:4], ref, atol=1e-4)
    np.testing.assert_allclose(plan.endpoint_error, np.abs(ref - GOALS[:, :3]), atol=1e-4)
    np.testing.assert_allclose(plan.states[:, :, 0], np.linspace(0, plan.params[:, 4:5], 50, axis=1)[..., 0],
                               rtol=1e-6)
    assert np.array_equal(plan.converged, plan.endpoint_error.max(1) <= SERVING_TOLERANCE)


def test_refinement_makes_in_domain_goals_exact(planner):
    raw = planner.generate(GOALS, num_samples=10)
    refined = planner.generate(GOALS, num_samples=10, refine_steps=4)
    assert refined.converged.all()
    assert refined.endpoint_error.max() < 1e-4 < raw.endpoint_error.max()


def test_goals_the_network_does_not_cover_are_flagged_or_solved(planner):
    goals = np.array([
        [5.0, 1.0, 0.2, 0.0, 0.4],  # kappa_f != 0: outside what the network learned
        [10.8, 0.5, 0.1, 0.0, 0.0],  # slightly beyond x = 10
        [30.0, 5.0, 0.3, 0.0, 0.0],  # far outside
    ])
    raw = planner.generate(goals, num_samples=10)
    assert not raw.in_domain.any()
    refined = planner.generate(goals, num_samples=10, refine_steps=8)
    assert not refined.in_domain.any()
    assert refined.converged.all(), refined.endpoint_error
    np.testing.assert_allclose(refined.params[:, 3], goals[:, 4], atol=1e-7)
    ref = reference_endpoint_batch(refined.params.astype(np.float64), nodes=4096)
    assert np.abs(ref - goals[:, :3]).max() < 2e-4


def test_jacobians_match_finite_differences():
    planner = Planner.load()
    variant = Variant(num_samples=6, jacobians=True, refine_steps=2)
    with jax.enable_x64(True):  # the same function in float64, so that differences are clean
        weights = jax.tree.map(lambda a: jnp.asarray(a, jnp.float64), planner.weights)
        fn = build_plan_fn(planner.config, variant)
        goals = jnp.asarray(GOALS[:3])
        out = fn(weights, goals)
        h = 1e-5
        for j in range(5):
            e = jnp.zeros(5).at[j].set(h)
            up, down = fn(weights, goals + e), fn(weights, goals - e)
            fd_params = (up["params"] - down["params"]) / (2 * h)
            fd_states = (up["states"][..., 1:5] - down["states"][..., 1:5]) / (2 * h)
            np.testing.assert_allclose(out["jacobian_params"][..., j], fd_params, rtol=1e-4, atol=1e-5)
            np.testing.assert_allclose(out["jacobian_states"][..., j], fd_states, rtol=1e-4, atol=1e-5)
    # the float32 serving path returns the same derivatives, to float32 accuracy
    plan = planner.generate(GOALS[:3], num_samples=6, jacobians=True, refine_steps=2)
    np.testing.assert_allclose(plan.jacobian_params, np.asarray(out["jacobian_params"]),
                               rtol=2e-2, atol=2e-3)
    np.testing.assert_allclose(plan.jacobian_states, np.asarray(out["jacobian_states"]),
                               rtol=2e-2, atol=2e-3)


def test_vjp_is_the_transposed_jacobian(planner):
    rng = np.random.default_rng(0)
    cot = rng.normal(size=(len(GOALS), 8, 4)).astype(np.float32)
    plan = planner.generate(GOALS, num_samples=8, jacobians=True, refine_steps=1)
    expected = np.einsum("nsk,nskj->nj", cot, plan.jacobian_states)
    np.testing.assert_allclose(planner.vjp(GOALS, cot, refine_steps=1), expected, rtol=1e-3, atol=1e-3)
    with pytest.raises(InvalidRequest, match="state_cotangents"):
        planner.vjp(GOALS, cot[:, :, :3])


def test_no_compilation_after_warmup():
    planner = Planner.load()
    planner.warmup([Variant(num_samples=20)])
    compiled = planner.compiles
    assert compiled == len(planner.buckets)
    for n in (1, 3, 8, 9, 500, 4097):
        goals = np.tile(GOALS, (n // len(GOALS) + 1, 1))[:n]
        plan = planner.generate(goals, num_samples=20)
        assert plan.params.shape == (n, 5)
    assert planner.compiles == compiled
    # a request larger than the largest bucket is split and reassembled in order
    big = planner.generate(np.tile(GOALS, (1100, 1)), num_samples=20)
    np.testing.assert_allclose(big.params[-4:], planner.generate(GOALS, num_samples=20).params, atol=1e-6)


def test_equal_variants_share_a_function_and_outputs_come_in_plan_order(planner):
    """A transport builds a new Variant per request: an equal one finds the compiled function.
    run_bucket's arrays come in Plan's field order (which lets the engine's batcher build the
    Plan, values_type); Plan.of builds the same Plan from them in that order or any other."""
    first = Variant(num_samples=20, jacobians=True)
    again = Variant(20, True, 0, VehicleProfile(*DEFAULT_VEHICLE))
    assert first == again and hash(first) == hash(again) and first is not again
    planner.warmup([first])
    compiled = planner.compiles
    assert planner.is_warm(again)
    arrays, _ = planner.run_bucket(GOALS.astype(np.float32), again)
    assert planner.compiles == compiled
    assert list(arrays) == list(Plan._fields[:8])  # the plain outputs, then both Jacobians
    plan = Plan.of(tuple(arrays), tuple(arrays.values()))
    reordered = dict(reversed(list(arrays.items())))
    by_name = Plan.of(tuple(reordered), tuple(reordered.values()))
    for built in (plan, by_name):
        assert all(built._asdict()[name] is array for name, array in arrays.items())
        assert built.controls is None and built.jacobian_controls is None


@pytest.mark.parametrize("variant", [
    Variant(num_samples=0), Variant(num_samples=7), Variant(num_samples=7, jacobians=True),
    Variant(num_samples=5, refine_steps=1, speed_profile=Kind.TRAPEZOIDAL),
    Variant(num_samples=5, jacobians=True, speed_profile=Kind.LINEAR),
], ids=["params", "states", "jacobians", "profile", "profile-jacobians"])
def test_run_bucket_cuts_the_packed_outputs_into_the_plan_functions_arrays(planner, variant):
    """run_bucket runs the packed function: its small outputs, concatenated per dtype, are cut
    back into exactly the arrays (values, dtypes, shapes) of build_plan_fn's dict, in Plan order."""
    rows = GOALS[:3].astype(np.float32)  # padded to the 4 bucket
    if variant.speed_profile:
        speed_profile = (SpeedProfile("trapezoidal", v0=0.0, vf=0.5, a_max=1.0, v_max=2.0)
                         if variant.speed_profile == Kind.TRAPEZOIDAL
                         else SpeedProfile("linear", v0=1.0, vf=3.0))
        columns = columns_for(speed_profile, max_lateral_accel=2.0)
        rows = widen(rows, columns)
    size = planner.bucket_of(len(rows))
    padded = np.concatenate([rows, np.repeat(rows[-1:], size - len(rows), axis=0)])  # as run_bucket
    expected = {k: np.asarray(v)[:len(rows)]
                for k, v in build_plan_fn(planner.config, variant)(planner.serving_weights,
                                                                   padded).items()}
    packed_fn, _ = build_packed_plan_fn(planner.config, variant, planner.serving_weights)
    packed = packed_fn(planner.serving_weights, padded)
    small = [k for k, v in expected.items() if np.prod(v.shape[1:]) <= PACKED_MAX_ROW_VALUES]
    assert len(packed) == len(expected) - len(small) + len({expected[k].dtype for k in small})
    arrays, padded_to = planner.run_bucket(rows, variant)
    assert padded_to == size > len(rows)
    names = [k for k in Plan._fields if k in expected or k == "states"]
    assert list(arrays) == names
    for name in names:
        got = arrays[name]
        if name == "states" and not variant.num_samples:
            assert got.shape == (len(rows), 0, 5)
            continue
        assert got.dtype == expected[name].dtype and got.shape == expected[name].shape, name
        np.testing.assert_array_equal(got, expected[name], err_msg=name)


@pytest.mark.parametrize("kwargs, field", [
    ({"num_samples": 1}, "num_samples"),
    ({"num_samples": 1001}, "num_samples"),
    ({"refine_steps": 11}, "refine_steps"),
    ({"vehicle": VehicleProfile(0.0, 0.4)}, "vehicle.wheelbase"),
    ({"vehicle": VehicleProfile(0.33, 2.0)}, "vehicle.max_steering_angle"),
])
def test_bad_options_are_rejected(planner, kwargs, field):
    with pytest.raises(InvalidRequest) as info:
        planner.generate(GOALS, **kwargs)
    assert info.value.field == field


def test_bad_goals_and_no_states(planner):
    with pytest.raises(InvalidRequest) as info:
        planner.generate([[1.0, np.nan, 0.0]])
    assert info.value.field == "goals[0].y"
    plan = planner.generate(GOALS, num_samples=0)
    assert plan.states.shape == (len(GOALS), 0, 5)
    wide = VehicleProfile(0.33, 1.2)
    assert planner.generate(GOALS, vehicle=wide).feasible.sum() >= planner.generate(GOALS).feasible.sum()
