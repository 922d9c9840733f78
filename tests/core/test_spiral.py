"""Cubic-spiral geometry against independent references (scipy quadrature, the paper's polynomial)."""

from __future__ import annotations

import jax
import jax.numpy as jnp
import numpy as np
import pytest

from tests.helpers import coeffs, reference_endpoint, reference_heading
from trajgen.core import spiral
from trajgen.limits import DEFAULT_VEHICLE, VehicleProfile


def random_params(n: int, seed: int, *, max_length: float = 20.0) -> np.ndarray:
    """`(n, 5)` spirals with arc length in [0.5, max_length] and total turning of a few radians."""
    rng = np.random.default_rng(seed)
    sf = rng.uniform(0.5, max_length, n)
    knots = rng.uniform(-2.0, 2.0, (n, 4)) * np.minimum(1.0, 6.0 / sf)[:, None]
    return np.column_stack([knots, sf])


@pytest.fixture(autouse=True)
def _x64():
    with jax.enable_x64(True):
        yield


def test_knots_coefficients_round_trip():
    for p in random_params(50, 0):
        c = spiral.knots_to_coeffs(jnp.asarray(p))
        np.testing.assert_allclose(c, coeffs(p), rtol=1e-12, atol=1e-12)
        back = spiral.coeffs_to_knots(c, jnp.asarray(p[4]))
        np.testing.assert_allclose(back, p, rtol=1e-11, atol=1e-11)


def test_curvature_at_knots_and_heading_is_its_integral():
    for p in random_params(20, 1):
        pj = jnp.asarray(p)
        s_knots = p[4] * np.array([0, 1, 2, 3]) / 3
        np.testing.assert_allclose(spiral.curvature(pj, jnp.asarray(s_knots)), p[:4], atol=1e-12)
        s = np.linspace(0, p[4], 17)
        np.testing.assert_allclose(spiral.heading(pj, jnp.asarray(s)), reference_heading(p, s),
                                   rtol=1e-11, atol=1e-11)
        dtheta = jax.vmap(jax.grad(lambda si: spiral.heading(pj, si[None])[0]))(jnp.asarray(s))
        np.testing.assert_allclose(dtheta, spiral.curvature(pj, jnp.asarray(s)), atol=1e-10)


def test_final_heading_closed_form():
    for p in random_params(50, 2):
        pj = jnp.asarray(p)
        expected = p[4] * (p[0] + 3 * p[1] + 3 * p[2] + p[3]) / 8
        assert float(spiral.final_heading(pj)) == pytest.approx(expected, abs=1e-12)
        assert float(spiral.heading(pj, pj[4:5])[0]) == pytest.approx(expected, abs=1e-11)
        assert float(spiral.endpoint(pj)[2]) == pytest.approx(expected, abs=1e-12)


def test_endpoint_quadrature_against_adaptive_reference():
    worst = 0.0
    for p in random_params(120, 3, max_length=20.0):
        err = np.abs(np.asarray(spiral.endpoint(jnp.asarray(p))) - reference_endpoint(p))
        worst = max(worst, err.max())
    assert worst < 1e-6, worst  # the requirement
    assert worst < 1e-8, worst  # what the chosen quadrature actually achieves (margin)


@pytest.mark.parametrize("num_samples", [2, 3, 10, 100, 1000])
def test_sampled_states_are_consistent(num_samples):
    for p in random_params(5, 4):
        pj = jnp.asarray(p)
        states = np.asarray(spiral.sample_states(pj, num_samples))
        assert states.shape == (num_samples, 5)
        np.testing.assert_allclose(states[:, 0], np.linspace(0, p[4], num_samples), atol=1e-12)
        np.testing.assert_allclose(states[0, 1:4], 0.0, atol=1e-15)
        np.testing.assert_allclose(states[:, 3], reference_heading(p, states[:, 0]), atol=1e-10)
        np.testing.assert_allclose(states[:, 4], spiral.curvature(pj, jnp.asarray(states[:, 0])),
                                   atol=1e-12)
        # the requirement is 1e-6 m for arc lengths up to 20 m
        np.testing.assert_allclose(states[-1, 1:4], reference_endpoint(p), atol=1e-6)
        np.testing.assert_allclose(states[-1, 1:4], spiral.endpoint(pj), atol=1e-6)
        mid = states[:, 0]
        np.testing.assert_allclose(states[:, 1:3], spiral.position(pj, jnp.asarray(mid)), atol=1e-6)


def test_sample_states_rejects_fewer_than_two():
    with pytest.raises(ValueError, match="at least 2"):
        spiral.sample_states(jnp.asarray(random_params(1, 0)[0]), 1)


