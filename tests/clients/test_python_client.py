"""trajgen_client (clients/python) against a real service (tests/transports/harness.py), and
against loopback stubs that script 429 / 503 / 400 ... answers before passing requests through."""

from __future__ import annotations

import asyncio
import filecmp
import itertools
import json
import math
import socket
import subprocess
import sys
import threading
import time
from collections.abc import Callable, Iterable
from concurrent.futures import ThreadPoolExecutor
from http.server import BaseHTTPRequestHandler, ThreadingHTTPServer
from typing import Any, NamedTuple

import grpc
import httpx
import numpy as np
import pytest

import trajgen_client as tc
from trajgen.engine.planner import Planner
from trajgen_client import _core as tc_core
from trajgen_client._proto import generate as client_proto
from trajgen_client._proto.trajgen.v1 import trajgen_pb2 as pb

from ..transports.harness import ServiceThread, make_settings

pytestmark = pytest.mark.timeout(120)

TOKEN = "client-token"
BUCKETS = (8,)  # every request here has 3 goals: one bucket to compile per variant
GOALS = np.array([[5.0, 1.0, 0.2, 0.0, 0.0], [3.0, -2.0, -0.5, 0.3, 0.1],
                  [8.0, 0.5, 0.1, -0.2, 0.0]])
KINDS = ("rest", "async-rest", "grpc", "async-grpc")
CLIENTS: dict[str, type] = {"rest": tc.RestClient, "async-rest": tc.AsyncRestClient,
                            "grpc": tc.GrpcClient, "async-grpc": tc.AsyncGrpcClient}
# Short waits: the stub tests measure Retry-After, not the exponential schedule.
FAST_RETRY = tc.RetryPolicy(max_attempts=4, initial_backoff_s=0.02, max_backoff_s=0.1)


def _use(kind: str, address: str, fn: Callable[[Any], Any], **kwargs: Any) -> Any:
    """`fn(client)` on a fresh client of `kind`; an async client's coroutine is awaited."""
    cls = CLIENTS[kind]
    if not kind.startswith("async"):
        with cls(address, **kwargs) as client:
            return fn(client)

    async def body() -> Any:
        async with cls(address, **kwargs) as client:
            return await fn(client)

    return asyncio.run(body())


def _address(kind: str, service: Any) -> str:
    return service.url if "rest" in kind else service.grpc_target


@pytest.fixture(scope="module")
def planner():
    return Planner.load(buckets=BUCKETS)


@pytest.fixture(scope="module")
def service(planner):
    running = ServiceThread(make_settings(), planner).start()
    running.wait_ready()
    yield running
    running.stop()


@pytest.fixture(scope="module")
def secured(planner):
    running = ServiceThread(make_settings(api_token=TOKEN), planner).start()
    running.wait_ready()
    yield running
    running.stop()


# ------------------------------------------------------------------------------ packaging


def test_committed_generated_code_is_current(tmp_path):
    client_proto.generate(tmp_path)
    for path in sorted(tmp_path.rglob("*.py*")):
        rel = path.relative_to(tmp_path)
        assert filecmp.cmp(path, client_proto.PACKAGE_DIR / rel, shallow=False), \
            f"{rel} is stale: run python -m trajgen_client._proto.generate"


def test_the_client_never_imports_the_server_package():
    code = ("import sys; sys.modules['trajgen'] = None\n"  # any `import trajgen` now fails
            "import trajgen_client as tc\n"
            "tc.RestClient('http://127.0.0.1:1').close(); tc.GrpcClient('127.0.0.1:1').close()\n"
            "print(sorted(m for m in sys.modules if m.split('.')[0] == 'trajgen'))")
    out = subprocess.run([sys.executable, "-c", code], capture_output=True, text=True, timeout=60)
    assert out.returncode == 0, out.stderr
    assert out.stdout.strip() == "['trajgen']", out.stdout  # only the blocker itself


