"""Cubic-spiral geometry: curvature, heading, position and sampled states of one trajectory.

A trajectory is `params = (kappa0, kappa1, kappa2, kappa3, arc_length)`: the curvature at arc length
0, sf/3, 2sf/3 and sf, and the arc length sf. It starts at the origin with heading 0 (vehicle frame,
x forward, y left, theta counter-clockwise).

Everything here is written for ONE trajectory (`params: (5,)`) as a pure JAX function; use `jax.vmap`
for batches. The functions are jittable, differentiable and keep the dtype of `params` (float32 on
the serving path, float64 for the exact solver).

Internally the curvature is the cubic through the four knots written in the normalised arc length
u = s / sf in [0, 1] (a Lagrange basis), so nothing is divided by sf^3; the heading is its exact
integral, theta(u) = sf * sum_j k_j H_j(u). Positions are Gauss-Legendre quadratures of cos/sin of
that heading, with sin and cos from `trig.sincos`.
"""

from __future__ import annotations

import functools
import math
from typing import Any

import jax
import jax.numpy as jnp
import numpy as np
from numpy.polynomial import polynomial as npoly

from trajgen.core.trig import sincos
from trajgen.limits import DEFAULT_VEHICLE, VehicleProfile

Array = jax.Array

# Knots of the curvature cubic in u = s / sf.
_KNOT_U = np.array([0.0, 1.0 / 3.0, 2.0 / 3.0, 1.0])


def _lagrange_basis() -> np.ndarray:
    """(4, 4) monomial coefficients (powers u^0..u^3) of the Lagrange basis on the knots."""
    rows = []
    for j, uj in enumerate(_KNOT_U):
        others = np.delete(_KNOT_U, j)
        coeffs = npoly.polyfromroots(others) / np.prod(uj - others)
        rows.append(coeffs)
    return np.array(rows)


# kappa(u) = k @ CURVATURE_BASIS @ [1, u, u^2, u^3].
CURVATURE_BASIS = _lagrange_basis()
# theta(u) = sf * k @ HEADING_BASIS @ [1, u, ..., u^4]  (exact integral of the curvature over s).
HEADING_BASIS = np.array([npoly.polyint(row) for row in CURVATURE_BASIS])

# Endpoint quadrature: composite Gauss-Legendre, `panels` panels of GAUSS_ORDER nodes on [0, 1].
# Measured against an adaptive reference (tests/core/test_spiral.py) in float64 with 4 panels:
# < 5e-9 m for arc lengths up to 20 m turning up to 12 rad in total (3 panels: 5e-7 m, 2: 1e-4 m).
GAUSS_ORDER = 8
ENDPOINT_PANELS = 6
# 8-point Gauss-Legendre integrates cos(phase) with a phase change of 4 rad over a panel to 1e-13
# (6 rad: 1e-10, 8 rad: 1e-8). A spiral is resolved by a quadrature when max |kappa| * sf / panels
# stays below this, which bounds the heading change per panel; beyond it the quadrature can alias
# and a solver could "converge" on a wildly curling spiral that does not reach the goal.
MAX_TURN_PER_PANEL = 4.0
# Sampled states integrate each gap between consecutive samples with at least this many nodes, and
# with at least ENDPOINT_PANELS * GAUSS_ORDER nodes in total, so few samples stay as accurate as many.
# Two-point Gauss-Legendre per gap is exact for cubics; measured against an adaptive reference it
# stays below 5e-7 m even for 20 m spirals turning 12 rad with 100 samples (3 points: 1e-10 m, at
# 1.5x the cost of the serving path's dominant term).
MIN_NODES_PER_GAP = 2


def _gauss_legendre_unit(order: int) -> tuple[np.ndarray, np.ndarray]:
    """Nodes and weights of `order`-point Gauss-Legendre on [0, 1]."""
    nodes, weights = np.polynomial.legendre.leggauss(order)
    return (nodes + 1.0) / 2.0, weights / 2.0


def _composite_nodes(edges: np.ndarray, order: int) -> tuple[np.ndarray, np.ndarray]:
    """Gauss-Legendre nodes and weights on each interval [edges[i], edges[i+1]].

    Returns:
      nodes, weights: `(len(edges) - 1, order)`.
    """
    t, w = _gauss_legendre_unit(order)
    widths = np.diff(edges)[:, None]
    return edges[:-1, None] + widths * t[None, :], widths * w[None, :]


