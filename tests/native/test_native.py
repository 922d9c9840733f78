"""The native CPU kernels against the pure-JAX functions they replace: values, Jacobians, errors."""

from __future__ import annotations

import dataclasses
import functools

import jax
import jax.numpy as jnp
import numpy as np
import pytest

from trajgen import native
from trajgen.core import spiral
from trajgen.limits import DEFAULT_VEHICLE, SERVING_TOLERANCE
from trajgen.engine.planner import Planner, Variant, chain_jacobians
from trajgen.model import irbfn
from trajgen.model.artifact import bundled_model_dir, load_model
from trajgen.model.predict import net_layout, predict_params


def test_the_kernels_are_built_and_load():
    # make install compiles them (setup.py); a machine with a C++ compiler must have them, or the
    # service silently runs the slower pure-JAX path.
    assert native.available(), native.unavailable_reason()
    assert native.library_path() is not None


def _spiral_params(count: int, seed: int = 0) -> np.ndarray:
    """`(count, 5)`: curvatures in [-1, 1], arc lengths 0.5..20 m (turning up to ~20 rad)."""
    rng = np.random.default_rng(seed)
    knots = rng.uniform(-1.0, 1.0, (count, 4))
    return np.concatenate([knots, rng.uniform(0.5, 20.0, (count, 1))], axis=1)


@functools.partial(jax.jit, static_argnums=1)  # op by op, float64 took seconds per call
def _reference_states(params: jax.Array, num_samples: int) -> jax.Array:
    return jax.vmap(lambda p: spiral.sample_states(p, num_samples))(params)


@pytest.mark.parametrize("num_samples", [2, 3, 17, 100])
def test_states_equal_sample_states(num_samples):
    with jax.enable_x64(True):
        params = jnp.asarray(_spiral_params(64))
        np.testing.assert_allclose(native.sample_states(params, num_samples),
                                   _reference_states(params, num_samples), rtol=0, atol=1e-11)
    params32 = jnp.asarray(_spiral_params(64), jnp.float32)
    np.testing.assert_allclose(native.sample_states(params32, num_samples),
                               _reference_states(params32, num_samples), rtol=0, atol=1e-4)


def test_states_keep_any_leading_shape_and_vmap():
    params = jnp.asarray(_spiral_params(12).reshape(3, 4, 5), jnp.float32)
    batched = native.sample_states(params, 9)
    assert batched.shape == (3, 4, 9, 5) and batched.dtype == jnp.float32
    mapped = jax.vmap(jax.vmap(lambda p: native.sample_states(p, 9)))(params)
    np.testing.assert_array_equal(batched, mapped)
    np.testing.assert_array_equal(jax.jit(native.sample_states, static_argnums=1)(params, 9),
                                  batched)


def test_state_jacobians_equal_forward_mode_through_sample_states():
    with jax.enable_x64(True):
        params = jnp.asarray(_spiral_params(32, seed=1))
        want = jax.jit(jax.vmap(jax.jacfwd(lambda p: spiral.sample_states(p, 40))))(params)
        got = jax.jit(jax.vmap(jax.jacfwd(lambda p: native.sample_states(p, 40))))(params)
        np.testing.assert_allclose(got, want, rtol=1e-10, atol=1e-10)
        states, jac = native.sample_states_and_jacobian(params, 40)
        np.testing.assert_allclose(states, _reference_states(params, 40), atol=1e-11)
        np.testing.assert_allclose(jac, want[:, :, 1:], rtol=1e-10, atol=1e-10)
        # reverse mode goes through the same custom_jvp (transposed)
        loss = lambda f: lambda p: jnp.sum(jnp.sin(f(p)[..., 1:4]))  # noqa: E731
        np.testing.assert_allclose(jax.grad(loss(lambda p: native.sample_states(p, 40)))(params),
                                   jax.grad(loss(lambda p: _reference_states(p, 40)))(params),
                                   rtol=1e-10, atol=1e-10)