def test_the_client_loads_beside_a_different_copy_of_the_proto():
    # Another version of trajgen/v1/trajgen.proto already in protobuf's default pool (a server
    # package one proto change ahead or behind) must not stop the client from importing.
    code = ("from google.protobuf import descriptor_pb2, descriptor_pool\n"
            "f = descriptor_pb2.FileDescriptorProto(name='trajgen/v1/trajgen.proto',"
            " package='trajgen.v1', syntax='proto3')\n"
            "f.message_type.add(name='Goal')\n"
            "descriptor_pool.Default().Add(f)\n"
            "import trajgen_client._proto.trajgen.v1.trajgen_pb2 as pb\n"
            "print(pb.GenerateRequest(goals=[pb.Goal(x=1.0)]).goals[0].x)")
    out = subprocess.run([sys.executable, "-c", code], capture_output=True, text=True, timeout=60)
    assert out.returncode == 0 and out.stdout.strip() == "1.0", out.stderr


def test_retry_policy_checks_and_schedule():
    with pytest.raises(ValueError, match="max_attempts"):
        tc.RetryPolicy(max_attempts=0)
    with pytest.raises(ValueError, match="jitter"):
        tc.RetryPolicy(jitter=1.0)
    policy = tc.RetryPolicy(initial_backoff_s=0.1, max_backoff_s=0.3, jitter=0.2)
    waits = [policy.backoff_s(k) for k in (1, 2, 3, 4) for _ in range(50)]
    assert 0.08 <= min(waits) and max(waits) <= 0.36  # capped, spread by +-20 %
    assert min(policy.backoff_s(1, retry_after_s=2.0) for _ in range(50)) >= 2.0


# ------------------------------------------------------------------------------ real service


@pytest.mark.parametrize("options", [
    {"num_samples": 8},
    # apart: Jacobians and refinement compiled together take several times longer on a CPU
    {"num_samples": 8, "jacobians": True, "priority": "bulk", "timeout_ms": 30_000},
    {"num_samples": 8, "refine_steps": 1},
], ids=["plain", "jacobians", "refine"])
@pytest.mark.parametrize("kind", KINDS)
def test_generate_matches_the_planner(service, planner, kind, options):
    planner_options = {k: v for k, v in options.items() if k not in ("priority", "timeout_ms")}
    expected = planner.generate(GOALS, **planner_options)  # compiles first; the server shares it
    result = _use(kind, _address(kind, service), lambda c: c.generate(GOALS, **options))
    assert isinstance(result, tc.GenerateResult) and len(result) == len(GOALS)
    np.testing.assert_array_equal(result.params, expected.params)
    assert result.states.shape == (3, 8, 5)
    np.testing.assert_array_equal(result.states, expected.states)
    np.testing.assert_array_equal(result.endpoint_error, expected.endpoint_error)
    for flag in ("in_domain", "feasible", "converged"):
        got = getattr(result, flag)
        assert got.dtype == bool and got.shape == (3,)
        np.testing.assert_array_equal(got, getattr(expected, flag))
    if options.get("jacobians"):
        np.testing.assert_array_equal(result.jacobian_params, expected.jacobian_params)
        np.testing.assert_array_equal(result.jacobian_states, expected.jacobian_states)
    else:
        assert result.jacobian_params is None and result.jacobian_states is None
    assert result.timing.compute_ms >= 0 and result.timing.batch_rows >= 3
    assert result.model == tc.ModelRef(**httpx.get(service.url + "/v1/model").json()["model"])
    assert not result.params.flags.writeable  # frozen results


@pytest.mark.parametrize("kind", KINDS)
def test_vjp_matches_the_planner(service, planner, kind):
    cot = np.random.default_rng(1).normal(size=(len(GOALS), 8, 4)).astype(np.float32)
    expected = planner.vjp(GOALS, cot)
    grads = _use(kind, _address(kind, service), lambda c: c.vjp(GOALS, cot, timeout_ms=30_000))
    assert grads.shape == (3, 5) and grads.dtype == np.float32
    np.testing.assert_allclose(grads, expected, rtol=1e-6)


