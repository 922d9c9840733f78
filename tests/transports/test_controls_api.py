"""Speed profiles, control cotangents and goal optimisation on both transports (a real service on
loopback ports): round trips, parity with the Planner, and bad fields named the same way."""

from __future__ import annotations

import asyncio

import grpc
import httpx
import numpy as np
import pytest

from trajgen.engine import optimize as opt
from trajgen.engine.controls import SpeedProfile
from trajgen.transports.errors import PROBLEM_CONTENT_TYPE
from trajgen.transports.proto.trajgen.v1 import trajgen_pb2 as pb
from trajgen.transports.proto.trajgen.v1 import trajgen_pb2_grpc as pb_grpc


pytestmark = pytest.mark.timeout(300)

NAMES = ("x", "y", "theta", "kappa0", "kappa_f")
GOALS = np.array([[5.0, 1.0, 0.2, 0.0, 0.0], [3.0, -2.0, -0.5, 0.3, 0.0],
                  [8.0, 0.5, 0.1, -0.2, 0.0]])
PROFILE_JSON = {"kind": "trapezoidal", "v0": 0.0, "vf": 1.0, "a_max": 1.5, "v_max": 3.0}
PROFILE = SpeedProfile("trapezoidal", 0.0, 1.0, 1.5, 3.0)
PROFILE_PB = pb.SpeedProfile(kind=pb.SPEED_PROFILE_KIND_TRAPEZOIDAL, v0_mps=0.0, vf_mps=1.0,
                             a_max_mps2=1.5, v_max_mps=3.0)
# Limits that the faster goals exceed: both flags and both transports get exercised.
LIMITS = {"max_steering_rate": 0.3, "max_lateral_accel": 1.0}
VEHICLE_PB = pb.Vehicle(wheelbase_m=0.33, max_steering_angle_rad=0.4189,
                        max_steering_rate_rad_s=0.3, max_lateral_accel_mps2=1.0)
CONTROL_NAMES = ("t", "v", "a", "delta", "delta_rate")
PB_CONTROL_NAMES = ("t_s", "v_mps", "a_mps2", "delta_rad", "delta_rate_rad_s")
LIMIT_NAMES = {0: None, 1: "steering_rate", 2: "lateral_accel", 3: "longitudinal_accel"}

COST_JSON = {
    "tracking": {"polyline": [{"x": 0.0, "y": 0.5}, {"x": 10.0, "y": 0.5}], "weight": 1.0},
    "obstacles": {"circles": [{"x": 4.0, "y": 1.4, "radius": 0.4}], "margin": 0.2, "weight": 2.0},
    "smoothness": {"curvature_weight": 0.2, "steering_rate_weight": 0.05},
    "preferred_goal": {"x": 6.0, "y": 0.5, "theta": 0.0, "weight": 0.1},
}
COST_PB = pb.GoalCost(
    tracking=pb.TrackingCost(polyline=[pb.Point(x=0.0, y=0.5), pb.Point(x=10.0, y=0.5)],
                             weight=1.0),
    obstacles=pb.ObstacleCost(circles=[pb.Circle(x=4.0, y=1.4, radius=0.4)], margin=0.2,
                              weight=2.0),
    smoothness=pb.SmoothnessCost(curvature_weight=0.2, steering_rate_weight=0.05),
    preferred_goal=pb.PreferredGoalCost(x=6.0, y=0.5, theta=0.0, weight=0.1))
LINEAR_JSON = {"kind": "linear", "v0": 1.0, "vf": 2.0}
LINEAR_PB = pb.SpeedProfile(kind=pb.SPEED_PROFILE_KIND_LINEAR, v0_mps=1.0, vf_mps=2.0)


def _goals_json(goals=GOALS):
    return [dict(zip(NAMES, map(float, g))) for g in goals]


def _goals_pb(goals=GOALS):
    return [pb.Goal(**dict(zip(NAMES, map(float, g)))) for g in goals]


def _grpc(service, method, request):
    async def body():
        async with grpc.aio.insecure_channel(service.grpc_target) as channel:
            return await getattr(pb_grpc.TrajectoryServiceStub(channel), method)(request,
                                                                                timeout=120)

    return asyncio.run(body())


def _grpc_error(service, method, request) -> grpc.aio.AioRpcError:
    with pytest.raises(grpc.aio.AioRpcError) as info:
        _grpc(service, method, request)
    return info.value


def _post(service, path, body):
    return httpx.post(service.url + path, json=body, timeout=120)


