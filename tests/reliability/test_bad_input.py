"""Bad input at scale: every malformed request class of the transport tests, many at once and
mixed with good requests, HTTP-level garbage, and fuzzed protobuf bytes on every gRPC method
(sent raw, so they reach the server's parser). Never a 5xx, never a crash; good requests in the
same storm succeed."""

from __future__ import annotations

import asyncio
import json
import random
import socket

import grpc
import httpx
import pytest
from google.protobuf.message import DecodeError
from hypothesis import HealthCheck, given, seed, settings
from hypothesis import strategies as st

from trajgen.transports.proto.trajgen.v1 import trajgen_pb2 as pb

from ..transports.test_grpc import BAD as GRPC_BAD
from ..transports.test_rest import BAD_INPUTS as REST_BAD
from . import load
from .server import SmallServer

pytestmark = pytest.mark.timeout(180)

COPIES = 8  # of each malformed request, all in flight together with the good ones
SERVICE = pb.DESCRIPTOR.services_by_name["TrajectoryService"]
# gRPC codes that mean "the server broke" (the 5xx of gRPC).
BROKEN = {grpc.StatusCode.INTERNAL, grpc.StatusCode.UNKNOWN, grpc.StatusCode.DATA_LOSS,
          grpc.StatusCode.UNIMPLEMENTED}


@pytest.fixture(scope="module")
def server():
    with SmallServer() as running:
        yield running


def _rest_raw(body) -> bytes:
    if isinstance(body, str):
        return load.post_json(load.GENERATE_PATH, body.encode())
    return load.post_json(load.GENERATE_PATH, json.dumps(body).encode())


def test_every_malformed_class_many_at_once_is_400_and_good_ones_pass(server):
    good = load.goal_rows(3)

    async def storm():
        pool = load.HttpPool(server.http_port)
        channel = load.grpc_channel(server.grpc_target)
        calls = []
        for name, body, field in REST_BAD:
            calls += [("rest", name, field, load.rest_caller(pool, _rest_raw(body)))] * COPIES
        for name, message, field in GRPC_BAD:
            calls += [("grpc", name, field, load.grpc_caller(
                channel, message.SerializeToString()))] * COPIES
        calls += [("rest", "good", None, load.rest_caller(pool, load.post_json(
            load.GENERATE_PATH, load.rest_body(good, num_samples=8))))] * 100
        calls += [("grpc", "good", None, load.grpc_caller(channel, load.grpc_request(
            good, num_samples=8).SerializeToString()))] * 100
        random.Random(5).shuffle(calls)
        try:
            outcomes = await asyncio.gather(*(call() for *_, call in calls))
        finally:
            await pool.close()
            await channel.close()
        return [(t, name, field, o) for (t, name, field, _), o in zip(calls, outcomes)]

    results = asyncio.run(storm())
    for transport, name, field, outcome in results:
        if name == "good":
            assert outcome.code in ("200", "OK"), outcome
        elif transport == "rest":
            assert outcome.code == "400", (name, outcome)
        else:
            assert outcome.code == "INVALID_ARGUMENT" and field in outcome.detail, (name, outcome)
    load.report("bad input at scale (classes)",
                offered=f"{len(REST_BAD)} REST + {len(GRPC_BAD)} gRPC malformed classes x {COPIES}, "
                        "with 100 + 100 good requests, all at once",
                codes=load.count_codes([o for *_, o in results]))