@pytest.mark.parametrize("count", [1, 7, 8, 29])  # whole and partial blocks of lanes
def test_chained_state_jacobians_equal_the_product_with_the_chain(count):
    # What the planner's Jacobian call uses: d states / d params times d params / d goal, written
    # by the kernel, against the product of the plain kernel's Jacobian and the chain in JAX.
    rng = np.random.default_rng(count)
    for dtype, rtol in ((jnp.float64, 1e-12), (jnp.float32, 1e-5)):
        with jax.enable_x64(dtype == jnp.float64):
            params = jnp.asarray(_spiral_params(count, seed=count), dtype)
            chain = jnp.asarray(rng.normal(size=(count, 5, 5)), dtype)
            states, jac = native.sample_states_and_jacobian(params, 23)
            chained_states, chained = native.sample_states_and_jacobian(params, 23, chain=chain)
            assert chained.shape == (count, 23, 4, 5) and chained.dtype == dtype
            np.testing.assert_array_equal(chained_states, states)
            want = chain_jacobians(jac, chain)
            scale = float(jnp.abs(want).max())
            np.testing.assert_allclose(chained, want, rtol=rtol, atol=rtol * scale)
    with pytest.raises(ValueError, match=r"chain must have shape \(3, 5, 5\)"):
        native.sample_states_and_jacobian(jnp.ones((3, 5)), 4, chain=jnp.ones((3, 5)))


def test_states_reject_bad_sample_counts_and_dtypes():
    with pytest.raises(ValueError, match="num_samples"):
        native.sample_states(jnp.ones((2, 5)), 1)
    with pytest.raises(ValueError, match="float32 or float64, got bfloat16"):
        native.sample_states(jnp.ones((2, 5), jnp.bfloat16), 3)


@pytest.fixture(scope="module")
def model():
    config, params, _ = load_model(bundled_model_dir())
    return config, params


def _goal_inputs(config: irbfn.IRBFNConfig, count: int, seed: int = 2) -> np.ndarray:
    """`(count, D)` inputs over the whole trained domain and a little beyond its edges."""
    rng = np.random.default_rng(seed)
    low, high = np.array(config.domain_low), np.array(config.domain_high)
    span = high - low
    return rng.uniform(low - 0.05 * span, high + 0.05 * span, (count, len(low)))


def _native_network(config: irbfn.IRBFNConfig, tables: native.NetTables):
    return lambda x: irbfn.apply_sparse_with(
        config, x, lambda xn, regions, gamma: native.region_outputs(xn, regions, gamma, tables))


def test_network_equals_apply_sparse_in_float64(model):
    config, params = model
    with jax.enable_x64(True):
        weights = jax.tree.map(lambda a: jnp.asarray(a, jnp.float64), params)
        x = jnp.asarray(_goal_inputs(config, 400))
        net = jax.jit(_native_network(config, native.net_tables(weights)))
        reference = jax.jit(lambda q: irbfn.apply_sparse(weights, config, q))
        np.testing.assert_allclose(net(x), reference(x), rtol=1e-10, atol=1e-9)
        want = jax.jit(jax.vmap(jax.jacfwd(reference)))(x)
        got = jax.jit(jax.vmap(jax.jacfwd(net)))(x)
        np.testing.assert_allclose(got, want, rtol=1e-9, atol=1e-8)


def test_network_in_float32_rounds_no_worse_than_the_jax_form(model):
    # The bundled model's heads have large weights (docs/accuracy.md), so float32 rounds its
    # outputs by up to ~1e-2; the kernel's sums must round no worse than XLA's.
    config, params = model
    x = _goal_inputs(config, 2000, seed=3)
    with jax.enable_x64(True):
        weights64 = jax.tree.map(lambda a: jnp.asarray(a, jnp.float64), params)
        exact = np.asarray(irbfn.apply_sparse(weights64, config, jnp.asarray(x)))
    weights32 = jax.tree.map(lambda a: jnp.asarray(a, jnp.float32), params)
    x32 = jnp.asarray(x, jnp.float32)
    jax_error = np.abs(np.asarray(irbfn.apply_sparse(weights32, config, x32)) - exact)
    native_error = np.abs(np.asarray(
        _native_network(config, native.net_tables(weights32))(x32)) - exact)
    assert native_error.max() <= 2 * jax_error.max()
    assert np.median(native_error) <= 2 * np.median(jax_error)