@functools.cache
def _endpoint_nodes(panels: int) -> tuple[np.ndarray, np.ndarray]:
    """`(panels * GAUSS_ORDER,)` nodes and weights of the composite rule on [0, 1]."""
    nodes, weights = _composite_nodes(np.linspace(0.0, 1.0, panels + 1), GAUSS_ORDER)
    return nodes.ravel(), weights.ravel()


def _powers(u: Array, degree: int) -> Array:
    """`u: (...)` -> `(..., degree + 1)` of u^0 .. u^degree.

    Built by repeated products, not `u ** arange`, whose derivative is NaN at u = 0 (0 * 0^-1).
    """
    cols = [jnp.ones_like(u)]
    for _ in range(degree):
        cols.append(cols[-1] * u)
    return jnp.stack(cols, axis=-1)


def _knots(params: Array) -> Array:
    return params[:4]


def _arc_length(params: Array) -> Array:
    return params[4]


def knots_to_coeffs(params: Array) -> Array:
    """Polynomial coefficients of kappa(s) = a + b s + c s^2 + d s^3.

    Args:
      params: `(5,)` = (kappa0, kappa1, kappa2, kappa3, arc_length), arc_length > 0.
    Returns:
      `(4,)` = (a, b, c, d), in 1/m, 1/m^2, 1/m^3, 1/m^4.
    """
    k0, k1, k2, k3, sf = params
    a = k0
    b = -(11 * k0 - 18 * k1 + 9 * k2 - 2 * k3) / (2 * sf)
    c = 9 * (2 * k0 - 5 * k1 + 4 * k2 - k3) / (2 * sf**2)
    d = -9 * (k0 - 3 * k1 + 3 * k2 - k3) / (2 * sf**3)
    return jnp.stack([a, b, c, d])


def coeffs_to_knots(coeffs: Array, arc_length: Array) -> Array:
    """Inverse of `knots_to_coeffs`: the curvature at s = 0, sf/3, 2sf/3, sf.

    Args:
      coeffs: `(4,)` = (a, b, c, d).
      arc_length: `()` sf in metres.
    Returns:
      `(5,)` params.
    """
    s = arc_length * jnp.asarray(_KNOT_U, dtype=coeffs.dtype)
    knots = jnp.polyval(coeffs[::-1], s)
    return jnp.concatenate([knots, arc_length[None]])


def curvature(params: Array, s: Array) -> Array:
    """Exact curvature kappa(s).

    Args:
      params: `(5,)`.
      s: `(m,)` arc lengths in metres (any values; the cubic is evaluated as is).
    Returns:
      `(m,)` curvature in 1/m.
    """
    u = s / _arc_length(params)
    alpha = _knots(params) @ jnp.asarray(CURVATURE_BASIS, dtype=params.dtype)
    return _powers(u, 3) @ alpha


def heading(params: Array, s: Array) -> Array:
    """Exact heading theta(s) = integral of the curvature from 0 to s.

    Args:
      params: `(5,)`.
      s: `(m,)` arc lengths in metres.
    Returns:
      `(m,)` heading in radians.
    """
    return _heading_at_u(params, s / _arc_length(params))


def _heading_at_u(params: Array, u: Array) -> Array:
    beta = _knots(params) @ jnp.asarray(HEADING_BASIS, dtype=params.dtype)
    return _arc_length(params) * (_powers(u, 4) @ beta)


def final_heading(params: Array) -> Array:
    """Closed form theta(sf) = sf (k0 + 3 k1 + 3 k2 + k3) / 8 (Simpson's 3/8 rule is exact here)."""
    k0, k1, k2, k3, sf = params
    return sf * (k0 + 3 * k1 + 3 * k2 + k3) / 8


def endpoint(params: Array, *, panels: int = ENDPOINT_PANELS) -> Array:
    """The pose at s = sf.

    Args:
      params: `(5,)`.
      panels: static number of 8-point Gauss-Legendre panels for x and y.
    Returns:
      `(3,)` = (x, y, theta) in metres and radians; theta is exact, x and y by quadrature.
    """
    _, w_nodes = _endpoint_nodes(panels)
    w = jnp.asarray(w_nodes, dtype=params.dtype)
    sf = _arc_length(params)
    theta = sf * (_knots(params) @ jnp.asarray(_heading_basis_at(panels), dtype=params.dtype))
    sin, cos = sincos(theta)
    return jnp.stack([sf * (w @ cos), sf * (w @ sin), final_heading(params)])


