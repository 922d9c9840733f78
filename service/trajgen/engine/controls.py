"""Speed profiles of a request: validation and the per-row inputs the planner's function reads.

A profile's numbers (v0, vf, a_max, v_max) and the optional dynamic limits (steering rate, lateral
acceleration) are runtime inputs: they travel with each goal row as `limits.PROFILE_COLUMNS`
(goals `(n, 5)` -> rows `(n, 11)`), so one compiled function serves every speed. Only the kind
is part of the compiled `Variant`. Both transports and `Planner.generate` validate through
`profile_columns`, so they reject the same profiles with the same field names.
"""

from __future__ import annotations

import math
from typing import NamedTuple

import numpy as np

from trajgen import limits
from trajgen.core.profile import Kind
from trajgen.errors import InvalidRequest


class SpeedProfile(NamedTuple):
    """A speed profile along the trajectory (see `trajgen.core.profile`).

    Attributes:
      kind: "constant", "trapezoidal" or "linear" (linear in arc length).
      v0: speed at the start, m/s (> 0 for constant and linear, >= 0 for trapezoidal).
      vf: speed at the goal, m/s (linear: required, > 0; trapezoidal: default v0; constant: unused).
      a_max: acceleration of the trapezoidal ramps (required there), or the longitudinal limit of
        a linear profile (optional), m/s^2 > 0.
      v_max: cruise speed of a trapezoidal profile, m/s >= max(v0, vf) (default max(v0, vf)).
    """

    kind: str
    v0: float
    vf: float | None = None
    a_max: float | None = None
    v_max: float | None = None


def kind_of(speed_profile: SpeedProfile | None) -> Kind:
    """The compiled-variant part of a profile: its kind (NONE without a profile)."""
    if speed_profile is None:
        return Kind.NONE
    if speed_profile.kind not in limits.SPEED_PROFILE_KINDS:
        kinds = ", ".join(limits.SPEED_PROFILE_KINDS)
        raise InvalidRequest(f"speed_profile.kind must be one of {kinds}, got "
                             f"{speed_profile.kind!r}", field="speed_profile.kind")
    return Kind[speed_profile.kind.upper()]


def _number(value: object, field: str, *, low: float, high: float, low_open: bool) -> float:
    ok = isinstance(value, (int, float, np.floating, np.integer)) and not isinstance(value, bool)
    number = float(value) if ok else math.nan
    above = number > low if low_open else number >= low
    if not (math.isfinite(number) and above and number <= high):
        bound = "(" if low_open else "["
        raise InvalidRequest(f"{field} must be a number in {bound}{low:g}, {high:g}], got "
                             f"{value!r}", field=field)
    return number