HTTP_GARBAGE = [
    b"GARBAGE\r\n\r\n",
    b"POST /v1/trajectories:generate HTTP/1.1\r\nhost: x\r\ncontent-length: abc\r\n\r\n{}",
    b"POST /v1/trajectories:generate HTTP/1.1\r\nhost: x\r\ncontent-length: -5\r\n\r\n{}",
    b"POST /v1/trajectories:generate HTTP/1.1\r\nhost: x\r\ntransfer-encoding: chunked\r\n\r\n"
    b"zz\r\n{}\r\n0\r\n\r\n",
    b"POST /v1/trajectories:generate HTTP/1.1\r\nhost: x\r\nx-long: " + b"a" * 200_000
    + b"\r\n\r\n",
    b"GET /" + b"a" * 100_000 + b" HTTP/1.1\r\nhost: x\r\n\r\n",
    b"\x16\x03\x01\x00\xa5\x01\x00\x00\xa1\x03\x03" + bytes(range(64)),  # a TLS hello
    b"PRI * HTTP/2.0\r\n\r\nSM\r\n\r\n" + bytes(100),  # an HTTP/2 preface on the REST port
]
JSON_GARBAGE = ["[" * 100_000 + "]" * 100_000, '{"goals": ' + "[" * 50_000 + "]" * 50_000 + "}",
                '{"goals": [{"x": 1' + "0" * 5000 + ', "y": 0, "theta": 0}]}',
                '{"goals": [{"x": 1, "y": 0, "theta": 0}]}\x00', "\ufeff{}", "null", "1e999",
                '{"goals": [{"x": 1, "y": 0, "theta": 0, "\\ud800": 1}]}']


def test_http_level_garbage_never_breaks_the_server(server):
    for raw in HTTP_GARBAGE:
        with socket.create_connection(("127.0.0.1", server.http_port), timeout=10) as sock:
            sock.sendall(raw)
            sock.shutdown(socket.SHUT_WR)
            answer = b""
            try:
                while chunk := sock.recv(65536):
                    answer += chunk
            except (ConnectionResetError, TimeoutError):
                pass
            if answer:  # an answer, if any, is a 4xx
                status = int(answer.split(b" ", 2)[1])
                assert 400 <= status < 500, (raw[:40], answer[:100])
    with httpx.Client(base_url=server.url, timeout=30) as client:
        for body in JSON_GARBAGE:
            for content_type in ("application/json", "text/plain"):
                response = client.post(load.GENERATE_PATH, content=body.encode("utf-8", "replace"),
                                       headers={"content-type": content_type})
                assert response.status_code == 400, (body[:40], response.text)
                assert response.headers["content-type"].startswith("application/problem+json")
        ok = client.post(load.GENERATE_PATH, json=load.rest_body(load.goal_rows(2), num_samples=8))
        assert ok.status_code == 200


# ------------------------------------------------------------------------------------ gRPC fuzz

# Fields of the requests the fuzz may leave as drawn; any other field set by a mutation is
# cleared, and valid values of the variant fields are pinned to the warm variant: a new variant
# compiles for seconds, which would turn a fuzz run into a compile benchmark. Invalid values stay.
KEEP_FIELDS = {"goals", "num_samples", "jacobians", "refine_steps", "timeout_ms", "priority",
               "request_id", "states_encoding", "state_cotangents", "vehicle"}
FUZZED_METHODS = ("Generate", "GenerateStream", "ComputeVjp", "GetModel")
FUZZ_CASES = 300  # per method, fixed seed


def _keep_warm(message):
    for descriptor, _ in message.ListFields():
        if descriptor.name not in KEEP_FIELDS:
            message.ClearField(descriptor.name)
    if hasattr(message, "jacobians"):
        message.jacobians = False
    if hasattr(message, "refine_steps") and 0 < message.refine_steps <= 10:
        message.refine_steps = 0
    if hasattr(message, "num_samples") and message.num_samples in {0, *range(2, 1001)}:
        message.num_samples = 8
    if isinstance(message, pb.GenerateRequest) and not message.HasField("num_samples"):
        message.num_samples = 8
    if hasattr(message, "vehicle") and message.HasField("vehicle"):
        message.ClearField("vehicle")
    return message


