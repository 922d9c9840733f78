"""Slow and broken clients do not hurt others: clients that stop reading a big response, bodies
sent half-way, gRPC streams abandoned mid-way (one stops reading its answers), hundreds of idle
connections on both ports. Meanwhile a well-behaved client's requests all succeed promptly."""

from __future__ import annotations

import asyncio
import socket
import threading
import time

import grpc
import httpx
import pytest

from trajgen.transports.proto.trajgen.v1 import trajgen_pb2 as pb
from trajgen.transports.proto.trajgen.v1 import trajgen_pb2_grpc as pb_grpc

from . import load
from .server import SmallServer

pytestmark = pytest.mark.timeout(180)

SLOW_READERS = 4  # each asks for about 3 MB of JSON and reads none of it
HALF_BODIES = 50
IDLE_PER_PORT = 200
ABANDONED_STREAMS = 10
VICTIM_REQUESTS = 20  # per transport, one after the other
# "Unaffected", on a 2-core machine shared with other work: every request succeeds, and none
# takes longer than this (a generous bound, not a speed figure).
VICTIM_MAX_S = 3.0


@pytest.fixture(scope="module")
def server():
    with SmallServer() as running:
        yield running


def _victim(server: SmallServer) -> list[float]:
    """A well-behaved client: REST then gRPC requests one after the other; their latencies."""
    latencies = []
    goals = load.goal_rows(8, seed=11)
    with httpx.Client(base_url=server.url, timeout=30) as client:
        for _ in range(VICTIM_REQUESTS):
            t0 = time.monotonic()
            response = client.post(load.GENERATE_PATH, json=load.rest_body(goals, num_samples=8))
            assert response.status_code == 200, response.text
            latencies.append(time.monotonic() - t0)

    async def rpcs():
        async with grpc.aio.insecure_channel(server.grpc_target) as channel:
            stub = pb_grpc.TrajectoryServiceStub(channel)
            for _ in range(VICTIM_REQUESTS):
                t0 = time.monotonic()
                answer = await stub.Generate(load.grpc_request(goals, num_samples=8), timeout=30)
                assert len(answer.trajectories) == 8
                latencies.append(time.monotonic() - t0)

    asyncio.run(rpcs())
    return latencies


def _open(port: int, *, rcvbuf: int | None = None) -> socket.socket:
    sock = socket.socket()
    if rcvbuf:
        sock.setsockopt(socket.SOL_SOCKET, socket.SO_RCVBUF, rcvbuf)
    sock.connect(("127.0.0.1", port))
    return sock


class _AbandonedStreams:
    """gRPC streams on their own loop thread: each sends a few requests, reads a couple of
    answers, then neither sends nor reads again (one asks for big answers it never reads)."""

    def __init__(self, target: str) -> None:
        self.target = target
        self.loop = asyncio.new_event_loop()
        self.read: list[int] = []
        self._started = threading.Event()
        self._thread = threading.Thread(target=self._run, daemon=True)

    def _run(self) -> None:
        asyncio.set_event_loop(self.loop)
        self.loop.run_until_complete(self._open())
        self._started.set()
        self.loop.run_forever()

    async def _open(self) -> None:
        self.channel = load.grpc_channel(self.target)
        self.never = asyncio.Event()
        stub = pb_grpc.TrajectoryServiceStub(self.channel)
        small = load.grpc_request(load.goal_rows(4), num_samples=8)
        big = load.grpc_request(load.goal_rows(2048), num_samples=8)

        async def requests(message, count):
            for i in range(count):
                yield pb.GenerateRequest(goals=message.goals, num_samples=8, request_id=i)
            await self.never.wait()  # the client neither sends more nor half-closes

        self.calls = []
        for i in range(ABANDONED_STREAMS):
            call = stub.GenerateStream(requests(small, 5), timeout=120)
            self.calls.append(call)
            self.read.append(len([await call.read() for _ in range(2)]))
        # A stream whose client stops reading: 20 big answers queue up behind flow control.
        self.calls.append(stub.GenerateStream(requests(big, 20), timeout=120))

    def __enter__(self) -> _AbandonedStreams:
        self._thread.start()
        assert self._started.wait(60), "could not open the streams"
        return self

    def __exit__(self, *exc_info: object) -> None:
        async def close():
            await self.channel.close()  # the clients vanish; the server must clean up

        asyncio.run_coroutine_threadsafe(close(), self.loop).result(30)
        self.loop.call_soon_threadsafe(self.loop.stop)
        self._thread.join(30)


def test_slow_and_broken_clients_do_not_hurt_others(server):
    baseline = _victim(server)
    rss_before = load.rss_mb(server.pid)
    sockets: list[socket.socket] = []
    try:
        big = load.post_json(load.GENERATE_PATH, load.rest_body(load.goal_rows(4096),
                                                                num_samples=8))
        for _ in range(SLOW_READERS):  # asks for a big answer, never reads it
            sock = _open(server.http_port, rcvbuf=4096)
            sock.sendall(big)
            sockets.append(sock)
        head = load.post_json(load.GENERATE_PATH, b"x" * 100_000)
        for _ in range(HALF_BODIES):  # headers and 100 of 100,000 body bytes, then silence
            sock = _open(server.http_port)
            sock.sendall(head[: head.index(b"\r\n\r\n") + 4 + 100])
            sockets.append(sock)
        for port in (server.http_port, server.grpc_port):  # connected, never a byte
            sockets += [_open(port) for _ in range(IDLE_PER_PORT)]
        with _AbandonedStreams(server.grpc_target) as streams:
            assert streams.read == [2] * ABANDONED_STREAMS
            for sock in sockets[:SLOW_READERS]:  # their answers started; the rest waits on them
                sock.settimeout(30)
                assert sock.recv(12, socket.MSG_PEEK) == b"HTTP/1.1 200"
            time.sleep(1.0)  # let the server get stuck on whatever it would get stuck on
            during = _victim(server)
            health = httpx.get(server.url + "/healthz", timeout=10)
            assert health.status_code == 200 and health.json()["alive"]
            rss_during = load.rss_mb(server.pid)
    finally:
        for sock in sockets:
            sock.close()
    after = _victim(server)
    for _ in range(100):  # the abandoned streams' queued work is gone
        if httpx.get(server.url + "/healthz").json()["queued_rows"] == 0:
            break
        time.sleep(0.05)
    assert httpx.get(server.url + "/healthz").json() == {"alive": True, "queued_rows": 0}
    assert max(during) < VICTIM_MAX_S, during
    assert max(after) < VICTIM_MAX_S, after
    assert rss_during - rss_before < 300, (rss_before, rss_during)  # MiB; the unread answers
    load.report("slow and broken clients",
                offered=f"{SLOW_READERS} clients not reading ~3 MB answers, {HALF_BODIES} half-sent "
                        f"bodies, {IDLE_PER_PORT} idle connections per port, "
                        f"{ABANDONED_STREAMS + 1} abandoned gRPC streams; a victim sends "
                        f"{VICTIM_REQUESTS} REST + {VICTIM_REQUESTS} gRPC requests",
                codes={"victim": "all 200 / OK"},
                victim_p50_ms_before=load.percentile_ms(baseline, 50),
                victim_p50_ms_during=load.percentile_ms(during, 50),
                victim_max_ms_during=max(during) * 1e3,
                server_rss_mb=(round(rss_before), round(rss_during)))