def endpoint_and_jacobian(params: Array, *, panels: int = ENDPOINT_PANELS) -> tuple[Array, Array]:
    """The endpoint and its exact Jacobian with respect to params, from one set of cos/sin values.

    With theta_i = sf * sum_j k_j H_j(u_i) at the quadrature nodes:
    dx/dk_j = -sf^2 sum w_i H_j(u_i) sin theta_i, dy/dk_j = sf^2 sum w_i H_j(u_i) cos theta_i,
    dx/dsf = sum w_i (cos theta_i - theta_i sin theta_i), dy/dsf = sum w_i (sin + theta cos),
    and theta_f = sf (k0 + 3 k1 + 3 k2 + k3) / 8. `jax.jacfwd(endpoint)` gives the same (tested),
    at about twice the cost.

    Args:
      params: `(5,)`.
      panels: static number of quadrature panels.
    Returns:
      endpoint `(3,)` and jacobian `(3, 5)` (rows x, y, theta; columns k0, k1, k2, k3, sf).
    """
    dtype = params.dtype
    u_nodes, w_nodes = _endpoint_nodes(panels)
    heading_basis = jnp.asarray(_heading_basis_at(panels), dtype=dtype)  # (4, nodes)
    w = jnp.asarray(w_nodes, dtype=dtype)
    knots, sf = _knots(params), _arc_length(params)
    per_metre = knots @ heading_basis  # theta / sf at the nodes
    theta = sf * per_metre
    sin, cos = sincos(theta)
    cos_w, sin_w = w * cos, w * sin
    x, y = sf * cos_w.sum(), sf * sin_w.sum()
    simpson = jnp.asarray([1.0, 3.0, 3.0, 1.0], dtype=dtype) / 8
    theta_f = sf * (knots @ simpson)
    d_x = jnp.concatenate([-sf**2 * (heading_basis @ sin_w), (cos_w - theta * sin_w).sum()[None]])
    d_y = jnp.concatenate([sf**2 * (heading_basis @ cos_w), (sin_w + theta * cos_w).sum()[None]])
    d_theta = jnp.concatenate([sf * simpson, (knots @ simpson)[None]])
    return jnp.stack([x, y, theta_f]), jnp.stack([d_x, d_y, d_theta])


@functools.cache
def _heading_basis_at(panels: int) -> np.ndarray:
    """`(4, nodes)` H_j(u_i): theta(u_i) = sf * k @ this, at the endpoint quadrature nodes."""
    u, _ = _endpoint_nodes(panels)
    return HEADING_BASIS @ (u[None, :] ** np.arange(5)[:, None])


def position(params: Array, s: Array) -> Array:
    """Position (x, y) at arbitrary arc lengths, each by its own composite quadrature from 0.

    Args:
      params: `(5,)`.
      s: `(m,)` arc lengths in metres.
    Returns:
      `(m, 2)` positions in metres.
    """
    sf = _arc_length(params)
    u_end = s / sf
    u_np, w_np = _endpoint_nodes(ENDPOINT_PANELS)
    u_nodes = jnp.asarray(u_np, dtype=params.dtype)
    w = jnp.asarray(w_np, dtype=params.dtype)
    theta = _heading_at_u(params, u_end[:, None] * u_nodes[None, :])  # (m, nodes)
    scale = (sf * u_end)[:, None]
    sin, cos = sincos(theta)
    return jnp.stack([(cos * w).sum(-1), (sin * w).sum(-1)], -1) * scale


def gap_nodes(num_samples: int) -> tuple[np.ndarray, np.ndarray, int]:
    """Quadrature nodes per gap between `num_samples` equally spaced samples on [0, 1].

    Returns:
      nodes, weights `(num_samples - 1, per_gap)` (u in [0, 1] and weights summing to 1), per_gap.
    """
    gaps = num_samples - 1
    per_gap = max(MIN_NODES_PER_GAP, math.ceil(ENDPOINT_PANELS * GAUSS_ORDER / gaps))
    nodes, weights = _composite_nodes(np.linspace(0.0, 1.0, num_samples), per_gap)
    return nodes, weights, per_gap