@pytest.mark.parametrize("kind", KINDS)
def test_model_and_ready(service, kind):
    document = _use(kind, _address(kind, service), lambda c: c.model())
    assert document == httpx.get(service.url + "/v1/model").json()  # gRPC: 4096.0 == 4096
    assert document["limits"]["max_goals_per_request"] == 4096
    assert _use(kind, _address(kind, service), lambda c: c.ready()) is True
    with socket.socket() as s:  # a port nobody listens on
        s.bind(("127.0.0.1", 0))
        port = s.getsockname()[1]
    dead = f"http://127.0.0.1:{port}" if "rest" in kind else f"127.0.0.1:{port}"
    assert _use(kind, dead, lambda c: c.ready(), timeout_s=2) is False


@pytest.mark.parametrize("kind", KINDS)
def test_invalid_input_names_the_field(service, kind):
    address = _address(kind, service)
    nan_theta = [[5.0, 1.0, math.nan]]
    with pytest.raises(tc.InvalidRequest) as info:
        _use(kind, address, lambda c: c.generate(nan_theta, num_samples=8))
    assert info.value.field == "goals[0].theta", info.value
    assert (info.value.http_status, info.value.grpc_code) in (
        (400, None), (None, grpc.StatusCode.INVALID_ARGUMENT))
    with pytest.raises(tc.InvalidRequest) as info:
        _use(kind, address, lambda c: c.generate(GOALS, num_samples=8,
                                                 vehicle=tc.Vehicle(0.0, 0.4)))
    assert info.value.field == "vehicle.wheelbase", info.value
    with pytest.raises(tc.InvalidRequest) as info:  # caught before sending
        _use(kind, address, lambda c: c.generate(np.zeros((2, 2))))
    assert info.value.field == "goals" and info.value.http_status is None


@pytest.mark.parametrize("kind", ("grpc", "async-grpc"))
def test_packed_goals_and_goal_messages_get_the_same_answers(service, planner, kind):
    # The gRPC clients send Generate's goals packed by default; a message a goal on request.
    request = tc_core.generate_operation(
        GOALS, num_samples=8, jacobians=False, refine_steps=0, vehicle=None, speed_profile=None,
        timeout_ms=None, priority=None, default_timeout_s=1.0, packed_goals=True).message(1.0)
    assert not request.goals
    np.testing.assert_array_equal(np.frombuffer(request.goals_float64_le, "<f8").reshape(3, 5),
                                  GOALS)
    assert CLIENTS[kind](service.grpc_target).packed_goals is True
    expected = planner.generate(GOALS, num_samples=8, refine_steps=1)
    errors = []
    for packed in (True, False):
        result = _use(kind, service.grpc_target,
                      lambda c: c.generate(GOALS, num_samples=8, refine_steps=1),
                      packed_goals=packed)
        np.testing.assert_array_equal(result.params, expected.params)
        np.testing.assert_array_equal(result.states, expected.states)
        np.testing.assert_array_equal(result.converged, expected.converged)
        with pytest.raises(tc.InvalidRequest) as info:
            _use(kind, service.grpc_target,
                 lambda c: c.generate([GOALS[0], [5.0, 1.0, 0.2, math.inf, 0.0]], num_samples=8),
                 packed_goals=packed)
        errors.append((info.value.field, str(info.value)))
    assert errors[0] == errors[1] and errors[0][0] == "goals[1].kappa0", errors


def test_rest_without_orjson(service, planner, monkeypatch):
    monkeypatch.setattr(tc_core, "orjson", None)  # the standard library's json instead
    with tc.RestClient(service.url) as client:
        result = client.generate(GOALS, num_samples=8)
        with pytest.raises(tc.InvalidRequest) as info:
            client.generate([[5.0, math.inf, 0.1]], num_samples=8)
    np.testing.assert_array_equal(result.states, planner.generate(GOALS, num_samples=8).states)
    assert info.value.field == "goals[0].y"


