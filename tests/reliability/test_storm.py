"""Cancellation and timeout storm over both transports: thousands of requests, a third cancelled
by the client at a random moment, a third with deadlines of a few milliseconds, streams dropped
mid-way. Afterwards the queue is empty, health is SERVING and a normal request succeeds."""

from __future__ import annotations

import asyncio
import re

import grpc
import httpx
import numpy as np
import pytest
from grpc_health.v1 import health_pb2, health_pb2_grpc

from trajgen.transports.proto.trajgen.v1 import trajgen_pb2 as pb
from trajgen.transports.proto.trajgen.v1 import trajgen_pb2_grpc as pb_grpc

from . import load
from .server import SmallServer

pytestmark = pytest.mark.timeout(180)

REQUESTS_PER_TRANSPORT = 2000
CONCURRENCY = 64
STREAMS = 50
SEED = 7
# What a storm may end in; anything else (5xx, INTERNAL, UNKNOWN, a connection error) fails.
REST_CODES = {"200", "429", "504", "cancelled"}
GRPC_CODES = {"OK", "DEADLINE_EXCEEDED", "RESOURCE_EXHAUSTED", "CANCELLED", "cancelled"}


@pytest.fixture(scope="module")
def server():
    # A short batching delay keeps requests queued for a moment, so cancels hit queued work.
    with SmallServer(batcher={"max_delay_s": 0.005}) as running:
        yield running


def _queue_rows(url: str) -> float:
    text = httpx.get(url + "/metrics").text
    return float(re.search(r"^trajgen_queue_rows (\S+)$", text, re.MULTILINE).group(1))


async def _storm(server: SmallServer) -> list[load.Outcome]:
    rng = np.random.default_rng(SEED)
    sizes = (1, 3, 8, 30, 64)
    goals = {n: load.goal_rows(n, seed=n) for n in sizes}
    deadlines_ms = (0.5, 1.0, 2.0, 5.0, 10.0, 15.0)
    pool = load.HttpPool(server.http_port)
    channel = load.grpc_channel(server.grpc_target)
    rest_raw = {(n, d): load.post_json(load.GENERATE_PATH, load.rest_body(
        goals[n], num_samples=8, **({"timeout_ms": d} if d else {})))
        for n in sizes for d in (None, *deadlines_ms)}
    grpc_raw = {n: load.grpc_request(goals[n], num_samples=8).SerializeToString() for n in sizes}
    gate = asyncio.Semaphore(CONCURRENCY)
    outcomes: list[load.Outcome] = []

    async def one(transport: str) -> None:
        n = int(rng.choice(sizes))
        kind = rng.choice(["cancel", "deadline", "normal"])
        deadline = float(rng.choice(deadlines_ms))
        if transport == "rest":
            call = load.rest_caller(pool, rest_raw[(n, deadline if kind == "deadline" else None)])
        else:
            timeout_s = deadline / 1e3 if kind == "deadline" else load.CLIENT_TIMEOUT_S
            call = load.grpc_caller(channel, grpc_raw[n], timeout_s=timeout_s)
        async with gate:
            task = asyncio.ensure_future(call())
            if kind == "cancel":
                await asyncio.sleep(float(rng.uniform(0, 0.015)))
                task.cancel()
            try:
                outcomes.append(await task)
            except asyncio.CancelledError:  # cancelled before it started
                outcomes.append(load.Outcome(transport, 0.0, 0.0, "cancelled"))

    async def stream(i: int) -> None:
        stub = pb_grpc.TrajectoryServiceStub(channel)
        requests = [pb.GenerateRequest(goals=load.grpc_request(goals[8]).goals, num_samples=8,
                                       request_id=k) for k in range(20)]
        call = stub.GenerateStream(iter(requests), timeout=30)
        read = 0
        async for _ in call:
            read += 1
            if read == 1 + i % 5:
                call.cancel()
                break

    try:
        await asyncio.gather(*(one(t) for t in ["rest", "grpc"] * REQUESTS_PER_TRANSPORT),
                             *(stream(i) for i in range(STREAMS)))
    finally:
        await pool.close()
        await channel.close()
    return outcomes


def test_storm_leaves_an_empty_queue_and_a_serving_service(server):
    outcomes = asyncio.run(_storm(server))
    rest = load.count_codes([o for o in outcomes if o.transport == "rest"])
    grpc_codes = load.count_codes([o for o in outcomes if o.transport == "grpc"])
    assert set(rest) <= REST_CODES, rest
    assert set(grpc_codes) <= GRPC_CODES, grpc_codes
    assert sum(rest.values()) == sum(grpc_codes.values()) == REQUESTS_PER_TRANSPORT
    # The storm was a storm: every kind of ending happened on both transports.
    assert rest.get("cancelled") and rest.get("504") and rest.get("200"), rest
    assert grpc_codes.get("DEADLINE_EXCEEDED") and grpc_codes.get("OK"), grpc_codes
    assert grpc_codes.get("CANCELLED", 0) + grpc_codes.get("cancelled", 0), grpc_codes

    for _ in range(200):  # cancelled work leaves the queue as its caller gives up
        if _queue_rows(server.url) == 0 and httpx.get(server.url + "/healthz").json()[
                "queued_rows"] == 0:
            break
        asyncio.run(asyncio.sleep(0.05))
    assert _queue_rows(server.url) == 0
    health = httpx.get(server.url + "/healthz")
    assert health.status_code == 200 and health.json() == {"alive": True, "queued_rows": 0}

    async def after():
        async with grpc.aio.insecure_channel(server.grpc_target) as channel:
            status = (await health_pb2_grpc.HealthStub(channel).Check(
                health_pb2.HealthCheckRequest())).status
            answer = await pb_grpc.TrajectoryServiceStub(channel).Generate(
                load.grpc_request(load.goal_rows(3), num_samples=8), timeout=30)
            return status, answer

    status, answer = asyncio.run(after())
    assert status == health_pb2.HealthCheckResponse.SERVING
    assert len(answer.trajectories) == 3
    ok = httpx.post(server.url + load.GENERATE_PATH,
                    json=load.rest_body(load.goal_rows(3), num_samples=8), timeout=30)
    assert ok.status_code == 200 and len(ok.json()["trajectories"]) == 3
    load.report("cancellation and timeout storm",
                offered=f"{REQUESTS_PER_TRANSPORT} REST + {REQUESTS_PER_TRANSPORT} gRPC requests, "
                        f"{CONCURRENCY} at a time per transport, 1/3 cancelled at random, 1/3 with "
                        f"0.5-15 ms deadlines; {STREAMS} streams cancelled mid-way",
                codes={"rest": rest, "grpc": grpc_codes}, queue_rows_after=0,
                health_after="SERVING")