def sample_states(params: Array, num_samples: int) -> Array:
    """`num_samples` states equally spaced in arc length from 0 to sf inclusive.

    Positions accumulate exact-order Gauss-Legendre integrals over each gap, so the last state
    agrees with `endpoint(params)` to quadrature accuracy.

    Args:
      params: `(5,)`.
      num_samples: static int >= 2.
    Returns:
      `(num_samples, 5)` rows (s, x, y, theta, kappa).
    """
    if num_samples < 2:
        raise ValueError(f"num_samples must be at least 2, got {num_samples}")
    dtype = params.dtype
    sf = _arc_length(params)
    u_samples = jnp.linspace(0.0, 1.0, num_samples, dtype=dtype)
    nodes, weights, _ = gap_nodes(num_samples)
    theta_nodes = _heading_at_u(params, jnp.asarray(nodes, dtype=dtype))  # (gaps, per_gap)
    w = jnp.asarray(weights, dtype=dtype)
    sin, cos = sincos(theta_nodes)
    dx = sf * (w * cos).sum(-1)
    dy = sf * (w * sin).sum(-1)
    zero = jnp.zeros((1,), dtype)
    x = jnp.concatenate([zero, jnp.cumsum(dx)])
    y = jnp.concatenate([zero, jnp.cumsum(dy)])
    theta = _heading_at_u(params, u_samples)
    alpha = _knots(params) @ jnp.asarray(CURVATURE_BASIS, dtype=dtype)
    kappa = _powers(u_samples, 3) @ alpha
    return jnp.stack([sf * u_samples, x, y, theta, kappa], axis=-1)


def _safe_div(num: Array, den: Array) -> tuple[Array, Array]:
    """num / den where |den| is not tiny, with a gradient-safe denominator; returns (value, ok)."""
    ok = jnp.abs(den) > 1e-12
    return num / jnp.where(ok, den, 1.0), ok


def max_abs_curvature(params: Array) -> Array:
    """Exact max |kappa(s)| over s in [0, sf]: the larger of the ends and interior extrema.

    Args:
      params: `(5,)`.
    Returns:
      `()` in 1/m.
    """
    # Written as scalar products and Horner's rule, not matrix products: vmapped, those become
    # XLA:CPU batched dots of (4, 4) and (5, 4) matrices, slower than the whole rest of the check.
    alpha = [sum(params[i] * float(CURVATURE_BASIS[i, j]) for i in range(4)) for j in range(4)]
    # kappa'(u) = alpha1 + 2 alpha2 u + 3 alpha3 u^2; its real roots in [0, 1] are the candidates.
    qa, qb, qc = 3 * alpha[3], 2 * alpha[2], alpha[1]
    disc = qb**2 - 4 * qa * qc
    has_real = disc >= 0
    root = jnp.sqrt(jnp.where(has_real, disc, 0.0))
    # Numerically stable quadratic roots: q = -(b + sign(b) sqrt(disc)) / 2, u = q / a and c / q.
    q = -0.5 * (qb + jnp.where(qb >= 0, root, -root))
    u1, ok1 = _safe_div(q, qa)
    u2, ok2 = _safe_div(qc, q)
    u_lin, ok_lin = _safe_div(-qc, qb)  # kappa' linear when alpha3 == 0
    quadratic = jnp.abs(qa) > 1e-12
    cands = jnp.stack([
        jnp.where(quadratic & has_real & ok1, u1, 0.0),
        jnp.where(quadratic & has_real & ok2, u2, 0.0),
        jnp.where(~quadratic & ok_lin, u_lin, 0.0),
        jnp.zeros_like(qa),
        jnp.ones_like(qa),
    ])
    cands = jnp.clip(cands, 0.0, 1.0)
    return jnp.max(jnp.abs(alpha[0] + cands * (alpha[1] + cands * (alpha[2] + cands * alpha[3]))))


def is_resolved(params: Array, *, panels: int = ENDPOINT_PANELS) -> Array:
    """Whether a `panels`-panel endpoint quadrature resolves this spiral (see MAX_TURN_PER_PANEL).

    Args:
      params: `(5,)`.
    Returns:
      `()` bool.
    """
    return max_abs_curvature(params) * jnp.abs(_arc_length(params)) <= MAX_TURN_PER_PANEL * panels


def is_feasible(params: Array, vehicle: VehicleProfile = DEFAULT_VEHICLE) -> Array:
    """Whether the vehicle can follow the whole trajectory: max |kappa| <= tan(delta_max) / L.

    Args:
      params: `(5,)`.
      vehicle: steering geometry (static).
    Returns:
      `()` bool. Also False when arc_length <= 0 or anything is not finite.
    """
    ok_length = _arc_length(params) > 0
    finite = jnp.all(jnp.isfinite(params))
    return ok_length & finite & (max_abs_curvature(params) <= curvature_limit(vehicle, params.dtype))


def curvature_limit(vehicle: VehicleProfile, dtype: Any) -> Array:
    """`()`: the largest |kappa| `is_feasible` accepts, tan(delta_max) / L (plus 1e-9 relative)."""
    limit = jnp.tan(jnp.asarray(vehicle.max_steering_angle_rad, dtype)) / vehicle.wheelbase_m
    return limit * (1 + 1e-9)