def test_network_errors_are_reported_not_read_out_of_bounds(model):
    config, params = model
    tables = native.net_tables(jax.tree.map(lambda a: jnp.asarray(a, jnp.float32), params))
    xn = jnp.zeros((3, config.num_inputs), jnp.float32)
    regions = jnp.array([[0] * 8, [5] * 8, [config.num_regions] * 8], jnp.int32)
    with pytest.raises(Exception, match="region index 1100 outside"):
        jax.block_until_ready(native.region_outputs(xn, regions, jnp.ones(regions.shape), tables))
    with pytest.raises(Exception, match="region index -3 outside"):
        jax.block_until_ready(native.region_outputs(xn, regions.at[1, 6].set(-3),
                                                    jnp.ones(regions.shape), tables))
    short = tables._replace(bias=tables.bias[:-1])
    with pytest.raises(Exception, match="buffer sizes do not match"):
        jax.block_until_ready(native.region_outputs(xn, regions[:2], jnp.ones((2, 8)), short))


def test_network_refuses_derivatives_with_respect_to_its_weights(model):
    config, params = model
    tables = native.net_tables(jax.tree.map(lambda a: jnp.asarray(a, jnp.float32), params))
    xn = jnp.zeros((2, config.num_inputs), jnp.float32)
    regions = jnp.zeros((2, 8), jnp.int32)
    with pytest.raises(NotImplementedError, match="inputs of the network"):
        jax.grad(lambda b: native.region_outputs(xn, regions, jnp.ones((2, 8)),
                                                 tables._replace(bias=b)).sum())(tables.bias)


def _goal_rows(config: irbfn.IRBFNConfig, count: int, seed: int) -> np.ndarray:
    """`(count, 5)` goals whose inputs reach 30 % beyond the domain (past the region grid), with
    kappa_f in [-0.5, 0.5]."""
    rng = np.random.default_rng(seed)
    low, high = np.array(config.domain_low), np.array(config.domain_high)
    inputs = rng.uniform(low - 0.3 * (high - low), high + 0.3 * (high - low), (count, len(low)))
    return np.concatenate([inputs, rng.uniform(-0.5, 0.5, (count, 1))], axis=1)


def test_goal_params_kernel_equals_the_jax_network_and_columns_in_float64(model):
    # One kernel call from goals to params (neighbours, indicators, pairs, sums, columns) against
    # predict_params on the pure-JAX network, also where the sigmoids' tails underflow.
    config, params = model
    goals = _goal_rows(config, 3000, seed=4)
    with jax.enable_x64(True):
        weights = jax.tree.map(lambda a: jnp.asarray(a, jnp.float64), params)
        tables = native.net_tables(weights)
        want = jax.jit(lambda g: predict_params(config, weights, g))(jnp.asarray(goals))
        got = native.goal_params(jnp.asarray(goals), tables, net_layout(config))
        np.testing.assert_allclose(got, want, rtol=1e-10, atol=1e-9)
        # Its derivatives (and the values returned with them) are the JAX composition's.
        jac = jax.jit(jax.vmap(jax.jacfwd(lambda g: predict_params(config, tables, g[None])[0])))
        ref = jax.jit(jax.vmap(jax.jacfwd(lambda g: predict_params(config, weights, g[None])[0])))
        np.testing.assert_allclose(jac(jnp.asarray(goals[:64])), ref(jnp.asarray(goals[:64])),
                                   rtol=1e-9, atol=1e-8)