@pytest.mark.parametrize("kind", KINDS)
def test_bearer_token(secured, kind):
    address = _address(kind, secured)
    for token in (None, "wrong"):
        with pytest.raises(tc.Unauthenticated):
            _use(kind, address, lambda c: c.generate(GOALS, num_samples=8), token=token)
    result = _use(kind, address, lambda c: c.generate(GOALS, num_samples=8), token=TOKEN)
    assert result.params.shape == (3, 5)
    assert _use(kind, address, lambda c: c.ready()) is True  # probes need no token


# ------------------------------------------------------------------------------ stubs


class Reply(NamedTuple):
    """A stub's canned answer, after `delay_s`; `error` None passes the request through."""

    error: str | None = None  # a key of _HTTP_STATUS / _GRPC_CODE
    retry_after_s: float | None = None
    delay_s: float = 0.0


_HTTP_STATUS = {"overloaded": 429, "unavailable": 503, "invalid": 400, "unauthenticated": 401,
                "deadline": 504}
_GRPC_CODE = {"overloaded": grpc.StatusCode.RESOURCE_EXHAUSTED,
              "unavailable": grpc.StatusCode.UNAVAILABLE,
              "invalid": grpc.StatusCode.INVALID_ARGUMENT,
              "unauthenticated": grpc.StatusCode.UNAUTHENTICATED,
              "deadline": grpc.StatusCode.DEADLINE_EXCEEDED}
BAD_FIELD = "goals[0].x"


class _Stub:
    """What both stubs record: arrival times, the timeout_ms each request carried, and for gRPC
    the deadline it arrived with."""

    def __init__(self, script: Iterable[Reply]) -> None:
        self._script = iter(script)
        self._lock = threading.Lock()
        self.arrivals: list[float] = []
        self.timeout_ms: list[float | None] = []
        self.deadline_s: list[float | None] = []

    def _arrive(self, timeout_ms: float | None, deadline_s: float | None = None) -> Reply:
        with self._lock:
            self.arrivals.append(time.monotonic())
            self.timeout_ms.append(timeout_ms)
            self.deadline_s.append(deadline_s)
            return next(self._script, Reply())


class RestStub(_Stub):
    """A loopback HTTP server: canned problem+json answers (with Retry-After), then a proxy."""

    def __init__(self, upstream: str, script: Iterable[Reply]) -> None:
        super().__init__(script)
        stub = self

        class Handler(BaseHTTPRequestHandler):
            def do_POST(self) -> None:
                stub._handle(self)

            def log_message(self, *args: Any) -> None:
                pass

        self.upstream = upstream
        self.server = ThreadingHTTPServer(("127.0.0.1", 0), Handler)
        self.address = f"http://127.0.0.1:{self.server.server_address[1]}"
        threading.Thread(target=self.server.serve_forever, kwargs={"poll_interval": 0.02},
                         daemon=True).start()

    def _handle(self, h: BaseHTTPRequestHandler) -> None:
        body = h.rfile.read(int(h.headers.get("content-length") or 0))
        reply = self._arrive(json.loads(body).get("timeout_ms"))
        time.sleep(reply.delay_s)
        if reply.error is None:
            forwarded = {k: h.headers[k] for k in ("accept", "content-type", "authorization")
                         if k in h.headers}
            try:
                answer = httpx.post(self.upstream + h.path, content=body, headers=forwarded,
                                    timeout=30)
            except httpx.TransportError:  # the service stopped while this request slept
                return
            status, headers, content = (answer.status_code,
                                        {"content-type": answer.headers["content-type"]},
                                        answer.content)
        else:
            status = _HTTP_STATUS[reply.error]
            headers = {"content-type": "application/problem+json"}
            if reply.retry_after_s is not None:
                headers["retry-after"] = f"{reply.retry_after_s:g}"
            field = BAD_FIELD if reply.error == "invalid" else None
            content = json.dumps({"type": "urn:stub", "title": reply.error, "status": status,
                                  "detail": f"stub {reply.error}", "field": field}).encode()
        try:
            h.send_response(status)
            for key, value in {**headers, "content-length": str(len(content))}.items():
                h.send_header(key, value)
            h.end_headers()
            h.wfile.write(content)
        except (BrokenPipeError, ConnectionResetError):  # the client gave up (deadline tests)
            pass

    def close(self) -> None:
        self.server.shutdown()
        self.server.server_close()


