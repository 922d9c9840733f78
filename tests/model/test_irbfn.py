"""IRBFN: dense vs sparse form, indicators, gradients, domain, config, parameter count, NNX wrapper."""

from __future__ import annotations

import dataclasses
import itertools
import json
import math

import jax
import jax.numpy as jnp
import numpy as np
import pytest
from flax import nnx

from trajgen.errors import ModelFileError
from trajgen.model.irbfn import (
    IRBFN,
    IRBFNConfig,
    apply_dense,
    apply_sparse,
    features_sparse,
    in_domain,
    flatten_params,
    indicator,
    init_params,
    param_count,
    param_shapes,
)

# Small configs keep the dense form cheap: the default grid with 8 centres per region.
SMALL_K = 8
# kappa0 split too: 6 cells of 0.5 over [-1.5, 1.5]; zeta * size / 2 = 10 keeps the tails of the
# regions the sparse form drops below exp(-20).
KAPPA0_SPLIT = dict(
    split_dims=(0, 1, 2, 3),
    region_size=(1.0, 1.6, math.pi / 8, 0.5),
    region_low=(0.0, -8.0, -math.pi / 2 - math.pi / 8, -1.5),
    region_high=(11.0, 8.0, math.pi / 2 + math.pi / 8, 1.5),
    zeta=(15.0, 15.0, 100.0, 40.0),
)
# The paper's unextended layout: region grid bounds = data bounds in x and theta.
PAPER_GRID = dict(region_low=(1.0, -8.0, -math.pi / 2), region_high=(10.0, 8.0, math.pi / 2))


# Jitted forms (config is hashable, so static): eager dispatch of the many small ops is slow.
sparse_fn = jax.jit(apply_sparse, static_argnums=1)
dense_fn = jax.jit(apply_dense, static_argnums=1)
features_fn = jax.jit(features_sparse, static_argnums=1)
indicator_fn = jax.jit(indicator, static_argnums=0)


def small_config(**overrides) -> IRBFNConfig:
    return IRBFNConfig(centres_per_region=SMALL_K, **overrides)


def probe_points(config: IRBFNConfig, n_random: int, seed: int) -> np.ndarray:
    """`(m, D)` float32 inputs: uniform in the domain, its corners, a point on each face, points
    exactly on every cell boundary and cell centre inside the domain (per split dim)."""
    rng = np.random.default_rng(seed)
    low, high = np.array(config.domain_low), np.array(config.domain_high)
    d = config.num_inputs
    parts = [rng.uniform(low, high, (n_random, d)), np.array(list(itertools.product(*zip(low, high))))]
    faces = rng.uniform(low, high, (2 * d, d))
    faces[np.arange(d) * 2, np.arange(d)] = low
    faces[np.arange(d) * 2 + 1, np.arange(d)] = high
    parts.append(faces)
    for j, dim in enumerate(config.split_dims):
        i = np.arange(config.num_cells[j] + 1)
        for offset in (0.0, 0.5):  # boundaries, then centres (where the sparse choice switches)
            values = config.region_low[j] + (i + offset) * config.region_size[j]
            values = values[(values >= low[dim]) & (values <= high[dim])]
            pts = rng.uniform(low, high, (len(values), d))
            pts[:, dim] = values
            parts.append(pts)
    return np.concatenate(parts).astype(np.float32)


def assert_sparse_matches_dense(params, config, x, rtol=1e-5):
    dense = np.asarray(dense_fn(params, config, x))
    sparse = np.asarray(sparse_fn(params, config, x))
    assert np.all(np.isfinite(dense))
    scale = np.abs(dense).max(axis=0)
    assert np.all(scale > 0.1), scale  # non-trivial outputs
    err = np.abs(sparse - dense).max(axis=0) / scale
    assert np.all(err <= rtol), err


# ---------------------------------------------------------------------------------------------
# Dense vs sparse


def test_sparse_matches_dense_default_config():
    config = IRBFNConfig()
    params = init_params(config, jax.random.key(0), weight_std=1.0)
    x = probe_points(config, 60, seed=1)
    assert_sparse_matches_dense(params, config, x)


