"""Overload: an open-loop arrival rate of twice the measured capacity for a few seconds, on each
transport. Admitted requests meet their deadlines, the excess is turned away faster than
admitted requests are served (429 / RESOURCE_EXHAUSTED, or on gRPC a refused HTTP/2 stream:
UNAVAILABLE), nothing breaks (no 5xx, no connection errors), the server's memory stays bounded
and throughput comes back afterwards.

The server runs in its own process (tests/reliability/server.py), so the load generator does
not share its GIL; on a 2-core machine they still share the cores, which is why the bounds
below are generous (docs/reliability.md has the measured figures).
"""

from __future__ import annotations

import asyncio

import pytest

from . import load
from .server import SmallServer

pytestmark = pytest.mark.timeout(180)

# Enough goals that the planner, not the transport, bounds the capacity: with 64, the native kernels
# made the planner so fast that twice the capacity (1,800-2,200 gRPC requests/s) overloaded the
# transports' own work on the 2 cores, and rejections waited 170-300 ms behind it
# (docs/reliability.md). The scenario is an overload of the planner.
GOALS_PER_REQUEST = 256
DEADLINE_S = 1.0
IN_FLIGHT = 32
WORKERS = 24  # closed-loop callers that measure capacity
CAPACITY_S = 2.0
OVERLOAD_S = 3.0
# Generous bounds for a shared 2-core machine (not speed figures).
MAX_REJECT_P50_S = 0.25
MAX_RSS_GROWTH_MB = 200
MIN_RECOVERY = 0.5  # of the capacity measured before the overload


@pytest.fixture(scope="module")
def server():
    with SmallServer(batcher={"default_timeout_s": DEADLINE_S},
                     http={"max_in_flight": IN_FLIGHT}, grpc={"max_in_flight": IN_FLIGHT}) as s:
        yield s


def _callers(server: SmallServer, transport: str):
    goals = load.goal_rows(GOALS_PER_REQUEST, seed=1)
    if transport == "rest":
        pool = load.HttpPool(server.http_port)
        raw = load.post_json(load.GENERATE_PATH, load.rest_body(
            goals, num_samples=8, timeout_ms=DEADLINE_S * 1e3))
        return load.rest_caller(pool, raw), pool.close
    channel = load.grpc_channel(server.grpc_target)
    # gRPC carries the deadline itself: time spent queued in gRPC before the server reads the
    # call counts against it (the server drops calls whose deadline passed while queued).
    raw = load.grpc_request(goals, num_samples=8).SerializeToString()
    return load.grpc_caller(channel, raw, timeout_s=DEADLINE_S), channel.close


async def _scenario(server: SmallServer, transport: str) -> list[load.Phase]:
    call, close = _callers(server, transport)
    try:
        await load.closed_loop(call, workers=WORKERS, seconds=0.5)  # connections, caches
        before = load.Phase("capacity", f"{WORKERS} closed-loop callers",
                            await load.closed_loop(call, workers=WORKERS, seconds=CAPACITY_S),
                            CAPACITY_S)
        rate = 2 * before.throughput()
        rss0 = load.rss_mb(server.pid)
        outcomes, skipped = await load.open_loop(call, rate=rate, seconds=OVERLOAD_S)
        over = load.Phase("2x capacity", f"{rate:.0f} requests/s open loop", outcomes,
                          OVERLOAD_S, skipped)
        over.rss_growth_mb = load.rss_mb(server.pid) - rss0
        after = load.Phase("after", f"{WORKERS} closed-loop callers",
                           await load.closed_loop(call, workers=WORKERS, seconds=CAPACITY_S),
                           CAPACITY_S)
    finally:
        await close()
    return [before, over, after]


ALLOWED = {"rest": {"200", "429", "504"},
           # UNAVAILABLE: a stream refused beyond the per-connection limit (see Phase.rejected)
           "grpc": {"OK", "RESOURCE_EXHAUSTED", "UNAVAILABLE", "DEADLINE_EXCEEDED"}}


@pytest.mark.parametrize("transport", ["rest", "grpc"])
def test_twice_capacity_rejects_the_excess_and_recovers(server, transport):
    before, over, after = asyncio.run(_scenario(server, transport))
    load.report(f"overload 2x ({transport})", goals_per_request=GOALS_PER_REQUEST,
                deadline_ms=DEADLINE_S * 1e3, in_flight_limit=IN_FLIGHT,
                rss_growth_mb=round(over.rss_growth_mb, 1),
                phases=[p.row() for p in (before, over, after)])
    for phase in (before, over, after):
        codes = load.count_codes(phase.outcomes)
        assert set(codes) <= ALLOWED[transport], (phase.name, codes)
        assert not phase.server_errors(), (phase.name, codes)
    assert set(load.count_codes(before.outcomes)) == {"200" if transport == "rest" else "OK"}
    assert over.skipped == 0, "the load generator could not keep up"
    assert over.rejected(), load.count_codes(over.outcomes)  # the excess was turned away
    ok = [o.latency_s for o in over.ok()]
    rejected = [o.latency_s for o in over.rejected()]
    assert ok, load.count_codes(over.outcomes)  # and the rest was served
    # Admitted requests meet their deadlines (gRPC: by construction, the client's deadline).
    assert load.percentile_ms(ok, 99) <= DEADLINE_S * 1e3 * 1.25, over.row()
    # Rejections are quick: faster than admitted answers and within a generous bound; the
    # tails of an oversubscribed 2-core machine are scheduling noise, so the tail bound is the
    # deadline itself.
    assert load.percentile_ms(rejected, 50) < load.percentile_ms(ok, 50), over.row()
    assert load.percentile_ms(rejected, 50) <= MAX_REJECT_P50_S * 1e3, over.row()
    assert load.percentile_ms(rejected, 99) <= DEADLINE_S * 1e3 * 1.25, over.row()
    unprocessed = [o for o in over.outcomes if o.code == "UNAVAILABLE"]
    assert all("RST_STREAM" in o.detail for o in unprocessed), unprocessed[:3]
    assert over.rss_growth_mb < MAX_RSS_GROWTH_MB, over.rss_growth_mb
    assert after.throughput() >= MIN_RECOVERY * before.throughput(), (before.row(), after.row())
    assert all(o.code in ("200", "OK") for o in after.outcomes), load.count_codes(after.outcomes)
