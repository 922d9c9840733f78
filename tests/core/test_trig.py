"""trajgen.core.trig.sincos against numpy's sin/cos, its derivatives, and non-finite input."""

import jax
import jax.numpy as jnp
import numpy as np
import pytest

from trajgen.core.trig import sincos

RANGES = {np.float64: 1e5, np.float32: 1e3}


@pytest.mark.parametrize("dtype", [np.float64, np.float32])
def test_matches_numpy_within_a_few_ulp(dtype):
    rng = np.random.default_rng(7)
    limit = RANGES[dtype]
    theta = np.concatenate([
        rng.uniform(-limit, limit, 200_000),
        rng.uniform(-10.0, 10.0, 200_000),
        np.arange(-64, 65) * (np.pi / 4),  # quadrant edges
        [0.0, -0.0, 1e-30, -1e-30],
    ]).astype(dtype)
    with jax.enable_x64(dtype == np.float64):
        s, c = jax.jit(sincos)(jnp.asarray(theta))
        assert s.dtype == c.dtype == dtype
    exact = theta.astype(np.float64)
    eps = np.finfo(dtype).eps
    assert np.abs(np.asarray(s, np.float64) - np.sin(exact)).max() <= 4 * eps
    assert np.abs(np.asarray(c, np.float64) - np.cos(exact)).max() <= 4 * eps


def test_non_finite_gives_nan_and_huge_stays_bounded():
    theta = jnp.asarray([np.nan, np.inf, -np.inf, 1e30, -3e38], jnp.float32)
    s, c = sincos(theta)
    assert np.isnan(np.asarray(s[:3])).all() and np.isnan(np.asarray(c[:3])).all()
    assert (np.abs(np.asarray(s[3:])) <= 1.01).all() and (np.abs(np.asarray(c[3:])) <= 1.01).all()


def test_derivatives_are_cos_and_minus_sin():
    with jax.enable_x64(True):
        theta = jnp.linspace(-20.0, 20.0, 101, dtype=jnp.float64)
        d_sin = jax.vmap(jax.grad(lambda t: sincos(t)[0]))(theta)
        d_cos = jax.vmap(jax.grad(lambda t: sincos(t)[1]))(theta)
        dd_sin = jax.vmap(jax.grad(jax.grad(lambda t: sincos(t)[0])))(theta)
        np.testing.assert_allclose(d_sin, np.cos(theta), atol=1e-14)
        np.testing.assert_allclose(d_cos, -np.sin(theta), atol=1e-14)
        np.testing.assert_allclose(dd_sin, -np.sin(theta), atol=1e-14)
        fwd = jax.jacfwd(lambda t: jnp.stack(sincos(t)))(theta[3])
        np.testing.assert_allclose(fwd, [np.cos(theta[3]), -np.sin(theta[3])], atol=1e-14)
