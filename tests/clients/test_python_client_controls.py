"""trajgen_client's speed profiles, controls and goal optimisation against a real service
(tests/transports/harness.py): the four clients agree with each other and with the in-process
Planner / optimize_goals, and bad fields are named."""

from __future__ import annotations

import math

import grpc
import numpy as np
import pytest

import trajgen_client as tc
from trajgen import limits
from trajgen.engine import optimize as opt
from trajgen.engine.controls import SpeedProfile, kind_of
from trajgen.engine.planner import Planner, Variant
from trajgen_client import _core as tc_core

from ..transports.harness import TEST_VARIANT, ServiceThread, make_settings
from .test_python_client import FAST_RETRY, KINDS, GrpcStub, Reply, RestStub, _address, _use

pytestmark = pytest.mark.timeout(120)

BUCKETS = (8,)  # 3 goals per request: one bucket to compile per variant
GOALS = np.array([[5.0, 1.0, 0.2, 0.0, 0.0], [3.0, -2.0, -0.5, 0.3, 0.0],
                  [8.0, 0.5, 0.1, -0.2, 0.0]])
S = 8
# Limits the faster goals exceed, so that the flags and the violation fields are exercised.
PROFILE = tc.SpeedProfile("trapezoidal", 0.0, 1.0, a_max=1.5, v_max=3.0)
VEHICLE = tc.Vehicle(max_steering_rate_rad_s=0.3, max_lateral_accel_mps2=1.0)
SERVER_PROFILE = SpeedProfile("trapezoidal", 0.0, 1.0, 1.5, 3.0)
SERVER_LIMITS = {"max_steering_rate": 0.3, "max_lateral_accel": 1.0}
# One variant for controls, flags and their Jacobians (a second one would compile for seconds).
PROFILE_VARIANT = Variant(num_samples=S, jacobians=True, speed_profile=kind_of(SERVER_PROFILE))

LINEAR = tc.SpeedProfile("linear", 1.0, 2.0)
COST = tc.Cost(
    tracking=tc.TrackingCost([[0.0, 0.5], [10.0, 0.5]], weight=1.0),
    obstacles=tc.ObstacleCost(np.array([[4.0, 1.4, 0.4]]), margin=0.2, weight=2.0),
    smoothness=tc.SmoothnessCost(curvature_weight=0.2, steering_rate_weight=0.05),
    preferred_goal=tc.PreferredGoalCost(6.0, 0.5, 0.0, weight=0.1))
SERVER_COST = opt.CostSpec(
    tracking=opt.Tracking(np.array([[0.0, 0.5], [10.0, 0.5]]), 1.0),
    obstacles=opt.Obstacles(np.array([[4.0, 1.4, 0.4]]), 0.2, 2.0),
    smoothness=opt.Smoothness(0.2, 0.05), preferred_goal=opt.PreferredGoal(6.0, 0.5, 0.0, 0.1))
LOOP = {"steps": 10, "step_size": 0.1, "num_samples": S}
# A new optimize shape compiles for several seconds on a shared CPU: generous, as the docs say.
SLOW_MS = 60_000


@pytest.fixture(scope="module")
def planner():
    return Planner.load(buckets=BUCKETS)


@pytest.fixture(scope="module")
def service(planner):
    running = ServiceThread(make_settings(), planner,
                            warmup_variants=(TEST_VARIANT, PROFILE_VARIANT)).start()
    running.wait_ready()
    yield running
    running.stop()


@pytest.fixture(scope="module")
def expected_optimum(planner):
    """The in-process answer; it also compiles the step the service then shares (one planner)."""
    return opt.optimize_goals(planner, GOALS, SERVER_COST, speed_profile=SpeedProfile(
        "linear", 1.0, 2.0), time_budget_s=30.0, **LOOP)


def test_vehicle_defaults_are_the_servers():
    assert (tc.Vehicle().wheelbase_m, tc.Vehicle().max_steering_angle_rad) == \
        tuple(limits.DEFAULT_VEHICLE)
    assert tc.PROFILE_LIMITS == limits.PROFILE_LIMIT_NAMES
    assert tc_core._LIMIT_NAME == {0: None, **dict(enumerate(limits.PROFILE_LIMIT_NAMES, 1))}
    assert tc_core.COST_TERMS == opt.TERM_NAMES


def _check_same(results: list[tc.GenerateResult]) -> None:
    """Every array of the four clients' results is bitwise equal (None where one is None)."""
    first = results[0]
    for other in results[1:]:
        for name in ("params", "states", "endpoint_error", "in_domain", "feasible", "converged",
                     "jacobian_params", "jacobian_states", "controls", "profile_feasible",
                     "violation_arc_length", "jacobian_controls"):
            a, b = getattr(first, name), getattr(other, name)
            assert (a is None) == (b is None), name
            if a is not None:
                np.testing.assert_array_equal(a, b, err_msg=name)
        if first.limit_violated is None:
            assert other.limit_violated is None
        else:
            assert first.limit_violated.tolist() == other.limit_violated.tolist()