@pytest.mark.parametrize("grid", [
    # the default grid (3 split dims of 2 neighbours) has a path of its own in the kernel: these
    # are the others, with K = 20 centres (not a multiple of native.CENTRE_BLOCK before padding)
    {"split_dims": (0, 1), "neighbours_per_dim": 3},
    {"split_dims": (0, 1, 2), "neighbours_per_dim": 1},
    {"split_dims": (2,), "neighbours_per_dim": 2},
])
def test_goal_params_kernel_equals_the_jax_network_on_other_grids(grid):
    base = irbfn.IRBFNConfig()
    dims = grid["split_dims"]
    pick = lambda values: tuple(values[d] for d in dims)  # noqa: E731
    config = dataclasses.replace(
        base, centres_per_region=20, neighbours_per_dim=grid["neighbours_per_dim"],
        split_dims=dims, region_size=pick(base.region_size), region_low=pick(base.region_low),
        region_high=pick(base.region_high), zeta=pick(base.zeta))
    goals = _goal_rows(config, 500, seed=6)
    with jax.enable_x64(True):
        weights = irbfn.init_params(config, jax.random.key(0), weight_std=0.3,
                                    dtype=jnp.float64)
        weights = {**weights, "bias": jax.random.normal(jax.random.key(1), weights["bias"].shape,
                                                        jnp.float64)}
        want = jax.jit(lambda g: predict_params(config, weights, g))(jnp.asarray(goals))
        got = native.goal_params(jnp.asarray(goals), native.net_tables(weights),
                                 net_layout(config))
        assert np.abs(np.asarray(want)).max() > 0.1  # a network that computes something
        np.testing.assert_allclose(got, want, rtol=1e-10, atol=1e-9)


def test_goal_params_kernel_in_float32_rounds_no_worse_than_the_jax_form(model):
    config, params = model
    goals = _goal_rows(config, 2000, seed=5)
    with jax.enable_x64(True):
        weights64 = jax.tree.map(lambda a: jnp.asarray(a, jnp.float64), params)
        exact = np.asarray(predict_params(config, weights64, jnp.asarray(goals)))
    weights32 = jax.tree.map(lambda a: jnp.asarray(a, jnp.float32), params)
    goals32 = jnp.asarray(goals, jnp.float32)
    jax_error = np.abs(np.asarray(predict_params(config, weights32, goals32)) - exact)
    # vmapped one goal at a time, as the planner calls it
    one_by_one = jax.jit(jax.vmap(lambda g: predict_params(
        config, native.net_tables(weights32), g[None])[0]))
    native_error = np.abs(np.asarray(one_by_one(goals32)) - exact)
    assert native_error.max() <= 2 * jax_error.max()
    assert np.median(native_error) <= 2 * np.median(jax_error)


def test_goal_params_kernel_rejects_layouts_that_do_not_fit(model):
    config, params = model
    tables = native.net_tables(jax.tree.map(lambda a: jnp.asarray(a, jnp.float32), params))
    goals = jnp.zeros((2, 5), jnp.float32)
    layout = net_layout(config)
    for bad, message in ((layout._replace(input_columns=(0, 1, 2, 7)), "input column"),
                         (layout._replace(param_sources=(-1, 0, 1, -9, 2)), "source is out"),
                         (layout._replace(zeta=(15.0, 15.0)), "attributes do not match"),
                         (layout._replace(num_cells=(11, 10, 9)), "buffer sizes do not match")):
        with pytest.raises(Exception, match=message):
            jax.block_until_ready(native.goal_params(goals, tables, bad))


