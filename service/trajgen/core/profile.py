"""Speed profiles along one cubic spiral: time, speed, acceleration, steering angle and rate.

A speed profile gives the speed as a function of arc length s in [0, sf], so every control here is
a function of (params, profile inputs) only, and differentiable with respect to the params (and so
with respect to the goal, through the planner). Kinds (`Kind`):

- CONSTANT: v(s) = v0 > 0, a = 0, t = s / v0.
- LINEAR (linear in arc length): v(s) = v0 + (vf - v0) s / sf with v0, vf > 0, a = v dv/ds =
  v (vf - v0) / sf, and t(s) = integral of ds / v = (s / v0) log1p(r u) / (r u), u = s / sf,
  r = (vf - v0) / v0 (-> s / v0 as r -> 0). A speed of 0 at either end would take infinite time
  (ds / v with v linear in s), so both speeds must be positive; use TRAPEZOIDAL to start or stop.
- TRAPEZOIDAL: v(s)^2 = min(vc^2, v0^2 + 2 a_max s, vf^2 + 2 a_max (sf - s)): accelerate at a_max
  from v0, cruise at vc (v_max, or the lower peak where the two ramps meet), brake at a_max to
  reach vf at sf. Each phase's time is closed form, written as 2 dx / (v_start + v_end), which
  stays finite when a speed is 0 (a start from rest or a stop at the goal). v0 = vf = 0 needs
  v_max > 0 (checked outside jit). When the ramps cannot join v0 and vf within sf at a_max, the
  speed follows the ramp that can be met and the longitudinal limit is reported violated at s = 0
  (cannot brake to vf) or s = sf (cannot accelerate to vf).

Steering (kinematic bicycle, wheelbase L): delta = atan(L kappa) and
d delta / dt = d delta / ds * v = L kappa'(s) v / (1 + (L kappa)^2).

Everything is written for ONE trajectory (`params: (5,)`, profile inputs `(6,)`) as pure JAX
functions with the kind and wheelbase static; vmap for batches. Absent limits are +inf.
"""

from __future__ import annotations

import enum
from typing import NamedTuple

import jax
import jax.numpy as jnp
from trajgen.core.spiral import CURVATURE_BASIS
from trajgen.limits import CONTROL_COLUMNS, PROFILE_COLUMNS

Array = jax.Array

# Points (equally spaced in u = s / sf, both ends included) where the limits are checked; a
# violation's arc length is the first such point, so it is exact to sf / (points - 1).
LIMIT_CHECK_POINTS = 129
# Relative slack of a limit check: a value this close above its limit (float32 rounding of a
# case built to sit on the limit) still passes.
LIMIT_RTOL = 1e-5
# Below this |z| the series of log1p(z) / z is used (its truncation error ~z^3 / 4 < 1e-13).
_LOG1P_SERIES_BELOW = 1e-4


class Kind(enum.IntEnum):
    """Speed profile kind; NONE means no profile (no controls are computed)."""

    NONE = 0
    CONSTANT = 1
    TRAPEZOIDAL = 2
    LINEAR = 3


class Limit(enum.IntEnum):
    """The dynamic limit a trajectory violates first along its arc length (NONE: none)."""

    NONE = 0
    STEERING_RATE = 1
    LATERAL_ACCEL = 2
    LONGITUDINAL_ACCEL = 3


class Inputs(NamedTuple):
    """Per-trajectory profile inputs (runtime numbers, so new values never recompile).

    Attributes (each `()`):
      v0, vf: speed at s = 0 and s = sf, m/s.
      a_max: acceleration magnitude of the trapezoidal ramps, and the longitudinal limit, m/s^2.
      v_max: cruise speed of the trapezoidal profile, m/s.
      max_steering_rate: |d delta / dt| limit, rad/s (+inf: none).
      max_lateral_accel: v^2 |kappa| limit, m/s^2 (+inf: none).
    """

    v0: Array
    vf: Array
    a_max: Array
    v_max: Array
    max_steering_rate: Array
    max_lateral_accel: Array


class LimitCheck(NamedTuple):
    """feasible `()` bool, limit `()` int32 (a `Limit`), arc_length `()` (NaN when feasible)."""

    feasible: Array
    limit: Array
    arc_length: Array


