"""gRPC against a real grpc.aio server (run_service, loopback, port 0) with the generated stubs."""

from __future__ import annotations

import asyncio
import filecmp
import time

import grpc
import httpx
import numpy as np
import pytest
from grpc_health.v1 import health_pb2, health_pb2_grpc
from grpc_reflection.v1alpha import reflection_pb2, reflection_pb2_grpc

from trajgen.engine.planner import Variant
from trajgen.transports.proto import generate as proto_generate
from trajgen.transports.proto.trajgen.v1 import trajgen_pb2 as pb
from trajgen.transports.proto.trajgen.v1 import trajgen_pb2_grpc as pb_grpc

from .harness import TEST_BUCKETS, ServiceThread, make_settings

pytestmark = pytest.mark.timeout(120)

TOKEN = "grpc-token"
GOALS = np.array([[5.0, 1.0, 0.2, 0.0, 0.0], [3.0, -2.0, -0.5, 0.3, 0.1],
                  [8.0, 0.5, 0.1, -0.2, 0.0]])


def _goals(goals=GOALS):
    return [pb.Goal(x=g[0], y=g[1], theta=g[2], kappa0=g[3], kappa_f=g[4]) for g in goals]


def _call(target, fn, *, token=None):
    """Run `fn(stub, metadata)` on a fresh grpc.aio channel in a fresh event loop."""

    async def body():
        async with grpc.aio.insecure_channel(target) as channel:
            metadata = (("authorization", f"Bearer {token}"),) if token else None
            return await fn(pb_grpc.TrajectoryServiceStub(channel), metadata, channel)

    return asyncio.run(body())


def _unary(service, request, method="Generate", **kwargs):
    async def fn(stub, metadata, channel):
        return await getattr(stub, method)(request, metadata=metadata, timeout=30)

    return _call(service.grpc_target, fn, **kwargs)


def _error(service, request, method="Generate", **kwargs) -> grpc.aio.AioRpcError:
    with pytest.raises(grpc.aio.AioRpcError) as info:
        _unary(service, request, method, **kwargs)
    return info.value


def test_committed_generated_code_is_current(tmp_path):
    proto_generate.generate(tmp_path)
    committed = proto_generate.PACKAGE_DIR
    for path in sorted(tmp_path.rglob("*.py*")):
        rel = path.relative_to(tmp_path)
        assert filecmp.cmp(path, committed / rel, shallow=False), f"{rel} is stale: regenerate"


@pytest.mark.parametrize("options", [
    {"num_samples": 8},
    {"num_samples": 8, "jacobians": True, "refine_steps": 2},
], ids=["plain", "jacobians+refine"])
def test_generate_matches_the_planner_and_rest(service, planner, options):
    expected = planner.generate(GOALS, **options)  # compiles first; the server shares it
    response = _unary(service, pb.GenerateRequest(goals=_goals(), request_id=7, **options))
    assert response.request_id == 7 and len(response.trajectories) == len(GOALS)
    rest = httpx.post(service.url + "/v1/trajectories:generate", json={
        "goals": [dict(zip(("x", "y", "theta", "kappa0", "kappa_f"), map(float, g)))
                  for g in GOALS], **options}).json()
    for i, t in enumerate(response.trajectories):
        p = t.params
        got = [p.kappa0, p.kappa1, p.kappa2, p.kappa3, p.arc_length_m]
        np.testing.assert_array_equal(np.float32(got), expected.params[i])
        st = np.stack([t.states.s_m, t.states.x_m, t.states.y_m, t.states.theta_rad,
                       t.states.kappa_per_m], axis=-1)
        np.testing.assert_array_equal(st, expected.states[i])
        rest_states = rest["trajectories"][i]["states"]
        np.testing.assert_array_equal(np.float32(rest_states["x"]), st[:, 1])
        assert t.converged == bool(expected.converged[i])
        assert t.in_domain == bool(expected.in_domain[i])
        if options.get("jacobians"):
            np.testing.assert_array_equal(np.reshape(t.jacobians.params, (5, 5)),
                                          expected.jacobian_params[i])
            np.testing.assert_array_equal(np.reshape(t.jacobians.states, (8, 4, 5)),
                                          expected.jacobian_states[i])
        else:
            assert not t.HasField("jacobians")