def test_max_abs_curvature_matches_dense_sampling():
    rng = np.random.default_rng(5)
    params = random_params(200, 5)
    # include degenerate shapes: constant, linear and quadratic curvature
    params[:3, :4] = [[0.3] * 4, [0.0, 0.1, 0.2, 0.3], [0.0, 0.5, 0.5, 0.0]]
    params[:, 4] = rng.uniform(0.5, 20, len(params))
    for p in params:
        s = np.linspace(0, p[4], 20001)
        sampled = np.abs(np.polynomial.polynomial.polyval(s, coeffs(p))).max()
        exact = float(spiral.max_abs_curvature(jnp.asarray(p)))
        assert sampled - 1e-12 <= exact <= sampled + 1e-6, (p, exact, sampled)


def test_feasibility_against_vehicle_limit():
    limit = DEFAULT_VEHICLE.max_curvature
    assert limit == pytest.approx(1.349, abs=1e-3)
    straight = jnp.asarray([0.0, 0.0, 0.0, 0.0, 5.0])
    just_in = jnp.asarray([0.0, 0.99 * limit, 0.0, 0.0, 5.0])
    peak_out = jnp.asarray([0.0, limit, limit, 0.0, 5.0])  # cubic peaks above the knots between them
    assert bool(spiral.is_feasible(straight))
    assert float(spiral.max_abs_curvature(peak_out)) > limit
    assert not bool(spiral.is_feasible(peak_out))
    assert bool(spiral.is_feasible(just_in)) == (float(spiral.max_abs_curvature(just_in)) <= limit)
    assert not bool(spiral.is_feasible(jnp.asarray([0.0, 0.0, 0.0, 0.0, -1.0])))  # sf <= 0
    assert not bool(spiral.is_feasible(jnp.asarray([0.0, jnp.nan, 0.0, 0.0, 5.0])))
    wide = VehicleProfile(wheelbase_m=0.33, max_steering_angle_rad=1.2)
    assert bool(spiral.is_feasible(peak_out, wide))


def test_jit_vmap_and_derivatives():
    params = jnp.asarray(random_params(16, 6))
    batched = jax.jit(jax.vmap(spiral.endpoint))(params)
    looped = jnp.stack([spiral.endpoint(p) for p in params])
    np.testing.assert_allclose(batched, looped, atol=1e-13)
    # forward-mode Jacobian of the endpoint against central finite differences
    for p in params[:6]:
        jac = jax.jacfwd(spiral.endpoint)(p)
        h = 1e-6
        fd = np.stack([(spiral.endpoint(p + h * e) - spiral.endpoint(p - h * e)) / (2 * h)
                       for e in np.eye(5)], axis=1)
        np.testing.assert_allclose(jac, fd, rtol=1e-6, atol=1e-7)
    states_jac = jax.jacfwd(lambda p: spiral.sample_states(p, 7))(params[0])
    assert states_jac.shape == (7, 5, 5) and np.all(np.isfinite(states_jac))


def test_float32_keeps_dtype_and_agrees_with_float64():
    p64 = random_params(10, 7, max_length=15.0)
    for p in p64:
        s32 = spiral.sample_states(jnp.asarray(p, jnp.float32), 50)
        s64 = spiral.sample_states(jnp.asarray(p), 50)
        assert s32.dtype == jnp.float32
        np.testing.assert_allclose(s32, s64, atol=2e-4)


def test_analytic_endpoint_jacobian_equals_forward_mode():
    for p in jnp.asarray(random_params(20, 8)):
        for panels in (spiral.ENDPOINT_PANELS, 12):
            pose, jac = spiral.endpoint_and_jacobian(p, panels=panels)
            np.testing.assert_allclose(pose, spiral.endpoint(p, panels=panels), atol=1e-13)
            np.testing.assert_allclose(jac, jax.jacfwd(lambda q: spiral.endpoint(q, panels=panels))(p),
                                       rtol=1e-10, atol=1e-11)


def test_unresolved_spirals_are_detected():
    gentle = jnp.asarray([0.1, 0.2, -0.1, 0.0, 10.0])
    curling = jnp.asarray([0.0, 27.0, -27.0, 0.0, 9.0])  # heading swings by hundreds of radians
    assert bool(spiral.is_resolved(gentle))
    assert not bool(spiral.is_resolved(curling, panels=12))
    # where the working quadrature does resolve a spiral it agrees with a much finer one
    np.testing.assert_allclose(spiral.endpoint(gentle), spiral.endpoint(gentle, panels=64), atol=1e-12)