def test_sparse_matches_dense_with_kappa0_split():
    config = small_config(**KAPPA0_SPLIT)
    assert config.num_regions == 6600 and config.num_neighbours == 16
    params = init_params(config, jax.random.key(1), weight_std=1.0)
    x = probe_points(config, 100, seed=2)
    assert_sparse_matches_dense(params, config, x)


@pytest.mark.parametrize("head,kernel", [("per_region", "gaussian"), ("shared", "inverse_quadratic"),
                                         ("shared", "gaussian")])
def test_sparse_matches_dense_head_and_kernel_options(head, kernel):
    config = small_config(head=head, kernel=kernel, output_mean=(0.5, -0.5, 4.0),
                          output_scale=(0.3, 0.3, 2.0))
    params = init_params(config, jax.random.key(2), weight_std=1.0)
    params["bias"] = params["bias"] + 0.25
    assert_sparse_matches_dense(params, config, probe_points(config, 100, seed=3))


def test_output_normalisation_is_undone():
    config = small_config(output_mean=(1.0, 2.0, 3.0), output_scale=(2.0, 4.0, 8.0))
    plain = dataclasses.replace(config, output_mean=None, output_scale=None)
    params = init_params(config, jax.random.key(3), weight_std=1.0)
    x = probe_points(config, 20, seed=4)
    expected = np.asarray(sparse_fn(params, plain, x)) * [2.0, 4.0, 8.0] + [1.0, 2.0, 3.0]
    np.testing.assert_allclose(sparse_fn(params, config, x), expected, rtol=1e-5, atol=1e-5)


def test_features_sparse_shapes_and_regions():
    config = small_config()
    params = init_params(config, jax.random.key(4))
    x = probe_points(config, 50, seed=5)
    feats = features_fn(params, config, x)
    n, p = x.shape[0], config.num_neighbours
    assert feats.regions.shape == (n, p) and feats.gamma.shape == (n, p)
    assert feats.phi.shape == (n, p, SMALL_K)
    regions = np.asarray(feats.regions)
    assert regions.min() >= 0 and regions.max() < config.num_regions
    assert all(len(set(row)) == p for row in regions)  # distinct neighbours
    # The gathered gammas are the dense indicator's entries for those regions.
    dense = np.asarray(indicator_fn(config, x))
    np.testing.assert_allclose(np.take_along_axis(dense, regions, axis=1), feats.gamma, rtol=1e-6)
    # The region containing each point is among them.
    cells = [np.floor((x[:, dim] - config.region_low[j]) / config.region_size[j]).astype(int)
             for j, dim in enumerate(config.split_dims)]
    containing = np.ravel_multi_index(cells, config.num_cells)
    assert np.all((regions == containing[:, None]).any(axis=1))


def test_batch_shapes_and_jit():
    config = small_config()
    params = init_params(config, jax.random.key(5), weight_std=1.0)
    x = probe_points(config, 6, seed=6)[:6]
    flat = np.asarray(sparse_fn(params, config, x))
    assert sparse_fn(params, config, x[0]).shape == (3,)
    np.testing.assert_array_equal(sparse_fn(params, config, x.reshape(2, 3, 4)), flat.reshape(2, 3, 3))
    eager = apply_sparse(params, config, x)  # jitted and not jitted agree
    np.testing.assert_allclose(eager, flat, rtol=1e-6, atol=1e-6)
    batched = jax.jit(jax.vmap(lambda xi: apply_sparse(params, config, xi)))(x)
    np.testing.assert_allclose(batched, flat, rtol=1e-6, atol=1e-6)
    with pytest.raises(ValueError, match="shape"):
        apply_sparse(params, config, x[:, :3])


# ---------------------------------------------------------------------------------------------
# Indicators