def test_states_as_float32_bytes(service, planner):
    expected = planner.generate(GOALS, num_samples=8)
    response = _unary(service, pb.GenerateRequest(
        goals=_goals(), num_samples=8, states_encoding=pb.STATES_ENCODING_FLOAT32_LE))
    assert response.num_samples == 8
    states = np.frombuffer(response.states_float32_le, "<f4").reshape(len(GOALS), 8, 5)
    np.testing.assert_array_equal(states, expected.states)
    assert not response.trajectories[0].HasField("states")
    bad = _error(service, pb.GenerateRequest(goals=_goals(), states_encoding=7))
    assert bad.code() == grpc.StatusCode.INVALID_ARGUMENT and "states_encoding" in bad.details()


def test_packed_goals_give_the_same_answer_as_goal_messages(service):
    # the same float64 values either way (the message goals are doubles too)
    packed = GOALS.astype("<f8").tobytes()
    for encoding in (pb.STATES_ENCODING_UNSPECIFIED, pb.STATES_ENCODING_FLOAT32_LE):
        by_message = _unary(service, pb.GenerateRequest(goals=_goals(), num_samples=8,
                                                        states_encoding=encoding))
        by_bytes = _unary(service, pb.GenerateRequest(goals_float64_le=packed, num_samples=8,
                                                      states_encoding=encoding))
        by_message.ClearField("timing")
        by_bytes.ClearField("timing")
        assert by_bytes == by_message and len(by_bytes.trajectories) == len(GOALS)


def test_zero_samples_and_default_samples(service):
    none = _unary(service, pb.GenerateRequest(goals=_goals(GOALS[:1]), num_samples=0))
    assert not none.trajectories[0].HasField("states")


def test_vjp_matches_the_planner(service, planner):
    cot = np.random.default_rng(1).normal(size=(len(GOALS), 8, 4)).astype(np.float32)
    expected = planner.vjp(GOALS, cot, refine_steps=1)
    response = _unary(service, pb.ComputeVjpRequest(goals=_goals(), num_samples=8,
                                                    state_cotangents=cot.ravel(), refine_steps=1),
                      "ComputeVjp")
    np.testing.assert_allclose(np.reshape(response.goal_gradients, (-1, 5)), expected, rtol=1e-6)


def test_get_model(service):
    response = _unary(service, pb.GetModelRequest(), "GetModel")
    assert response.model.name
    assert response.info["limits"]["max_goals_per_request"] == 4096
    assert list(response.info["batching"]["bucket_sizes"]) == list(TEST_BUCKETS)
    assert response.info["architecture"]["kernels"] == "native"


GOOD = dict(x=5.0, y=1.0, theta=0.2)
BAD = [
    ("no goals", pb.GenerateRequest(), "goals"),
    ("NaN", pb.GenerateRequest(goals=[pb.Goal(x=float("nan"), y=1, theta=0)]), "goals[0].x"),
    ("inf", pb.GenerateRequest(goals=[pb.Goal(**GOOD), pb.Goal(x=1, y=float("inf"))]),
     "goals[1].y"),
    ("x bounds", pb.GenerateRequest(goals=[pb.Goal(x=5000, y=0, theta=0)]), "goals[0].x"),
    ("theta bounds", pb.GenerateRequest(goals=[pb.Goal(x=5, y=0, theta=4)]), "goals[0].theta"),
    ("too many goals", pb.GenerateRequest(goals=[pb.Goal(**GOOD)] * 4097), "goals"),
    ("num_samples", pb.GenerateRequest(goals=[pb.Goal(**GOOD)], num_samples=1001), "num_samples"),
    ("num_samples one", pb.GenerateRequest(goals=[pb.Goal(**GOOD)], num_samples=1),
     "num_samples"),
    ("refine_steps", pb.GenerateRequest(goals=[pb.Goal(**GOOD)], refine_steps=-1), "refine_steps"),
    ("wheelbase", pb.GenerateRequest(goals=[pb.Goal(**GOOD)], vehicle=pb.Vehicle(
        wheelbase_m=0, max_steering_angle_rad=0.4)), "vehicle.wheelbase"),
    ("priority", pb.GenerateRequest(goals=[pb.Goal(**GOOD)], priority=9), "priority"),
    ("timeout", pb.GenerateRequest(goals=[pb.Goal(**GOOD)], timeout_ms=-5), "timeout_ms"),
    ("packed, not whole goals", pb.GenerateRequest(goals_float64_le=bytes(44)),
     "goals_float64_le"),
    ("packed and messages", pb.GenerateRequest(goals=[pb.Goal(**GOOD)],
                                               goals_float64_le=np.zeros(5).tobytes()),
     "goals_float64_le"),
    ("packed, too many goals", pb.GenerateRequest(
        goals_float64_le=np.tile([5.0, 1.0, 0.2, 0, 0], 4097).astype("<f8").tobytes()),
     "goals_float64_le"),
    ("packed NaN", pb.GenerateRequest(
        goals_float64_le=np.array([[5, 1, 0.2, 0, 0], [5, 1, np.nan, 0, 0]], "<f8").tobytes()),
     "goals[1].theta"),
    ("packed bounds", pb.GenerateRequest(
        goals_float64_le=np.array([[5, 1, 0.2, 0, 50]], "<f8").tobytes()), "goals[0].kappa_f"),
]


