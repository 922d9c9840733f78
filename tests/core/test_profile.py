"""Speed profiles: controls against finite differences of themselves and the geometry, closed-form
times, derivatives, and hand-built cases that exceed each dynamic limit (float64)."""

from __future__ import annotations

import math

import jax
import jax.numpy as jnp
import numpy as np
import pytest

from trajgen.core import profile, spiral
from trajgen.core.profile import Kind, Limit


@pytest.fixture(autouse=True)
def _float64():
    with jax.enable_x64(True):
        yield

L = 0.33
INF = math.inf
# A curving spiral: kappa from 0.1 through 0.4, -0.3 to 0 over 6 m.
PARAMS = np.array([0.1, 0.4, -0.3, 0.0, 6.0])


def _inputs(v0=0.0, vf=0.0, a_max=INF, v_max=0.0, rate=INF, lateral=INF) -> profile.Inputs:
    return profile.inputs_from(jnp.array([v0, vf, a_max, v_max, rate, lateral], jnp.float64))


# name -> (kind, profile numbers); the Inputs are built inside each test (float64 there).
_CASES = {
    "constant": (Kind.CONSTANT, dict(v0=2.0)),
    "linear up": (Kind.LINEAR, dict(v0=1.0, vf=3.0)),
    "linear down": (Kind.LINEAR, dict(v0=3.0, vf=0.5)),
    "trapezoid rest to rest": (Kind.TRAPEZOIDAL, dict(a_max=1.0, v_max=2.0)),
    "trapezoid triangle": (Kind.TRAPEZOIDAL, dict(v0=0.5, vf=1.0, a_max=0.5, v_max=10.0)),
    "trapezoid cruise then stop": (Kind.TRAPEZOIDAL, dict(v0=2.0, vf=0.0, a_max=1.5, v_max=2.0)),
}


def _case(name):
    kind, numbers = _CASES[name]
    return kind, _inputs(**numbers)


def _run(kind, inputs, params=PARAMS, num=4001):
    p = jnp.asarray(params, jnp.float64)
    states = np.asarray(spiral.sample_states(p, num))
    controls = np.asarray(profile.sample_controls(p, inputs, num, kind=kind, wheelbase=L))
    return states, controls


@pytest.mark.parametrize("name", list(_CASES))
def test_controls_agree_with_finite_differences(name):
    kind, inputs = _case(name)
    states, controls = _run(kind, inputs)
    s, kappa = states[:, 0], states[:, 4]
    t, v, a, delta, rate = controls.T
    assert t[0] == 0 and np.all(np.diff(t) > 0)
    # dt/ds = 1/v: over each gap, dt = 2 ds / (v_i + v_i+1) (exact under constant acceleration,
    # second order otherwise; a gap across a trapezoid phase change is first order).
    gap_dt = 2 * np.diff(s) / (v[1:] + v[:-1])
    one_phase = a[1:] == a[:-1]
    np.testing.assert_allclose(np.diff(t)[one_phase], gap_dt[one_phase], rtol=1e-6)
    np.testing.assert_allclose(np.diff(t), gap_dt, rtol=1e-4)
    # v dv/ds = a: central differences of v^2 / 2, away from the trapezoid's phase changes.
    steady = (a[:-2] == a[1:-1]) & (a[1:-1] == a[2:])
    dv2 = (v[2:] ** 2 - v[:-2] ** 2) / 2 / (s[2:] - s[:-2])
    np.testing.assert_allclose(dv2[steady], a[1:-1][steady], rtol=1e-5, atol=1e-8)
    # the steering angle of the kinematic bicycle, at the states' own curvature
    np.testing.assert_allclose(delta, np.arctan(L * kappa), rtol=1e-12, atol=1e-14)
    # steering rate = d delta / dt by second-order differences on the (uneven) time grid
    moving = v[1:-1] > 0.2  # near v = 0 the time steps are very uneven
    h1, h2 = t[1:-1] - t[:-2], t[2:] - t[1:-1]
    fd_rate = (h1**2 * delta[2:] - h2**2 * delta[:-2] + (h2**2 - h1**2) * delta[1:-1]) / (
        h1 * h2 * (h1 + h2))
    np.testing.assert_allclose(fd_rate[moving], rate[1:-1][moving], rtol=1e-4, atol=1e-6)


@pytest.mark.parametrize("name,expected", [
    ("constant", 6.0 / 2.0),
    ("linear up", 6.0 * math.log(3.0) / 2.0),  # sf ln(vf / v0) / (vf - v0)
    ("linear down", 6.0 * math.log(0.5 / 3.0) / (0.5 - 3.0)),
    ("trapezoid rest to rest", 2.0 + 1.0 + 2.0),  # 2 s up (2 m), 2 m cruise at 2 m/s, 2 s down
    ("trapezoid cruise then stop", (6.0 - 4.0 / 3.0) / 2.0 + 2.0 / 1.5),
])
def test_total_time_in_closed_form(name, expected):
    kind, inputs = _case(name)
    _, controls = _run(kind, inputs, num=11)
    assert controls[-1, 0] == pytest.approx(expected, rel=1e-12)


def test_trapezoid_speeds_and_triangle_peak():
    _, c = _run(*_case("trapezoid rest to rest"))
    assert c[0, 1] == 0 and c[-1, 1] == pytest.approx(0, abs=1e-12) and c[:, 1].max() == 2.0
    assert c[0, 2] == 1.0 and c[-1, 2] == -1.0
    # v0 = 0.5, vf = 1, a = 0.5, sf = 6: the ramps meet at v^2 = (0.25 + 1 + 6) / 2 below v_max
    _, c = _run(*_case("trapezoid triangle"))
    assert c[:, 1].max() == pytest.approx(math.sqrt(3.625), rel=1e-6)
    assert c[0, 1] == 0.5 and c[-1, 1] == pytest.approx(1.0, rel=1e-12)