def profile_columns(speed_profile: SpeedProfile, *, max_steering_rate: float | None = None,
                    max_lateral_accel: float | None = None) -> np.ndarray:
    """Validate a profile and the vehicle's dynamic limits.

    Args:
      speed_profile: the profile.
      max_steering_rate: |d delta / dt| limit, rad/s, or None (not checked).
      max_lateral_accel: v^2 |kappa| limit, m/s^2, or None (not checked).
    Returns:
      `(6,)` float32 in the order of `limits.PROFILE_COLUMNS`; unused numbers are 0, absent
      limits +inf.
    Raises:
      InvalidRequest naming the field ("speed_profile.vf", "vehicle.max_steering_rate").
    """
    kind = kind_of(speed_profile)
    top_v, top_a = limits.MAX_SPEED_MPS, limits.MAX_ACCEL_MPS2
    sp = speed_profile

    def unused(name: str) -> None:
        if getattr(sp, name) is not None:
            raise InvalidRequest(f"speed_profile.{name} is not used by a {sp.kind} profile",
                                 field=f"speed_profile.{name}")

    a_max = v_max = 0.0
    if kind is Kind.CONSTANT:
        v0 = _number(sp.v0, "speed_profile.v0", low=0, high=top_v, low_open=True)
        for name in ("vf", "a_max", "v_max"):
            unused(name)
        vf = v0
    elif kind is Kind.LINEAR:
        v0 = _number(sp.v0, "speed_profile.v0", low=0, high=top_v, low_open=True)
        if sp.vf is None:
            raise InvalidRequest("a linear profile needs vf (> 0; a speed of 0 linear in arc "
                                 "length takes infinite time; use trapezoidal to stop)",
                                 field="speed_profile.vf")
        vf = _number(sp.vf, "speed_profile.vf", low=0, high=top_v, low_open=True)
        unused("v_max")
        a_max = math.inf if sp.a_max is None else _number(sp.a_max, "speed_profile.a_max", low=0,
                                                          high=top_a, low_open=True)
    else:  # trapezoidal
        v0 = _number(sp.v0, "speed_profile.v0", low=0, high=top_v, low_open=False)
        vf = v0 if sp.vf is None else _number(sp.vf, "speed_profile.vf", low=0, high=top_v,
                                              low_open=False)
        if sp.a_max is None:
            raise InvalidRequest("a trapezoidal profile needs a_max (> 0)",
                                 field="speed_profile.a_max")
        a_max = _number(sp.a_max, "speed_profile.a_max", low=0, high=top_a, low_open=True)
        v_max = max(v0, vf) if sp.v_max is None else _number(
            sp.v_max, "speed_profile.v_max", low=0, high=top_v, low_open=False)
        if v_max < max(v0, vf):
            raise InvalidRequest(f"speed_profile.v_max ({v_max:g}) must be at least max(v0, vf) "
                                 f"({max(v0, vf):g})", field="speed_profile.v_max")
        if v_max == 0:
            raise InvalidRequest("a trapezoidal profile from rest to rest (v0 = vf = 0) needs a "
                                 "cruise speed v_max > 0", field="speed_profile.v_max")
    rate = math.inf if max_steering_rate is None else _number(
        max_steering_rate, "vehicle.max_steering_rate", low=0,
        high=limits.MAX_STEERING_RATE_RAD_S, low_open=True)
    lateral = math.inf if max_lateral_accel is None else _number(
        max_lateral_accel, "vehicle.max_lateral_accel", low=0,
        high=limits.MAX_LATERAL_ACCEL_MPS2, low_open=True)
    return np.array([v0, vf, a_max, v_max, rate, lateral], np.float32)


def check_limits_need_profile(speed_profile: SpeedProfile | None, *,
                              max_steering_rate: float | None,
                              max_lateral_accel: float | None) -> None:
    """Dynamic limits without a speed profile cannot be checked: reject rather than ignore."""
    if speed_profile is not None:
        return
    for name, value in (("max_steering_rate", max_steering_rate),
                        ("max_lateral_accel", max_lateral_accel)):
        if value is not None:
            raise InvalidRequest(f"vehicle.{name} needs a speed_profile (the limit depends on "
                                 "the speed)", field=f"vehicle.{name}")


def columns_for(speed_profile: SpeedProfile | None, *, max_steering_rate: float | None = None,
                max_lateral_accel: float | None = None) -> np.ndarray | None:
    """The `(6,)` per-row columns of a request, or None without a speed profile (validated)."""
    check_limits_need_profile(speed_profile, max_steering_rate=max_steering_rate,
                              max_lateral_accel=max_lateral_accel)
    if speed_profile is None:
        return None
    return profile_columns(speed_profile, max_steering_rate=max_steering_rate,
                           max_lateral_accel=max_lateral_accel)


def widen(goals: np.ndarray, columns: np.ndarray | None) -> np.ndarray:
    """Goal rows `(n, 5)` plus the profile's `(6,)` columns on every row -> `(n, 11)` float32.

    Without columns the goals come back as they are.
    """
    if columns is None:
        return goals
    tiled = np.broadcast_to(np.asarray(columns, np.float32), (goals.shape[0], columns.shape[0]))
    return np.concatenate([np.asarray(goals, np.float32), tiled], axis=1)