def test_generate_with_a_speed_profile_matches_the_planner(service, planner):
    expected = planner.generate(GOALS, num_samples=S, jacobians=True,
                                speed_profile=SERVER_PROFILE, **SERVER_LIMITS)
    assert not expected.profile_feasible.all()  # the limits bite somewhere
    results = [_use(kind, _address(kind, service), lambda c: c.generate(
        GOALS, num_samples=S, jacobians=True, speed_profile=PROFILE, vehicle=VEHICLE,
        timeout_ms=SLOW_MS)) for kind in KINDS]
    _check_same(results)  # REST (protobuf, packed columns) == gRPC (float32 bytes)
    got = results[0]
    assert got.controls.shape == (3, S, 5) and got.controls.dtype == np.float32
    np.testing.assert_allclose(got.controls, expected.controls, rtol=1e-6, atol=1e-7)
    np.testing.assert_allclose(got.jacobian_controls, expected.jacobian_controls, rtol=1e-6,
                               atol=1e-7)
    assert got.jacobian_controls.shape == (3, S, 5, 5)
    np.testing.assert_array_equal(got.states, expected.states)
    np.testing.assert_array_equal(got.profile_feasible, expected.profile_feasible)
    names = [None if code == 0 else limits.PROFILE_LIMIT_NAMES[code - 1]
             for code in expected.limit_violated.tolist()]
    assert got.limit_violated.tolist() == names
    assert set(got.limit_violated[~got.profile_feasible]) <= set(tc.PROFILE_LIMITS)
    np.testing.assert_allclose(got.violation_arc_length, expected.violation_arc_length,
                               rtol=1e-6, equal_nan=True)
    assert np.isnan(got.violation_arc_length[got.profile_feasible]).all()
    assert not got.controls.flags.writeable and not got.limit_violated.flags.writeable


def test_without_a_profile_the_control_fields_are_none(service):
    for kind in ("rest", "grpc"):
        result = _use(kind, _address(kind, service), lambda c: c.generate(GOALS, num_samples=S))
        assert result.controls is None and result.profile_feasible is None
        assert result.limit_violated is None and result.violation_arc_length is None
        assert result.jacobian_controls is None


@pytest.fixture(scope="module")
def optimized(service, expected_optimum):
    """`optimize_goals` through each of the four clients, after the in-process warm-up."""
    return {kind: _use(kind, _address(kind, service), lambda c: c.optimize_goals(
        GOALS, COST, speed_profile=LINEAR, time_budget_ms=30_000, timeout_ms=SLOW_MS, **LOOP))
        for kind in KINDS}


def test_optimize_goals_matches_in_process_on_all_clients(optimized, expected_optimum):
    expected = expected_optimum
    first = optimized["rest"]
    for kind, result in optimized.items():
        assert isinstance(result, tc.OptimizeResult) and len(result) == 3, kind
        np.testing.assert_array_equal(result.goals, first.goals, err_msg=kind)
        np.testing.assert_array_equal(result.cost_history, first.cost_history, err_msg=kind)
        np.testing.assert_array_equal(result.final_cost, first.final_cost, err_msg=kind)
        for term in tc_core.COST_TERMS:
            np.testing.assert_array_equal(getattr(result.final_terms, term),
                                          getattr(first.final_terms, term), err_msg=term)
        _check_same([first.trajectories, result.trajectories])  # JSON == protobuf
        assert (result.best_index, result.steps, result.stopped) == (
            first.best_index, 10, "steps"), kind
    np.testing.assert_allclose(first.goals, expected.goals, rtol=1e-6, atol=1e-6)
    np.testing.assert_allclose(first.cost_history, expected.cost_history, rtol=1e-5, atol=1e-7)
    np.testing.assert_allclose(first.final_terms.tracking, expected.final_terms[:, 0], rtol=1e-5,
                               atol=1e-7)
    assert first.cost_history.shape == (11, 3)
    assert (first.final_cost < first.cost_history[0]).all()  # the total cost falls
    assert first.best_index == int(np.argmin(first.final_cost))
    np.testing.assert_array_equal(first.best_goal, first.goals[first.best_index])
    np.testing.assert_array_equal(first.goals[:, 3:], GOALS[:, 3:].astype(np.float32))
    trajectories = first.trajectories
    assert trajectories.states.shape == trajectories.controls.shape == (3, S, 5)
    np.testing.assert_allclose(trajectories.controls, expected.plan.controls, rtol=1e-6,
                               atol=1e-7)
    assert trajectories.jacobian_params is None and trajectories.timing == tc.Timing(0.0, 0.0, 0)