def test_zero_length_and_zero_speed_are_finite():
    p = jnp.array([0.0, 0.0, 0.0, 0.0, 0.0])
    for name in _CASES:
        kind, inputs = _case(name)
        out = profile.sample_controls(p, inputs, 5, kind=kind, wheelbase=L)
        assert np.isfinite(np.asarray(out)).all()
        assert np.all(np.asarray(out)[:, 0] == 0)


@pytest.mark.parametrize("name", list(_CASES))
def test_controls_are_differentiable_in_the_params(name):
    kind, inputs = _case(name)
    weights = jnp.asarray(np.random.default_rng(3).normal(size=(9, 5)))

    def scalar(p):  # a smooth functional of all five controls
        return jnp.sum(weights * profile.sample_controls(p, inputs, 9, kind=kind, wheelbase=L))

    p = jnp.asarray(PARAMS)
    grad = np.asarray(jax.grad(scalar)(p))
    assert np.isfinite(grad).all()
    h = 1e-6
    fd = [(scalar(p.at[j].add(h)) - scalar(p.at[j].add(-h))) / (2 * h) for j in range(5)]
    # the trapezoid's acceleration jumps at the phase changes; these 9 samples avoid them
    np.testing.assert_allclose(grad, np.asarray(fd), rtol=1e-5, atol=1e-6)


def _check(kind, inputs, params):
    out = profile.check_limits(jnp.asarray(params, jnp.float64), inputs, kind=kind, wheelbase=L)
    return bool(out.feasible), int(out.limit), float(out.arc_length)


def test_steering_rate_limit_and_where():
    # kappa linear from -1.5 to 1.5 over 6 m (slope c = 0.5 / m), 2 m/s: the rate
    # L c v / (1 + (L kappa)^2) peaks at kappa = 0; with limit R it is exceeded where
    # |kappa| < sqrt(L c v / R - 1) / L, first at kappa = -that.
    params = np.array([-1.5, -0.5, 0.5, 1.5, 6.0])
    c, v, limit = 0.5, 2.0, 0.3
    feasible, code, arc = _check(Kind.CONSTANT, _inputs(v0=v, rate=limit), params)
    kappa_in = -math.sqrt(L * c * v / limit - 1) / L
    expected = (kappa_in + 1.5) / c
    step = 6.0 / (profile.LIMIT_CHECK_POINTS - 1)
    assert not feasible and code == Limit.STEERING_RATE
    assert expected <= arc <= expected + step
    feasible, code, arc = _check(Kind.CONSTANT, _inputs(v0=v, rate=0.34), params)
    assert feasible and code == Limit.NONE and math.isnan(arc)  # the peak 0.33 rad/s is within


def test_lateral_accel_limit_and_where():
    # a circle of curvature 0.5 driven from 1 to 3 m/s linearly in arc length over 4 m:
    # v^2 kappa > 2 m/s^2 once v > 2, at s = 2 m.
    params = np.full(5, 0.5)
    params[4] = 4.0
    feasible, code, arc = _check(Kind.LINEAR, _inputs(v0=1.0, vf=3.0, lateral=2.0), params)
    assert not feasible and code == Limit.LATERAL_ACCEL
    assert 2.0 <= arc <= 2.0 + 4.0 / (profile.LIMIT_CHECK_POINTS - 1)
    assert _check(Kind.LINEAR, _inputs(v0=1.0, vf=3.0, lateral=4.6), params)[0]


def test_longitudinal_limit_linear_and_trapezoid():
    straight = np.array([0.0, 0.0, 0.0, 0.0, 4.0])
    # linear 1 -> 3 m/s over 4 m: a = v (vf - v0) / sf = v / 2 > 1 once v > 2, at s = 2 m
    feasible, code, arc = _check(Kind.LINEAR, _inputs(v0=1.0, vf=3.0, a_max=1.0), straight)
    assert not feasible and code == Limit.LONGITUDINAL_ACCEL
    assert 2.0 <= arc <= 2.0 + 4.0 / (profile.LIMIT_CHECK_POINTS - 1)
    # trapezoid: 0 -> 5 m/s needs 12.5 m at 1 m/s^2, there are 4: violated at the goal
    assert _check(Kind.TRAPEZOIDAL, _inputs(v0=0.0, vf=5.0, a_max=1.0, v_max=5.0),
                  straight)[:3] == (False, Limit.LONGITUDINAL_ACCEL, 4.0)
    # 5 -> 0 m/s cannot brake in 4 m: violated at the start
    assert _check(Kind.TRAPEZOIDAL, _inputs(v0=5.0, vf=0.0, a_max=1.0, v_max=5.0),
                  straight)[:3] == (False, Limit.LONGITUDINAL_ACCEL, 0.0)
    # 0 -> 2 m/s needs exactly 2 m at 1 m/s^2: feasible
    assert _check(Kind.TRAPEZOIDAL, _inputs(v0=0.0, vf=2.0, a_max=1.0, v_max=2.0), straight)[0]


def test_the_first_violation_along_the_path_is_reported():
    # the same circle: lateral from s = 2 m (limit 2 m/s^2), longitudinal from s = 1 m
    # (a = v / 2 > 0.75 once v > 1.5, at s = 1 m)
    params = np.full(5, 0.5)
    params[4] = 4.0
    feasible, code, arc = _check(Kind.LINEAR, _inputs(v0=1.0, vf=3.0, a_max=0.75, lateral=2.0),
                                 params)
    assert not feasible and code == Limit.LONGITUDINAL_ACCEL and 1.0 <= arc <= 1.05