class GrpcStub(_Stub):
    """A loopback gRPC server for TrajectoryService/Generate and OptimizeGoals (raw bytes): canned
    statuses with trajgen-field / retry-after-ms trailing metadata, then a proxy to the real
    service."""

    SERVICE = "trajgen.v1.TrajectoryService"
    REQUESTS = {"Generate": pb.GenerateRequest, "OptimizeGoals": pb.OptimizeGoalsRequest}

    def __init__(self, upstream: str, script: Iterable[Reply]) -> None:
        super().__init__(script)
        self.server = grpc.server(ThreadPoolExecutor(4))
        handler = grpc.method_handlers_generic_handler(self.SERVICE, {
            name: grpc.unary_unary_rpc_method_handler(self._proxy(name))
            for name in self.REQUESTS})
        self.server.add_generic_rpc_handlers((handler,))
        self.address = f"127.0.0.1:{self.server.add_insecure_port('127.0.0.1:0')}"
        self.server.start()
        self.upstream = grpc.insecure_channel(upstream)

    def _proxy(self, name: str) -> Callable[[bytes, grpc.ServicerContext], bytes]:
        method, request_type = f"/{self.SERVICE}/{name}", self.REQUESTS[name]
        return lambda request, context: self._answer(method, request_type, request, context)

    def _answer(self, method: str, request_type: Any, request: bytes,
                context: grpc.ServicerContext) -> bytes:
        message = request_type.FromString(request)
        reply = self._arrive(message.timeout_ms if message.HasField("timeout_ms") else None,
                             context.time_remaining())
        time.sleep(reply.delay_s)
        if reply.error is None:
            auth = [(k, v) for k, v in context.invocation_metadata() if k == "authorization"]
            try:
                return self.upstream.unary_unary(method)(
                    request, timeout=max(0.01, context.time_remaining() or 30), metadata=auth)
            except grpc.RpcError as exc:
                context.abort(exc.code(), exc.details())
        metadata = []
        if reply.error == "invalid":
            metadata.append(("trajgen-field", BAD_FIELD))
        if reply.retry_after_s is not None:
            metadata.append(("retry-after-ms", str(round(reply.retry_after_s * 1e3))))
        context.set_trailing_metadata(tuple(metadata))
        context.abort(_GRPC_CODE[reply.error], f"stub {reply.error}")

    def close(self) -> None:
        self.server.stop(0)
        self.upstream.close()


@pytest.fixture
def stub(service):
    """`stub(kind, script)`: a stub in front of the real service for that kind's transport."""
    made: list[_Stub] = []

    def make(kind: str, script: Iterable[Reply]) -> _Stub:
        cls, upstream = ((RestStub, service.url) if "rest" in kind
                         else (GrpcStub, service.grpc_target))
        made.append(cls(upstream, script))
        return made[-1]

    yield make
    for s in made:
        s.close()


def _retry_after_s(kind: str) -> float:
    return 1.0 if "rest" in kind else 0.4  # REST's Retry-After is whole seconds (RFC 9110)


@pytest.mark.parametrize("kind", KINDS)
def test_retry_honours_retry_after_then_succeeds(stub, planner, kind):
    wait = _retry_after_s(kind)
    s = stub(kind, [Reply("overloaded", wait), Reply("overloaded", wait)])
    result = _use(kind, s.address, lambda c: c.generate(GOALS, num_samples=8), retry=FAST_RETRY)
    np.testing.assert_array_equal(result.states, planner.generate(GOALS, num_samples=8).states)
    assert len(s.arrivals) == 3
    gaps = np.diff(s.arrivals)
    assert (gaps >= wait).all(), gaps  # FAST_RETRY alone would wait 0.02 s, then 0.04 s
    assert (gaps < wait + 0.9).all(), gaps
    assert s.timeout_ms[2] < s.timeout_ms[0] <= 30_000  # each attempt carries what is left