def test_optimize_retries_and_carries_the_deadline(service, optimized):
    # An unavailable answer first, then the real service: as for generate.
    for kind in KINDS:
        stub = (RestStub(service.url, [Reply("unavailable")]) if "rest" in kind
                else GrpcStub(service.grpc_target, [Reply("unavailable")]))
        try:
            result = _use(kind, stub.address, lambda c: c.optimize_goals(
                GOALS, COST, speed_profile=LINEAR, time_budget_ms=30_000, timeout_ms=SLOW_MS,
                **LOOP), retry=FAST_RETRY)
        finally:
            stub.close()
        np.testing.assert_array_equal(result.goals, optimized["rest"].goals)
        assert len(stub.arrivals) == 2, kind
        assert stub.timeout_ms[1] < stub.timeout_ms[0] <= SLOW_MS, stub.timeout_ms


BAD_COSTS = [
    ("negative weight", {"cost": tc.Cost(tracking=tc.TrackingCost([[0.0, 0.0], [1.0, 0.0]],
                                                                  weight=-1.0))},
     "cost.tracking.weight"),
    ("one point", {"cost": tc.Cost(tracking=tc.TrackingCost([[0.0, 0.0]]))},
     "cost.tracking.polyline"),
    ("zero radius", {"cost": tc.Cost(obstacles=tc.ObstacleCost([[1.0, 1.0, 0.0]]))},
     "cost.obstacles.circles[0].radius"),
    ("nan margin", {"cost": tc.Cost(obstacles=tc.ObstacleCost([[1.0, 1.0, 0.5]],
                                                              margin=math.nan))},
     "cost.obstacles.margin"),
    ("steering rate without a profile",
     {"cost": tc.Cost(smoothness=tc.SmoothnessCost(steering_rate_weight=1.0))},
     "cost.smoothness.steering_rate_weight"),
    ("no terms", {"cost": tc.Cost()}, "cost"),
    ("too many steps", {"cost": COST, "speed_profile": LINEAR, "steps": 100_000}, "steps"),
]


@pytest.mark.parametrize("options,field", [b[1:] for b in BAD_COSTS],
                         ids=[b[0] for b in BAD_COSTS])
@pytest.mark.parametrize("kind", KINDS)
def test_a_bad_cost_names_the_field(service, kind, options, field):
    with pytest.raises(tc.InvalidRequest) as info:
        _use(kind, _address(kind, service), lambda c: c.optimize_goals(GOALS, **options))
    assert info.value.field == field, info.value
    assert (info.value.http_status, info.value.grpc_code) in (
        (400, None), (None, grpc.StatusCode.INVALID_ARGUMENT))


@pytest.mark.parametrize("call,field", [
    (lambda c: c.optimize_goals(GOALS, tc.Cost(tracking=tc.TrackingCost([[0.0, 1.0, 2.0]]))),
     "cost.tracking.polyline"),
    (lambda c: c.optimize_goals(GOALS, {"tracking": {}}), "cost"),
    (lambda c: c.generate(GOALS, speed_profile=tc.SpeedProfile("warp", 1.0)),
     "speed_profile.kind"),
    (lambda c: c.vjp(GOALS, np.zeros((3, S, 4)), control_cotangents=np.zeros((3, S, 4)),
                     speed_profile=LINEAR), "control_cotangents"),
], ids=["polyline shape", "cost type", "profile kind", "control cotangent shape"])
def test_what_the_client_cannot_send_is_refused_before_sending(call, field):
    with tc.RestClient("http://127.0.0.1:1") as client:  # nothing listens there
        with pytest.raises(tc.InvalidRequest) as info:
            call(client)
    assert info.value.field == field and info.value.http_status is None


@pytest.mark.parametrize("kind", KINDS)
def test_bad_profile_fields_are_named_by_the_server(service, kind):
    address = _address(kind, service)
    for options, field in [
        ({"speed_profile": tc.SpeedProfile("linear", 1.0)}, "speed_profile.vf"),
        ({"vehicle": tc.Vehicle(max_lateral_accel_mps2=2.0)}, "vehicle.max_lateral_accel"),
        ({"speed_profile": PROFILE, "vehicle": tc.Vehicle(max_steering_rate_rad_s=0.0)},
         "vehicle.max_steering_rate"),
    ]:
        with pytest.raises(tc.InvalidRequest) as info:
            _use(kind, address, lambda c: c.generate(GOALS, num_samples=S, **options))
        assert info.value.field == field, info.value


@pytest.mark.parametrize("kind", KINDS)
def test_vjp_with_control_cotangents_matches_the_planner(service, planner, kind):
    rng = np.random.default_rng(5)
    cot = rng.normal(size=(3, S, 4)).astype(np.float32)
    ccot = rng.normal(size=(3, S, 5)).astype(np.float32)
    expected = planner.vjp(GOALS, cot, control_cotangents=ccot,
                           speed_profile=SpeedProfile("linear", 1.0, 2.0))  # compiles it once
    grads = _use(kind, _address(kind, service), lambda c: c.vjp(
        GOALS, cot, control_cotangents=ccot, speed_profile=LINEAR, timeout_ms=SLOW_MS))
    np.testing.assert_allclose(grads, expected, rtol=1e-5, atol=1e-6)