def _problem(response, field):
    assert response.status_code == 400, response.text
    assert response.headers["content-type"].startswith(PROBLEM_CONTENT_TYPE)
    assert response.json()["field"] == field, response.json()


def test_generate_with_a_speed_profile_matches_the_planner_on_both_transports(service, planner):
    expected = planner.generate(GOALS, num_samples=8, speed_profile=PROFILE, **LIMITS)
    assert not expected.profile_feasible.all()  # the limits bite somewhere: flags are exercised
    rest = _post(service, "/v1/trajectories:generate",
                 {"goals": _goals_json(), "num_samples": 8, "speed_profile": PROFILE_JSON,
                  "vehicle": LIMITS})
    assert rest.status_code == 200, rest.text
    rpc = _grpc(service, "Generate", pb.GenerateRequest(
        goals=_goals_pb(), num_samples=8, speed_profile=PROFILE_PB, vehicle=VEHICLE_PB))
    for i, (t, m) in enumerate(zip(rest.json()["trajectories"], rpc.trajectories)):
        got = np.stack([t["controls"][k] for k in CONTROL_NAMES], axis=-1)
        np.testing.assert_allclose(got, expected.controls[i], rtol=1e-6, atol=1e-7)
        got_pb = np.stack([getattr(m.controls, k) for k in PB_CONTROL_NAMES], axis=-1)
        np.testing.assert_array_equal(got_pb, expected.controls[i])
        code = int(expected.limit_violated[i])
        assert t["profile_feasible"] == m.profile_feasible == bool(expected.profile_feasible[i])
        assert t["limit_violated"] == LIMIT_NAMES[code] and m.limit_violated == code
        if code:
            assert t["violation_arc_length"] == pytest.approx(expected.violation_arc_length[i])
            assert m.violation_arc_length_m == np.float32(expected.violation_arc_length[i])
        else:
            assert t["violation_arc_length"] is None and not m.HasField("violation_arc_length_m")
    # float32 bytes: controls beside the states
    packed = _grpc(service, "Generate", pb.GenerateRequest(
        goals=_goals_pb(), num_samples=8, speed_profile=PROFILE_PB, vehicle=VEHICLE_PB,
        states_encoding=pb.STATES_ENCODING_FLOAT32_LE))
    controls = np.frombuffer(packed.controls_float32_le, "<f4").reshape(len(GOALS), 8, 5)
    np.testing.assert_array_equal(controls, expected.controls)
    assert not packed.trajectories[0].HasField("controls")
    # without a profile nothing changes
    plain = _post(service, "/v1/trajectories:generate", {"goals": _goals_json(), "num_samples": 8})
    assert plain.json()["trajectories"][0]["controls"] is None
    assert not _grpc(service, "Generate", pb.GenerateRequest(
        goals=_goals_pb(), num_samples=8)).trajectories[0].HasField("profile_feasible")


def test_vjp_with_control_cotangents_on_both_transports(service, planner):
    rng = np.random.default_rng(5)
    cot = rng.normal(size=(len(GOALS), 8, 4)).astype(np.float32)
    ccot = rng.normal(size=(len(GOALS), 8, 5)).astype(np.float32)
    expected = planner.vjp(GOALS, cot, control_cotangents=ccot,
                           speed_profile=SpeedProfile("linear", 1.0, 2.0))
    rest = _post(service, "/v1/trajectories:vjp", {
        "goals": _goals_json(), "state_cotangents": cot.tolist(),
        "control_cotangents": ccot.tolist(), "speed_profile": LINEAR_JSON})
    assert rest.status_code == 200, rest.text
    np.testing.assert_allclose(rest.json()["goal_gradients"], expected, rtol=1e-5, atol=1e-6)
    rpc = _grpc(service, "ComputeVjp", pb.ComputeVjpRequest(
        goals=_goals_pb(), num_samples=8, state_cotangents=cot.ravel(),
        control_cotangents=ccot.ravel(), speed_profile=LINEAR_PB))
    np.testing.assert_allclose(np.reshape(rpc.goal_gradients, (-1, 5)), expected, rtol=1e-5,
                               atol=1e-6)
    _problem(_post(service, "/v1/trajectories:vjp", {
        "goals": _goals_json(), "state_cotangents": cot.tolist(),
        "control_cotangents": ccot.tolist()}), "control_cotangents")
    error = _grpc_error(service, "ComputeVjp", pb.ComputeVjpRequest(
        goals=_goals_pb(), num_samples=8, state_cotangents=cot.ravel(),
        control_cotangents=ccot.ravel()[:-1], speed_profile=LINEAR_PB))
    assert error.code() == grpc.StatusCode.INVALID_ARGUMENT
    assert ("trajgen-field", "control_cotangents") in tuple(error.trailing_metadata())