@pytest.mark.parametrize("dtype", [np.float32, np.float64])
def test_plan_checks_kernel_equals_the_jax_checks(dtype):
    # States, endpoint error, convergence and feasibility from one kernel call against the JAX
    # functions the planner uses without the kernels, on params that are feasible, infeasible,
    # near the limit, of zero or negative length, and not finite.
    rng = np.random.default_rng(6)
    params = np.concatenate([rng.uniform(-0.6, 0.6, (400, 4)), rng.uniform(0.5, 12.0, (400, 1))], 1)
    params[:20, :4] = 0.0  # straight
    params[20:40, 1:3] = params[20:40, [0]]  # constant curvature
    params[40, 4], params[41, 4], params[42, 0], params[43, 4] = 0.0, -1.0, np.nan, np.inf
    goals = np.concatenate([rng.normal(size=(400, 3)), np.zeros((400, 2))], 1)
    with jax.enable_x64(dtype == np.float64):
        p, g = jnp.asarray(params, dtype), jnp.asarray(goals, dtype)
        limit = spiral.curvature_limit(DEFAULT_VEHICLE, dtype)
        # the goal of row 50 is its own endpoint: converged
        g = g.at[50, :3].set(jnp.asarray(spiral.sample_states(p[50], 2)[-1, 1:4], dtype))
        states, error, feasible, converged = jax.jit(
            lambda p, g: native.plan_checks(p, g, limit, 7, SERVING_TOLERANCE))(p, g)
        want_states = native.sample_states(p, 7)
        want_error = jnp.abs(want_states[:, -1, 1:4] - g[:, :3])
        want_feasible = jax.vmap(spiral.is_feasible)(p)
        np.testing.assert_array_equal(states, want_states)
        np.testing.assert_array_equal(error, want_error)
        np.testing.assert_array_equal(feasible, want_feasible)
        np.testing.assert_array_equal(converged, jnp.max(want_error, axis=1) <= SERVING_TOLERANCE)
        assert 0 < int(feasible.sum()) < 400 and not feasible[40:44].any() and converged[50]
        # a count of rows that is not a whole number of the kernel's blocks, the non-finite and
        # non-positive rows in the last, part-filled block
        _, _, part, _ = jax.jit(
            lambda p, g: native.plan_checks(p, g, limit, 7, SERVING_TOLERANCE))(p[:45], g[:45])
        np.testing.assert_array_equal(part, want_feasible[:45])


GOALS = np.array([
    [5.0, 1.0, 0.2, 0.0, 0.0],
    [3.0, -2.0, -0.5, 0.3, 0.0],
    [8.5, 4.0, 0.9, -0.6, 0.0],
    [2.0, 0.3, 0.0, 0.0, 0.0],
    [5.0, 1.0, 0.2, 0.0, 0.4],  # kappa_f != 0
    [30.0, 5.0, 0.3, 0.0, 0.0],  # far outside the domain
])


@pytest.fixture(scope="module")
def planners():
    return {kernels: Planner.load(buckets=(8,), kernels=kernels) for kernels in ("jax", "native")}


def test_planner_picks_the_kernels(planners):
    assert planners["native"].native and not planners["jax"].native
    assert Planner.load(buckets=(8,)).native  # "auto" on a CPU with the kernels built
    with pytest.raises(ValueError, match="kernels must be one of"):
        Planner.load(buckets=(8,), kernels="fast")


def test_architectures_the_kernel_does_not_compute_run_in_pure_jax(model):
    # The kernel computes per-region heads of inverse quadratic kernels; a Gaussian-kernel model
    # must not be served by it ("auto" falls back, "native" refuses).
    config, params = model
    gaussian = dataclasses.replace(config, kernel="gaussian")
    assert not Planner(gaussian, params, {}, buckets=(8,)).native
    with pytest.raises(ValueError, match="inverse quadratic kernel only, not 'gaussian'"):
        Planner(gaussian, params, {}, buckets=(8,), kernels="native")


@pytest.mark.parametrize("variant", [Variant(num_samples=30), Variant(num_samples=0),
                                     Variant(num_samples=30, refine_steps=3),
                                     Variant(num_samples=30, jacobians=True, refine_steps=1)])
