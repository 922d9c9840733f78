"""sin and cos together, as elementwise arithmetic that XLA:CPU fuses and vectorises.

XLA:CPU lowers `jnp.sin` / `jnp.cos` to a call per element; the quadratures of `spiral` spend most of
their time there. `sincos` reduces the angle by multiples of pi/2 (Cody-Waite: pi/2 split into three
parts, so k * part is exact) and evaluates the Taylor series of sin and cos on [-pi/4, pi/4], both
from one reduction. Measured on the development CPU (bench/bench_solver.py's machine), 4.8 M
elements, including the memory traffic: float64 14.0 -> 4.2 ns per element for the pair, float32
7.7 -> 1.8 ns.

Accuracy (tests/core/test_trig.py, against numpy in float64): within 4 ulp of 1 for |theta| up to
1e5 rad (float64) and 1e3 rad (float32); the spirals that `spiral` resolves turn by at most tens of
radians. Beyond that the reduction loses digits like any Cody-Waite scheme, but the values stay in
[-1, 1]; NaN and +-inf give NaN. The derivative is exact by definition (d sin = cos, d cos = -sin).
"""

from __future__ import annotations

import math
from decimal import Decimal, localcontext

import jax
import jax.numpy as jnp
import numpy as np

Array = jax.Array

_HALF_PI = "1.5707963267948966192313216916397514420985846996875529104874722961539"


def _split(value: str, bits: int, parts: int) -> tuple[float, ...]:
    """The decimal `value` as `parts` floats, each but the last rounded to `bits` significant
    bits (exact in 60-digit decimal arithmetic), summing to it to float precision of the last."""
    out = []
    with localcontext() as context:
        context.prec = 60
        rest = Decimal(value)
        for _ in range(parts - 1):
            _, exponent = math.frexp(float(rest))
            scale = Decimal(2) ** (bits - exponent)
            head = (rest * scale).to_integral_value() / scale
            out.append(float(head))
            rest -= head
        out.append(float(rest))
    return tuple(out)


# k * part is exact for |k| < 2^(53 - 33) (float64) and 2^(24 - 12) (float32).
_HALF_PI_PARTS = {np.dtype(np.float64): _split(_HALF_PI, 33, 3),
                  np.dtype(np.float32): _split(_HALF_PI, 12, 3)}
# Taylor coefficients of (sin r - r) / r^3 and (cos r - 1) / r^2 in powers of r^2; truncated where the
# next term is below the format's rounding on |r| <= pi/4 (float64: r^15 / r^16, float32: r^9 / r^10).
_TERMS = {np.dtype(np.float64): (7, 8), np.dtype(np.float32): (4, 5)}


def _series(first_power: int, count: int) -> list[float]:
    return [(-1.0) ** (i + 1) / math.factorial(first_power + 2 * i) for i in range(count)]


def reduction_constants(dtype: object) -> tuple[tuple[float, ...], list[float], list[float]]:
    """What `sincos` computes with for float32 or float64 (the native kernels take the same):
    pi/2 in three parts, and the coefficients of (sin r - r) / r^3 and (cos r - 1) / r^2 in r^2."""
    dtype = np.dtype(dtype)
    sin_terms, cos_terms = _TERMS[dtype]
    return _HALF_PI_PARTS[dtype], _series(3, sin_terms), _series(2, cos_terms)


def _horner(r2: Array, coefficients: list[float]) -> Array:
    acc = jnp.full_like(r2, coefficients[-1])
    for c in coefficients[-2::-1]:
        acc = acc * r2 + c
    return acc


@jax.custom_jvp
def sincos(theta: Array) -> tuple[Array, Array]:
    """sin(theta) and cos(theta).

    Args:
      theta: `(...)` float32 or float64 (other dtypes go through `jnp.sin` / `jnp.cos`).
    Returns:
      `(sin, cos)`, each of theta's shape and dtype.
    """
    dtype = np.dtype(theta.dtype)
    if dtype not in _HALF_PI_PARTS:
        return jnp.sin(theta), jnp.cos(theta)
    half_pi_parts, sin_series, cos_series = reduction_constants(dtype)
    k = jnp.round(theta * (2.0 / math.pi))
    r = theta
    for part in half_pi_parts:
        r = r - k * part
    r = jnp.clip(r, -math.pi / 4 - 1e-3, math.pi / 4 + 1e-3)  # keeps garbage bounded past the range
    r2 = r * r
    s = r + r * r2 * _horner(r2, sin_series)
    c = 1.0 + r2 * _horner(r2, cos_series)
    # Quadrant from k mod 4; the clip keeps the int cast defined for huge or non-finite k.
    quadrant = jnp.clip(k, -2.0**30, 2.0**30).astype(jnp.int32) & 3
    odd = (quadrant & 1) == 1
    sin = jnp.where(odd, c, s)
    cos = jnp.where(odd, s, c)
    sin = jnp.where(quadrant >= 2, -sin, sin)
    cos = jnp.where((quadrant == 1) | (quadrant == 2), -cos, cos)
    return sin, cos


@sincos.defjvp
def _sincos_jvp(primals: tuple[Array], tangents: tuple[Array]
                ) -> tuple[tuple[Array, Array], tuple[Array, Array]]:
    (theta,), (d_theta,) = primals, tangents
    s, c = sincos(theta)
    return (s, c), (c * d_theta, -s * d_theta)