BAD_PROFILES = [
    ("linear without vf", {"speed_profile": {"kind": "linear", "v0": 1.0}},
     pb.GenerateRequest(speed_profile=pb.SpeedProfile(kind=pb.SPEED_PROFILE_KIND_LINEAR,
                                                      v0_mps=1.0)), "speed_profile.vf"),
    ("unknown kind", {"speed_profile": {"kind": "warp", "v0": 1.0}},
     pb.GenerateRequest(speed_profile=pb.SpeedProfile(kind=0, v0_mps=1.0)), "speed_profile.kind"),
    ("negative speed", {"speed_profile": {"kind": "constant", "v0": -1.0}},
     pb.GenerateRequest(speed_profile=pb.SpeedProfile(kind=pb.SPEED_PROFILE_KIND_CONSTANT,
                                                      v0_mps=-1.0)), "speed_profile.v0"),
    ("trapezoid without a_max", {"speed_profile": {"kind": "trapezoidal", "v0": 1.0}},
     pb.GenerateRequest(speed_profile=pb.SpeedProfile(kind=pb.SPEED_PROFILE_KIND_TRAPEZOIDAL,
                                                      v0_mps=1.0)), "speed_profile.a_max"),
    ("v_max below v0", {"speed_profile": {**PROFILE_JSON, "v0": 4.0}},
     pb.GenerateRequest(speed_profile=pb.SpeedProfile(
         kind=pb.SPEED_PROFILE_KIND_TRAPEZOIDAL, v0_mps=4.0, vf_mps=1.0, a_max_mps2=1.5,
         v_max_mps=3.0)), "speed_profile.v_max"),
    ("steering rate", {"speed_profile": PROFILE_JSON, "vehicle": {"max_steering_rate": 0.0}},
     pb.GenerateRequest(speed_profile=PROFILE_PB, vehicle=pb.Vehicle(
         wheelbase_m=0.33, max_steering_angle_rad=0.4, max_steering_rate_rad_s=0.0)),
     "vehicle.max_steering_rate"),
    ("limit without a profile", {"vehicle": {"max_lateral_accel": 2.0}},
     pb.GenerateRequest(vehicle=pb.Vehicle(wheelbase_m=0.33, max_steering_angle_rad=0.4,
                                           max_lateral_accel_mps2=2.0)),
     "vehicle.max_lateral_accel"),
]


@pytest.mark.parametrize("body,message,field", [b[1:] for b in BAD_PROFILES],
                         ids=[b[0] for b in BAD_PROFILES])
def test_bad_profiles_are_rejected_naming_the_field(service, body, message, field):
    _problem(_post(service, "/v1/trajectories:generate",
                   {"goals": _goals_json(), "num_samples": 8, **body}), field)
    message.goals.extend(_goals_pb())
    message.num_samples = 8
    error = _grpc_error(service, "Generate", message)
    assert error.code() == grpc.StatusCode.INVALID_ARGUMENT
    assert ("trajgen-field", field) in tuple(error.trailing_metadata())


def test_optimize_route_and_rpc_lower_the_cost_and_agree(service, planner):
    body = {"goals": _goals_json(), "num_samples": 12, "speed_profile": LINEAR_JSON,
            "cost": COST_JSON, "steps": 15, "step_size": 0.1, "time_budget_ms": 30_000}
    rest = _post(service, "/v1/goals:optimize", body)
    assert rest.status_code == 200, rest.text
    data = rest.json()
    history = np.array(data["cost_history"])
    assert history.shape == (16, len(GOALS)) and data["steps"] == 15
    assert data["stopped"] == "steps"
    final = np.array(data["final_cost"])
    assert (final < history[0]).all() and data["best_index"] == int(np.argmin(final))
    assert set(data["final_terms"]) == set(opt.TERM_NAMES)
    assert len(data["trajectories"]) == len(GOALS)
    assert data["trajectories"][0]["controls"] is not None
    improved = np.array([[g[k] for k in NAMES] for g in data["goals"]])
    np.testing.assert_array_equal(improved[:, 3:], GOALS[:, 3:].astype(np.float32))
    rpc = _grpc(service, "OptimizeGoals", pb.OptimizeGoalsRequest(
        goals=_goals_pb(), num_samples=12, speed_profile=LINEAR_PB, cost=COST_PB, steps=15,
        step_size=0.1, time_budget_ms=30_000))
    assert rpc.steps == 15 and rpc.stopped == pb.OPTIMIZE_STOP_STEPS and rpc.num_samples == 12
    np.testing.assert_allclose(np.reshape(rpc.cost_history, (16, -1)), history, rtol=1e-5)
    got = np.array([[g.x, g.y, g.theta, g.kappa0, g.kappa_f] for g in rpc.goals])
    np.testing.assert_allclose(got, improved, rtol=1e-6, atol=1e-6)
    assert len(rpc.trajectories) == len(GOALS) and len(rpc.trajectories[0].controls.v_mps) == 12
    np.testing.assert_allclose(rpc.final_terms.tracking, data["final_terms"]["tracking"],
                               rtol=1e-5, atol=1e-7)