assert len(PROFILE_COLUMNS) == len(Inputs._fields) and len(CONTROL_COLUMNS) == 5


def inputs_from(row: Array) -> Inputs:
    """`row: (6,)` in the order of `limits.PROFILE_COLUMNS` -> Inputs."""
    return Inputs(*(row[i] for i in range(len(Inputs._fields))))


def _safe_sqrt(x: Array) -> Array:
    """sqrt(max(x, 0)) with a zero (not infinite) derivative at 0."""
    pos = x > 0
    return jnp.where(pos, jnp.sqrt(jnp.where(pos, x, 1.0)), 0.0)


def _safe_div(num: Array, den: Array) -> Array:
    """num / den where den > 0, else 0 (with finite derivatives on both branches)."""
    pos = den > 0
    return jnp.where(pos, num / jnp.where(pos, den, 1.0), 0.0)


def _log1p_ratio(z: Array) -> Array:
    """log1p(z) / z, = 1 at z = 0, smooth through it (z > -1)."""
    small = jnp.abs(z) < _LOG1P_SERIES_BELOW
    z_safe = jnp.where(small, 1.0, z)
    return jnp.where(small, 1.0 - z / 2 + z * z / 3, jnp.log1p(z_safe) / z_safe)


def speed_profile(kind: Kind, inputs: Inputs, sf: Array, u: Array) -> tuple[Array, Array, Array]:
    """Time, speed and acceleration at u = s / sf.

    Args:
      kind: static, not NONE.
      inputs: the profile's numbers.
      sf: `()` arc length, metres (>= 0).
      u: `(m,)` in [0, 1].
    Returns:
      t `(m,)` seconds from s = 0, v `(m,)` m/s, a `(m,)` m/s^2 (dv/dt).
    """
    kind = Kind(kind)
    s = sf * u
    v0 = inputs.v0
    if kind is Kind.CONSTANT:
        v = jnp.broadcast_to(v0, u.shape).astype(u.dtype)
        return _safe_div(s, v), v, jnp.zeros_like(u)
    if kind is Kind.LINEAR:
        dv = inputs.vf - v0
        v = v0 + dv * u
        a = v * _safe_div(dv, sf)
        t = _safe_div(s, v0) * _log1p_ratio(_safe_div(dv, v0) * u)
        return t, v, a
    if kind is Kind.TRAPEZOIDAL:
        return _trapezoid(inputs, sf, s)
    raise ValueError(f"no speed profile for kind {kind!r}")


def _trapezoid(inputs: Inputs, sf: Array, s: Array) -> tuple[Array, Array, Array]:
    """Accelerate, cruise, brake at a_max (see the module docstring); returns t, v, a at s."""
    acc = inputs.a_max
    v0s, vfs = inputs.v0**2, inputs.vf**2
    peak2 = (v0s + vfs + 2 * acc * sf) / 2  # where the two ramps meet, if they meet in [0, sf]
    vc2 = jnp.minimum(inputs.v_max**2, peak2)
    s1 = jnp.clip(_safe_div(vc2 - v0s, 2 * acc), 0.0, sf)  # end of the acceleration ramp
    s2 = jnp.clip(sf - _safe_div(vc2 - vfs, 2 * acc), 0.0, sf)  # start of the braking ramp

    def v_up(x):
        return _safe_sqrt(v0s + 2 * acc * x)

    def v_down(x):
        return _safe_sqrt(vfs + 2 * acc * (sf - x))

    up2, down2 = v0s + 2 * acc * s, vfs + 2 * acc * (sf - s)
    v = _safe_sqrt(jnp.minimum(vc2, jnp.minimum(up2, down2)))
    a = jnp.where(up2 < jnp.minimum(vc2, down2), acc,
                  jnp.where(down2 < jnp.minimum(vc2, up2), -acc, 0.0))
    x_up = jnp.minimum(s, s1)
    t_up = _safe_div(2 * x_up, v_up(0.0) + v_up(x_up))
    t_cruise = _safe_div(jnp.clip(s, s1, s2) - s1, _safe_sqrt(vc2))
    x_down = jnp.maximum(s - s2, 0.0)
    t_down = _safe_div(2 * x_down, v_down(s2) + v_down(jnp.maximum(s, s2)))
    return t_up + t_cruise + t_down, v, a