def _seeds() -> dict[str, bytes]:
    goals = load.goal_rows(3)
    generate = load.grpc_request(goals, num_samples=8, timeout_ms=5000, request_id=9)
    vjp = pb.ComputeVjpRequest(goals=generate.goals, num_samples=8,
                               state_cotangents=[0.1] * (3 * 8 * 4))
    return {"Generate": generate.SerializeToString(), "GenerateStream":
            generate.SerializeToString(), "ComputeVjp": vjp.SerializeToString(),
            "GetModel": pb.GetModelRequest().SerializeToString()}


def _mutate(data: bytes, edits: list[tuple[int, int, int]]) -> bytes:
    out = bytearray(data)
    for kind, position, value in edits:
        if not out:
            out.append(value)
            continue
        i = position % len(out)
        if kind == 0:
            out[i] = value  # overwrite
        elif kind == 1:
            out.insert(i, value)  # insert
        elif kind == 2:
            del out[i]  # delete
        else:
            out = out[:i]  # truncate
    return bytes(out)


def _request_type(name: str):
    return getattr(pb, SERVICE.methods_by_name[name].input_type.name)


def _call(channel: grpc.Channel, name: str, payload: bytes) -> grpc.StatusCode:
    method = SERVICE.methods_by_name[name]
    path = f"/{SERVICE.full_name}/{name}"
    try:
        if method.client_streaming:
            for _ in channel.stream_stream(path)(iter([payload]), timeout=30):
                pass
        else:
            channel.unary_unary(path)(payload, timeout=30)
    except grpc.RpcError as exc:
        return exc.code()
    return grpc.StatusCode.OK


@pytest.mark.parametrize("name", FUZZED_METHODS)
def test_fuzzed_protobuf_bytes_never_break_the_server(server, name):
    seed_bytes = _seeds()[name]
    request_type = _request_type(name)
    edits = st.lists(st.tuples(st.integers(0, 3), st.integers(0, 10_000), st.integers(0, 255)),
                     min_size=1, max_size=6)
    payloads = st.one_of(st.binary(max_size=300), edits.map(lambda e: _mutate(seed_bytes, e)))
    seen: dict[str, int] = {}

    with grpc.insecure_channel(server.grpc_target) as channel:
        _call(channel, name, seed_bytes)  # compiles what the seed needs (the vjp), once

        @seed(20261213)
        @settings(max_examples=FUZZ_CASES, deadline=None, database=None,
                  suppress_health_check=list(HealthCheck))
        @given(payloads)
        def check(payload):
            try:
                payload = _keep_warm(request_type.FromString(payload)).SerializeToString()
                parses = True
            except DecodeError:
                parses = False
            code = _call(channel, name, payload)
            seen[code.name] = seen.get(code.name, 0) + 1
            assert code not in BROKEN, (payload, code)
            if not parses:
                assert code == grpc.StatusCode.INVALID_ARGUMENT, (payload, code)

        check()
        # Still serving, on the same channel.
        assert _call(channel, "Generate", _seeds()["Generate"]) == grpc.StatusCode.OK
    assert "INVALID_ARGUMENT" in seen, seen
    load.report(f"fuzzed protobuf bytes ({name})", codes=seen,
                offered=f"{FUZZ_CASES} hypothesis cases: random bytes and byte-level mutations "
                        "of a valid message")


@pytest.mark.parametrize("method", list(SERVICE.methods), ids=lambda m: m.name)
def test_undecodable_bytes_are_invalid_argument_on_every_method(server, method):
    # Covers methods added later too: bytes that do not parse never reach a handler.
    request_type = getattr(pb, method.input_type.name)
    garbage = [b"\xff\xff\xff", b"\x0a\x05\x01", b"\x0a\xff\xff\xff\xff\x0f", b"\x08" + b"\x80" * 11]
    with grpc.insecure_channel(server.grpc_target) as channel:
        for payload in garbage:
            with pytest.raises(DecodeError):
                request_type.FromString(payload)
            assert _call(channel, method.name, payload) == grpc.StatusCode.INVALID_ARGUMENT
