"""Shared test helpers: goal sets and an independent reference integrator (numpy/scipy only)."""

from __future__ import annotations

import numpy as np
from scipy.integrate import quad

# The paper's domain (DESIGN.md section 1).
DOMAIN_LOW = np.array([1.0, -6.0, -np.pi / 2, -1.0])
DOMAIN_HIGH = np.array([10.0, 6.0, np.pi / 2, 1.0])


def random_goals(n: int, seed: int, *, kappa0: bool = True) -> np.ndarray:
    """`(n, 5)` uniform goals over the paper's domain; kappa_f = 0."""
    rng = np.random.default_rng(seed)
    goals = np.zeros((n, 5))
    goals[:, :4] = rng.uniform(DOMAIN_LOW, DOMAIN_HIGH, size=(n, 4))
    if not kappa0:
        goals[:, 3] = 0.0
    return goals


def coeffs(params: np.ndarray) -> np.ndarray:
    """The paper's polynomial form (a, b, c, d) of kappa(s), written independently of trajgen."""
    k0, k1, k2, k3, sf = params
    return np.array([
        k0,
        -(11 * k0 - 18 * k1 + 9 * k2 - 2 * k3) / (2 * sf),
        9 * (2 * k0 - 5 * k1 + 4 * k2 - k3) / (2 * sf**2),
        -9 * (k0 - 3 * k1 + 3 * k2 - k3) / (2 * sf**3),
    ])


def reference_heading(params: np.ndarray, s: np.ndarray | float) -> np.ndarray:
    a, b, c, d = coeffs(params)
    return a * s + b * s**2 / 2 + c * s**3 / 3 + d * s**4 / 4


def reference_endpoint(params: np.ndarray) -> np.ndarray:
    """(x, y, theta) at sf by adaptive quadrature (scipy.quad, 1e-12 absolute)."""
    sf = params[4]
    x = quad(lambda s: np.cos(reference_heading(params, s)), 0, sf, epsabs=1e-12, epsrel=1e-12,
             limit=400)[0]
    y = quad(lambda s: np.sin(reference_heading(params, s)), 0, sf, epsabs=1e-12, epsrel=1e-12,
             limit=400)[0]
    return np.array([x, y, reference_heading(params, sf)])


def reference_endpoint_batch(params: np.ndarray, nodes: int = 2048) -> np.ndarray:
    """`(n, 5)` -> `(n, 3)` by composite Simpson with many intervals (vectorised, independent)."""
    sf = params[:, 4:5]
    u = np.linspace(0.0, 1.0, nodes + 1)[None, :]
    a, b, c, d = coeffs(params.T)
    s = u * sf
    theta = a[:, None] * s + b[:, None] * s**2 / 2 + c[:, None] * s**3 / 3 + d[:, None] * s**4 / 4
    w = np.ones(nodes + 1)
    w[1:-1:2], w[2:-1:2] = 4, 2
    w = w / (3 * nodes)
    x = sf[:, 0] * (np.cos(theta) @ w)
    y = sf[:, 0] * (np.sin(theta) @ w)
    return np.column_stack([x, y, theta[:, -1]])