def test_planner_outputs_agree_between_the_kernels(planners, variant):
    rows = GOALS.astype(np.float32)
    jax_out, _ = planners["jax"].run_bucket(rows, variant)
    native_out, _ = planners["native"].run_bucket(rows, variant)
    assert jax_out.keys() == native_out.keys()
    for key in ("in_domain", "feasible"):
        np.testing.assert_array_equal(native_out[key], jax_out[key], err_msg=key)
    # float32 rounding of the network (docs/accuracy.md) is the only difference; refinement
    # removes it from the params.
    atol = 2e-4 if variant.refine_steps >= 3 else 2e-2
    for key, value in jax_out.items():
        if value.dtype.kind == "f" and value.size:
            scale = max(1.0, float(np.abs(value).max()))
            np.testing.assert_allclose(native_out[key], value, rtol=0, atol=atol * scale,
                                       err_msg=key)


def test_trailing_copies_of_a_row_get_that_rows_outputs(model):
    # A batch padded to its bucket ends in copies of its last row, which each kernel computes once
    # and copies. Every output row must be bitwise what the same row gives where the copies come
    # first (and are all computed); a trailing row that repeats the params but not the chain
    # of the chained Jacobian is computed.
    config, params = model
    tables = native.net_tables(jax.tree.map(lambda a: jnp.asarray(a, jnp.float32), params))
    limit = spiral.curvature_limit(DEFAULT_VEHICLE, jnp.float32)
    goals = _goal_rows(config, 37, seed=8).astype(np.float32)
    copies = np.repeat(goals[-1:], 27, axis=0)
    chain = np.random.default_rng(8).normal(size=(64, 5, 5)).astype(np.float32)

    @jax.jit
    def kernels(rows, chain):
        p = native.goal_params(rows, tables, net_layout(config))
        states, error, feasible, converged = native.plan_checks(p, rows, limit, 9,
                                                                SERVING_TOLERANCE)
        return (p, states, error, feasible, converged, native.sample_states(p, 2),
                *native.sample_states_and_jacobian(p, 9, chain=chain))

    trailing = kernels(np.concatenate([goals, copies]), chain)
    first = kernels(np.concatenate([copies, goals]), np.concatenate([chain[37:], chain[:37]]))
    for name, got, want in zip(("params", "states", "endpoint_error", "feasible", "converged",
                                "2 states", "chained states", "chained jacobian"),
                               trailing, first):
        np.testing.assert_array_equal(got, np.concatenate([want[27:], want[:27]]), err_msg=name)
    params_out, jacobian = np.asarray(trailing[0]), np.asarray(trailing[-1])
    assert (params_out[36:] == params_out[36]).all()  # the copies' params are equal
    assert not (jacobian[36:] == jacobian[36]).all()  # and their chains are not

    # The pair kernel and its Jacobian (the planner's Jacobian call), tangents not copies.
    rng = np.random.default_rng(9)
    xn = rng.uniform(-1.0, 1.0, (37, 4)).astype(np.float32)
    regions = rng.integers(0, tables.bias.shape[0], (37, 8)).astype(np.int32)
    gamma = rng.uniform(0.0, 1.0, (37, 8)).astype(np.float32)
    tangents = rng.normal(size=(64, 4)).astype(np.float32)

    @jax.jit
    def pairs(xn, regions, gamma, tangents):
        return jax.jvp(lambda x: native.region_outputs(x, regions, gamma, tables), (xn,),
                       (tangents,))

    def stacked(at_end: bool):
        parts = [(a, np.repeat(a[-1:], 27, axis=0)) for a in (xn, regions, gamma)]
        return [np.concatenate(p if at_end else p[::-1]) for p in parts]

    trailing = pairs(*stacked(True), tangents)
    first = pairs(*stacked(False), np.concatenate([tangents[37:], tangents[:37]]))
    for name, got, want in zip(("region outputs", "their tangents"), trailing, first):
        np.testing.assert_array_equal(got, np.concatenate([want[27:], want[:27]]), err_msg=name)