@pytest.mark.parametrize("request_,field", [b[1:] for b in BAD], ids=[b[0] for b in BAD])
def test_bad_input_is_invalid_argument_naming_the_field(service, request_, field):
    error = _error(service, request_)
    assert error.code() == grpc.StatusCode.INVALID_ARGUMENT
    assert field in error.details()
    assert ("trajgen-field", field) in tuple(error.trailing_metadata())
    ok = _unary(service, pb.GenerateRequest(goals=[pb.Goal(**GOOD)], num_samples=8))
    assert len(ok.trajectories) == 1  # still serving


def test_bad_vjp_is_invalid_argument(service):
    error = _error(service, pb.ComputeVjpRequest(goals=_goals(), num_samples=8,
                                                 state_cotangents=[0.0] * 10), "ComputeVjp")
    assert error.code() == grpc.StatusCode.INVALID_ARGUMENT
    assert "state_cotangents" in error.details()


def test_stream_keeps_order_over_1000_messages(service):
    rng = np.random.default_rng(2)
    xs = rng.uniform(2, 9, 1000)

    async def fn(stub, metadata, channel):
        async def requests():
            for i, x in enumerate(xs):
                yield pb.GenerateRequest(goals=[pb.Goal(x=x, y=0.5, theta=0.1)], num_samples=8,
                                         request_id=i)

        return [r async for r in stub.GenerateStream(requests(), timeout=60)]

    answers = _call(service.grpc_target, fn)
    assert [a.request_id for a in answers] == list(range(1000))
    ends = np.array([a.trajectories[0].states.x_m[-1] for a in answers])
    np.testing.assert_allclose(ends, xs, atol=0.05)  # each answer is for its own goal


def test_health_and_reflection(service):
    async def fn(stub, metadata, channel):
        health = health_pb2_grpc.HealthStub(channel)
        checks = [await health.Check(health_pb2.HealthCheckRequest(service=name))
                  for name in ("", "trajgen.v1.TrajectoryService")]
        refl = reflection_pb2_grpc.ServerReflectionStub(channel)

        async def ask():
            yield reflection_pb2.ServerReflectionRequest(list_services="")

        listed = [r async for r in refl.ServerReflectionInfo(ask())]
        return checks, listed

    checks, listed = _call(service.grpc_target, fn)
    assert all(c.status == health_pb2.HealthCheckResponse.SERVING for c in checks)
    names = {s.name for s in listed[0].list_services_response.service}
    assert {"trajgen.v1.TrajectoryService", "grpc.health.v1.Health"} <= names