BAD_COSTS = [
    ("no terms", {"cost": {}}, pb.OptimizeGoalsRequest(cost=pb.GoalCost()), "cost"),
    ("one point", {"cost": {"tracking": {"polyline": [{"x": 0.0, "y": 0.0}]}}},
     pb.OptimizeGoalsRequest(cost=pb.GoalCost(tracking=pb.TrackingCost(
         polyline=[pb.Point(x=0.0, y=0.0)]))), "cost.tracking.polyline"),
    ("negative weight", {"cost": {**COST_JSON, "tracking": {**COST_JSON["tracking"],
                                                            "weight": -1.0}}},
     pb.OptimizeGoalsRequest(cost=pb.GoalCost(tracking=pb.TrackingCost(
         polyline=[pb.Point(x=0.0, y=0.0), pb.Point(x=1.0, y=0.0)], weight=-1.0))),
     "cost.tracking.weight"),
    ("zero radius", {"cost": {"obstacles": {"circles": [{"x": 1.0, "y": 1.0, "radius": 0.0}]}}},
     pb.OptimizeGoalsRequest(cost=pb.GoalCost(obstacles=pb.ObstacleCost(
         circles=[pb.Circle(x=1.0, y=1.0, radius=0.0)]))), "cost.obstacles.circles[0].radius"),
    ("steering rate without a profile",
     {"cost": {"smoothness": {"steering_rate_weight": 1.0}}},
     pb.OptimizeGoalsRequest(cost=pb.GoalCost(smoothness=pb.SmoothnessCost(
         steering_rate_weight=1.0))), "cost.smoothness.steering_rate_weight"),
    ("too many steps", {"cost": COST_JSON, "speed_profile": LINEAR_JSON, "steps": 100_000},
     pb.OptimizeGoalsRequest(cost=COST_PB, speed_profile=LINEAR_PB, steps=100_000), "steps"),
    ("time budget", {"cost": COST_JSON, "speed_profile": LINEAR_JSON, "time_budget_ms": 1e9},
     pb.OptimizeGoalsRequest(cost=COST_PB, speed_profile=LINEAR_PB, time_budget_ms=1e9),
     "time_budget_ms"),
]


@pytest.mark.parametrize("body,message,field", [b[1:] for b in BAD_COSTS],
                         ids=[b[0] for b in BAD_COSTS])
def test_bad_cost_specifications_are_rejected_naming_the_field(service, body, message, field):
    _problem(_post(service, "/v1/goals:optimize", {"goals": _goals_json(), **body}), field)
    message.goals.extend(_goals_pb())
    error = _grpc_error(service, "OptimizeGoals", message)
    assert error.code() == grpc.StatusCode.INVALID_ARGUMENT
    assert ("trajgen-field", field) in tuple(error.trailing_metadata())


def test_model_reports_the_new_limits_and_openapi_documents_them(service):
    limits = httpx.get(service.url + "/v1/model").json()["limits"]
    assert limits["speed_profile_kinds"] == ["constant", "trapezoidal", "linear"]
    assert limits["optimize"]["max_steps"] >= 1
    spec = httpx.get(service.url + "/openapi.json").json()
    assert "/v1/goals:optimize" in spec["paths"]
    props = spec["components"]["schemas"]["SpeedProfile"]["properties"]
    assert all(props[k].get("description") for k in ("kind", "v0", "vf", "a_max", "v_max"))