def test_indicators_sum_to_one_over_the_data_domain():
    config = IRBFNConfig()
    x = probe_points(config, 400, seed=7)
    edges = probe_points(config, 0, seed=8)
    edges[: len(edges) // 2, 0] = 1.0
    edges[len(edges) // 2:, 0] = 10.0
    edges[::2, 2] = np.float32(math.pi / 2)
    edges[1::2, 2] = np.float32(-math.pi / 2)
    x = np.concatenate([x, edges])
    total = np.asarray(indicator_fn(config, x)).sum(axis=1)
    assert np.abs(total - 1.0).max() < 1e-3
    sparse_total = np.asarray(features_fn(init_params(config, jax.random.key(0)), config, x).gamma).sum(1)
    np.testing.assert_allclose(sparse_total, total, rtol=1e-5)


def test_paper_layout_loses_half_the_indicator_at_the_data_edges():
    """Why the default grid extends one cell beyond the data: with region bounds = data bounds a
    point on a data face gets sum(gamma) = 0.5 and one on an edge 0.25 (DESIGN.md section 5)."""
    config = IRBFNConfig(**PAPER_GRID)
    x = np.array([
        [5.5, 0.3, 0.1, 0.0],  # inside
        [1.0, 0.3, 0.1, 0.0],  # x face
        [10.0, 0.3, 0.1, 0.0],  # x face
        [5.5, 0.3, math.pi / 2, 0.0],  # theta face
        [1.0, 0.3, math.pi / 2, 0.0],  # corner
        [10.0, -6.0, -math.pi / 2, 1.0],  # corner
    ], np.float32)
    total = np.asarray(indicator_fn(config, x)).sum(axis=1)
    np.testing.assert_allclose(total, [1.0, 0.5, 0.5, 0.5, 0.25, 0.25], atol=1e-3)
    np.testing.assert_allclose(np.asarray(indicator_fn(IRBFNConfig(), x)).sum(axis=1), 1.0, atol=1e-3)


def test_indicator_layout_is_row_major_over_split_dims():
    config = small_config()
    x = np.array([[3.5, 0.8 + 1e-3, 0.2, 0.0]], np.float32)  # cell (3, 5, 5)
    gamma = np.asarray(indicator(config, x))[0].reshape(config.num_cells)
    assert np.unravel_index(gamma.argmax(), config.num_cells) == (3, 5, 5)


# ---------------------------------------------------------------------------------------------
# Gradients


def test_input_jacobian_matches_finite_differences_float64():
    with jax.enable_x64(True):
        config = small_config()
        params = init_params(config, jax.random.key(6), weight_std=1.0, dtype=jnp.float64)
        x = np.random.default_rng(9).uniform(config.domain_low, config.domain_high, (12, 4))
        fn = jax.jit(lambda xi: apply_sparse(params, config, xi))
        jac = np.asarray(jax.jit(jax.vmap(jax.jacfwd(fn)))(jnp.asarray(x)))  # (n, O, D)
        assert jac.dtype == np.float64
        h = 1e-6
        eye = np.eye(4) * h
        fd = np.stack([(np.asarray(fn(x + eye[d])) - np.asarray(fn(x - eye[d]))) / (2 * h)
                       for d in range(4)], axis=-1)
        scale = np.abs(jac).max(axis=(0, 1))
        assert np.all(scale > 0)
        np.testing.assert_allclose(jac, fd, rtol=0, atol=1e-6 * scale.max())


def test_parameter_gradients_sparse_match_dense_float64():
    with jax.enable_x64(True):
        config = small_config()
        params = init_params(config, jax.random.key(7), weight_std=1.0, dtype=jnp.float64)
        x = jnp.asarray(probe_points(config, 40, seed=10), jnp.float64)
        loss = lambda apply: lambda p: jnp.sum(apply(p, config, x) ** 2)
        grad_sparse = jax.jit(jax.grad(loss(apply_sparse)))(params)
        grad_dense = jax.jit(jax.grad(loss(apply_dense)))(params)
        for gs, gd in zip(jax.tree.leaves(grad_sparse), jax.tree.leaves(grad_dense)):
            assert gs.dtype == jnp.float64 and np.all(np.isfinite(gs))
            np.testing.assert_allclose(gs, gd, rtol=0, atol=1e-5 * float(jnp.abs(gd).max()))
        assert float(jnp.abs(grad_sparse["centres"][0]).max()) > 0


# ---------------------------------------------------------------------------------------------
# Domain


def test_in_domain():
    config = IRBFNConfig()
    low, high = np.array(config.domain_low), np.array(config.domain_high)
    inside = probe_points(config, 50, seed=11)
    assert np.all(in_domain(config, inside))
    assert bool(in_domain(config, np.float32([1.0, -6.0, math.pi / 2, 1.0])))  # float32(pi/2)
    centre = (low + high) / 2
    for d in range(config.num_inputs):
        for value in (low[d] - 1e-4, high[d] + 1e-4, np.nan):
            point = centre.copy()
            point[d] = value
            assert not bool(in_domain(config, point.astype(np.float32))), (d, value)
    assert in_domain(config, inside.reshape(-1, 1, 4)).shape == (len(inside), 1)


# ---------------------------------------------------------------------------------------------
# Initialisation and parameter count


def test_default_param_count():
    config = IRBFNConfig()
    regions = math.prod(round((hi - lo) / s) for lo, hi, s in
                        zip(config.region_low, config.region_high, config.region_size))
    assert regions == config.num_regions == 1100
    d, k, o = 4, 100, 3
    expected = 2 * d * regions * k + regions * k * o + regions * o
    params = jax.eval_shape(lambda: init_params(config, jax.random.key(0)))
    assert param_count(params) == expected == 1_213_300
    shared = dataclasses.replace(config, head="shared")
    assert param_count(jax.eval_shape(lambda: init_params(shared, jax.random.key(0)))) == 880_303
    assert {name: a.shape for name, a in flatten_params(params).items()} == param_shapes(config)


def test_init_places_centres_on_region_data():
    config = small_config()
    rng = np.random.default_rng(12)
    # Dense data in a few cells, none elsewhere.
    inputs = rng.uniform([3.0, 0.0, 0.0, -1.0], [5.0, 1.6, math.pi / 4, 1.0], (2000, 4)).astype(np.float32)
    params = init_params(config, jax.random.key(8), inputs=inputs)
    centres = np.stack([np.asarray(c) for c in params["centres"]], axis=-1)  # (R, K, D) normalised
    raw = centres * np.array(config.input_scale) + np.array(config.input_mean)
    # Cells (3, 5, 5): x [3, 4), y [0, 1.6), theta [0, pi/8); (4, 5, 6): x [4, 5), theta [pi/8, pi/4).
    for r in np.ravel_multi_index(np.transpose([(3, 5, 5), (4, 5, 6)]), config.num_cells):
        members = set(map(tuple, np.round(raw[r], 4)))
        assert members <= set(map(tuple, np.round(inputs.astype(np.float64), 4)))
        assert len(members) == SMALL_K
    # Every centre lies in its region's box (split dims) and in the domain (the others).
    cells = np.stack(np.unravel_index(np.arange(config.num_regions), config.num_cells), -1)
    for j, dim in enumerate(config.split_dims):
        lo = config.region_low[j] + cells[:, j] * config.region_size[j]
        assert np.all(raw[..., dim] >= lo[:, None] - 1e-5)
        assert np.all(raw[..., dim] <= lo[:, None] + config.region_size[j] + 1e-5)
    assert np.all((raw[..., 3] >= -1 - 1e-6) & (raw[..., 3] <= 1 + 1e-6))
    widths = [float(np.exp(np.asarray(w)[0, 0])) for w in params["log_widths"]]
    np.testing.assert_allclose(widths, [1.0 / 4.5, 1.6 / 6.0, (math.pi / 8) / (math.pi / 2), 1.0], rtol=1e-5)
    assert not np.any(np.asarray(params["weights"])) and not np.any(np.asarray(params["bias"]))
    scaled = init_params(config, jax.random.key(8), inputs=inputs, width_factor=(4, 4, 4, 2))
    for d, factor in enumerate((4, 4, 4, 2)):
        np.testing.assert_allclose(np.exp(np.asarray(scaled["log_widths"][d])),
                                   factor * np.exp(np.asarray(params["log_widths"][d])), rtol=1e-5)
        np.testing.assert_array_equal(scaled["centres"][d], params["centres"][d])


@pytest.mark.parametrize("width_factor", [(1, 1, 1), (1, 1, 0, 1), (1, math.nan, 1, 1)])
def test_init_rejects_bad_width_factors(width_factor):
    with pytest.raises(ValueError, match="width_factor"):
        init_params(small_config(), jax.random.key(0), width_factor=width_factor)


# ---------------------------------------------------------------------------------------------
# Config


def test_config_round_trips_through_json():
    config = small_config(**KAPPA0_SPLIT, head="shared", output_mean=(0.1, 0.2, 5.0))
    again = IRBFNConfig.from_dict(json.loads(json.dumps(config.to_dict())))
    assert again == config and hash(again) == hash(config)
    assert config.input_mean == (5.5, 0.0, 0.0, 0.0) and config.input_scale == (4.5, 6.0, math.pi / 2, 1.0)


@pytest.mark.parametrize("key,value", [
    ("zeta", [15.0, 15.0]),  # wrong length
    ("zeta", [15.0, -1.0, 100.0]),  # not positive
    ("zeta", "15"),  # wrong type
    ("region_size", [1.0, 1.5, math.pi / 8]),  # 16 / 1.5 is not a whole number of cells
    ("region_low", [2.0, -8.0, -2.0]),  # grid does not cover the domain
    ("centres_per_region", True),  # a bool is not an integer
    ("centres_per_region", 0),
    ("kernel", "cubic"),
    ("head", "mixed"),
    ("split_dims", [0, 1, 4]),
    ("input_scale", [1.0, 1.0, 1.0, 0.0]),
    ("domain_high", [10.0, 6.0, math.pi / 2, None]),
])
def test_from_dict_rejects_bad_values_naming_the_key(key, value):
    data = IRBFNConfig().to_dict()
    data[key] = value
    with pytest.raises(ModelFileError, match=key):
        IRBFNConfig.from_dict(data)


def test_from_dict_rejects_missing_and_unknown_keys():
    data = IRBFNConfig().to_dict()
    del data["zeta"]
    with pytest.raises(ModelFileError, match="zeta"):
        IRBFNConfig.from_dict(data)
    with pytest.raises(ModelFileError, match="colour"):
        IRBFNConfig.from_dict({**IRBFNConfig().to_dict(), "colour": 1})
    with pytest.raises(ModelFileError):
        IRBFNConfig.from_dict([1, 2])


# ---------------------------------------------------------------------------------------------
# NNX wrapper


def test_nnx_wrapper_matches_pure_functions():
    config = small_config()
    model = IRBFN(config, rngs=nnx.Rngs(0), weight_std=1.0)
    params = model.params()
    x = probe_points(config, 30, seed=13)
    np.testing.assert_allclose(model(x), sparse_fn(params, config, x), rtol=1e-6, atol=1e-6)
    np.testing.assert_allclose(model.dense(x), dense_fn(params, config, x), rtol=1e-6, atol=1e-6)
    expected = init_params(config, nnx.Rngs(0).params(), weight_std=1.0)
    for a, b in zip(jax.tree.leaves(params), jax.tree.leaves(expected)):
        np.testing.assert_array_equal(a, b)
    state = nnx.state(model, nnx.Param)
    assert sum(a.size for a in jax.tree.leaves(state)) == param_count(params)
    graphdef, state = nnx.split(model)
    np.testing.assert_array_equal(nnx.merge(graphdef, state)(x), model(x))
    np.testing.assert_allclose(nnx.jit(lambda m, v: m(v))(model, x), model(x), rtol=1e-6, atol=1e-6)
    again = IRBFN.from_params(config, params)
    for a, b in zip(jax.tree.leaves(again.params()), jax.tree.leaves(params)):
        np.testing.assert_array_equal(a, b)
    with pytest.raises(ValueError):
        IRBFN(config)