def test_deadline_exceeded(service):
    # an uncompiled variant compiles for longer than the 50 ms gRPC deadline (see test_rest.py)
    async def fn(stub, metadata, channel):
        return await stub.Generate(pb.GenerateRequest(goals=_goals(GOALS[:1]), num_samples=6),
                                   timeout=0.05)

    with pytest.raises(grpc.aio.AioRpcError) as info:
        _call(service.grpc_target, fn)
    assert info.value.code() == grpc.StatusCode.DEADLINE_EXCEEDED
    error = _error(service, pb.GenerateRequest(goals=_goals(GOALS[:1]), num_samples=7,
                                               timeout_ms=50))
    assert error.code() == grpc.StatusCode.DEADLINE_EXCEEDED  # timeout_ms: the server's verdict


def test_auth_and_overload(planner):
    settings = make_settings(api_token=TOKEN, batcher={"max_queue_rows": 64, "max_delay_s": 0.0})
    running = ServiceThread(settings, planner).start()
    try:
        running.wait_ready()
        request = pb.GenerateRequest(goals=_goals(), num_samples=8)
        assert _error(running, request).code() == grpc.StatusCode.UNAUTHENTICATED
        assert _error(running, request, token="wrong").code() == grpc.StatusCode.UNAUTHENTICATED
        assert len(_unary(running, request, token=TOKEN).trajectories) == 3
        goals = _goals(np.tile(GOALS, (20, 1)))  # 60 rows of a 64-row queue

        async def storm(stub, metadata, channel):
            calls = [stub.Generate(pb.GenerateRequest(goals=goals, num_samples=8,
                                                      priority=pb.PRIORITY_BULK),
                                   metadata=metadata, timeout=30) for _ in range(24)]
            return await asyncio.gather(*calls, return_exceptions=True)

        results = _call(running.grpc_target, storm, token=TOKEN)
        errors = [r for r in results if isinstance(r, Exception)]
        assert errors and len(errors) < len(results)
        assert {e.code() for e in errors} == {grpc.StatusCode.RESOURCE_EXHAUSTED}
        assert any(k == "retry-after-ms" for k, _ in errors[0].trailing_metadata())
    finally:
        running.stop()


def test_health_not_serving_until_warm_up_completes(planner):
    running = ServiceThread(make_settings(), planner,
                            warmup_variants=(Variant(num_samples=10),)).start()

    async def check(stub, metadata, channel):
        health = health_pb2_grpc.HealthStub(channel)
        return (await health.Check(health_pb2.HealthCheckRequest())).status

    try:
        assert _call(running.grpc_target, check) == health_pb2.HealthCheckResponse.NOT_SERVING
        error = _error(running, pb.GenerateRequest(goals=_goals(), num_samples=8))
        assert error.code() == grpc.StatusCode.UNAVAILABLE
        running.wait_ready()
        assert _call(running.grpc_target, check) == health_pb2.HealthCheckResponse.SERVING
    finally:
        running.stop()


def test_cancelled_call_frees_its_queued_work(planner):
    # A long batching delay keeps the request queued; cancelling the call must withdraw it.
    running = ServiceThread(make_settings(batcher={"max_delay_s": 5.0}), planner).start()
    try:
        running.wait_ready()

        async def fn(stub, metadata, channel):
            call = stub.Generate(pb.GenerateRequest(goals=_goals(), num_samples=8), timeout=30)
            for _ in range(200):
                if httpx.get(running.url + "/healthz").json()["queued_rows"] == len(GOALS):
                    break
                await asyncio.sleep(0.01)
            else:
                raise AssertionError("the request never reached the queue")
            call.cancel()
            with pytest.raises(asyncio.CancelledError):
                await call

        _call(running.grpc_target, fn)
        for _ in range(200):
            if running.engine.batcher.stats().cancelled == 1:
                break
            time.sleep(0.01)
        stats = running.engine.batcher.stats()
        assert stats.cancelled == 1 and stats.queued_rows == 0 and stats.batches == 0, stats
    finally:
        running.stop()


def test_in_flight_bound_refuses_and_counts():
    from prometheus_client import CollectorRegistry, Counter

    from trajgen.errors import Overloaded
    from trajgen.transports.grpc_server import _InFlight

    refused = Counter("refused", "test", registry=CollectorRegistry())
    bound = _InFlight(1, refused)
    with bound:
        with pytest.raises(Overloaded) as info:
            with bound:
                pass
        assert info.value.retry_after_s > 0
    with bound:  # the slot came back
        pass
    assert refused._value.get() == 1 and bound.count == 0