def _curvature_and_rate(params: Array, u: Array) -> tuple[Array, Array]:
    """kappa `(m,)` and d kappa / ds `(m,)` at u (d kappa / ds = 0 when sf <= 0)."""
    alpha = params[:4] @ jnp.asarray(CURVATURE_BASIS, dtype=params.dtype)  # u^0 .. u^3
    kappa = alpha[0] + u * (alpha[1] + u * (alpha[2] + u * alpha[3]))
    dkappa_du = alpha[1] + u * (2 * alpha[2] + u * 3 * alpha[3])
    return kappa, _safe_div(dkappa_du, params[4])


def controls_at(params: Array, inputs: Inputs, u: Array, *, kind: Kind,
                wheelbase: float) -> Array:
    """Controls at u = s / sf.

    Args:
      params: `(5,)` trajectory parameters.
      inputs: the profile's numbers.
      u: `(m,)` in [0, 1].
      kind: static profile kind (not NONE).
      wheelbase: static L, metres.
    Returns:
      `(m, 5)` rows (t, v, a, delta, delta_rate): s, m/s, m/s^2, rad, rad/s.
    """
    t, v, a = speed_profile(kind, inputs, params[4], u)
    kappa, dkappa_ds = _curvature_and_rate(params, u)
    lk = wheelbase * kappa
    delta = jnp.arctan(lk)
    delta_rate = wheelbase * dkappa_ds * v / (1 + lk * lk)
    return jnp.stack([t, v, a, delta, delta_rate], axis=-1)


def sample_controls(params: Array, inputs: Inputs, num_samples: int, *, kind: Kind,
                    wheelbase: float) -> Array:
    """`(num_samples, 5)` controls at the states of `spiral.sample_states(params, num_samples)`."""
    u = jnp.linspace(0.0, 1.0, num_samples, dtype=params.dtype)
    return controls_at(params, inputs, u, kind=kind, wheelbase=wheelbase)


def check_limits(params: Array, inputs: Inputs, *, kind: Kind, wheelbase: float,
                 points: int = LIMIT_CHECK_POINTS) -> LimitCheck:
    """The first limit violated along the trajectory, on `points` equally spaced in arc length.

    Checks |d delta / dt| <= max_steering_rate, v^2 |kappa| <= max_lateral_accel and the
    longitudinal limit: |a| <= a_max for LINEAR; for TRAPEZOIDAL the ramps must join v0 and vf
    within sf (violated at s = 0 when braking to vf needs more than a_max, at sf when reaching vf
    does). The steering angle itself is `spiral.is_feasible`'s job.

    Returns:
      LimitCheck; where two limits fail at the same first point, the lower `Limit` code wins.
    """
    kind = Kind(kind)
    u = jnp.linspace(0.0, 1.0, points, dtype=params.dtype)
    ctrl = controls_at(params, inputs, u, kind=kind, wheelbase=wheelbase)
    kappa, _ = _curvature_and_rate(params, u)
    v, a, rate = ctrl[:, 1], ctrl[:, 2], ctrl[:, 4]
    slack = 1 + LIMIT_RTOL
    over_rate = jnp.abs(rate) > inputs.max_steering_rate * slack
    over_lateral = v * v * jnp.abs(kappa) > inputs.max_lateral_accel * slack
    if kind is Kind.LINEAR:
        over_long = jnp.abs(a) > inputs.a_max * slack
    elif kind is Kind.TRAPEZOIDAL:
        v0s, vfs, reach = inputs.v0**2, inputs.vf**2, 2 * inputs.a_max * params[4]
        scale = LIMIT_RTOL * (v0s + vfs + reach)
        first, last = jnp.arange(points) == 0, jnp.arange(points) == points - 1
        over_long = (first & (v0s - vfs - reach > scale)) | (last & (vfs - v0s - reach > scale))
    else:
        over_long = jnp.zeros_like(over_rate)
    over = jnp.stack([over_rate, over_lateral, over_long])  # (3, points), in Limit order
    any_over = over.any(axis=0)
    violated = any_over.any()
    at = jnp.argmax(any_over)
    limit = jnp.where(violated, jnp.argmax(over[:, at]) + 1, Limit.NONE).astype(jnp.int32)
    arc = jnp.where(violated, params[4] * u[at], jnp.nan)
    return LimitCheck(~violated, limit, arc)