@pytest.mark.parametrize("kind", KINDS)
def test_unavailable_is_retried_with_backoff(stub, kind):
    s = stub(kind, [Reply("unavailable"), Reply("unavailable")])
    result = _use(kind, s.address, lambda c: c.generate(GOALS, num_samples=8), retry=FAST_RETRY)
    assert result.params.shape == (3, 5) and len(s.arrivals) == 3
    gaps = np.diff(s.arrivals)
    assert gaps[0] >= 0.02 * 0.8 and gaps[1] >= 0.04 * 0.8, gaps  # exponential, jitter +-20 %


@pytest.mark.parametrize("kind", KINDS)
def test_gives_up_after_max_attempts(stub, kind):
    s = stub(kind, itertools.repeat(Reply("overloaded", 0.0)))
    retry = tc.RetryPolicy(max_attempts=3, initial_backoff_s=0.01, max_backoff_s=0.01)
    with pytest.raises(tc.Overloaded) as info:
        _use(kind, s.address, lambda c: c.generate(GOALS, num_samples=8), retry=retry)
    assert len(s.arrivals) == 3
    assert info.value.retry_after_s == 0.0
    assert (info.value.http_status, info.value.grpc_code) in (
        (429, None), (None, grpc.StatusCode.RESOURCE_EXHAUSTED))


@pytest.mark.parametrize("kind", KINDS)
def test_never_waits_past_the_deadline(stub, kind):
    s = stub(kind, itertools.repeat(Reply("overloaded", 5.0)))
    start = time.monotonic()
    with pytest.raises(tc.Overloaded) as info:
        _use(kind, s.address, lambda c: c.generate(GOALS, num_samples=8, timeout_ms=2000),
             retry=FAST_RETRY)
    assert time.monotonic() - start < 2.0  # a 5 s wait cannot fit in a 2 s deadline: no wait
    assert len(s.arrivals) == 1 and info.value.retry_after_s == 5.0


@pytest.mark.parametrize("error,exc", [("invalid", tc.InvalidRequest),
                                       ("unauthenticated", tc.Unauthenticated),
                                       ("deadline", tc.DeadlineExceeded)])
@pytest.mark.parametrize("kind", KINDS)
def test_400_401_504_are_not_retried(stub, kind, error, exc):
    s = stub(kind, itertools.repeat(Reply(error)))
    with pytest.raises(exc) as info:
        _use(kind, s.address, lambda c: c.generate(GOALS, num_samples=8), retry=FAST_RETRY)
    assert len(s.arrivals) == 1
    assert info.value.field == (BAD_FIELD if error == "invalid" else None)


@pytest.mark.parametrize("kind", KINDS)
def test_timeout_ms_is_the_request_field_and_the_transport_timeout(stub, kind):
    s = stub(kind, [Reply(), Reply(delay_s=2.0)])  # the second answers (passes through) after 2 s
    started: list[float] = []

    def two_calls(client):
        client.generate(GOALS, num_samples=8)  # opens the connection: 300 ms are not spent on it
        started.append(time.monotonic())
        return client.generate(GOALS, num_samples=8, timeout_ms=300)

    async def two_calls_async(client):
        await client.generate(GOALS, num_samples=8)
        started.append(time.monotonic())
        return await client.generate(GOALS, num_samples=8, timeout_ms=300)

    with pytest.raises(tc.DeadlineExceeded):
        _use(kind, s.address, two_calls_async if kind.startswith("async") else two_calls,
             retry=FAST_RETRY)
    assert 0.29 <= time.monotonic() - started[0] < 1.5  # gave up at the deadline, not after 2 s
    assert len(s.arrivals) == 2, s.arrivals  # a deadline is not retried
    assert 0 < s.timeout_ms[1] <= 300, s.timeout_ms
    if "grpc" in kind:
        assert 0 < s.deadline_s[1] <= 0.31, s.deadline_s  # gRPC rounds deadlines up a little
