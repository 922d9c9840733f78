"""A short soak (30 s, TRAJGEN_SOAK_SECONDS to change it): REST and gRPC requests
alternating at 80 % of the measured capacity; the server's RSS is sampled every few seconds and
must not grow beyond a generous bound; latency percentiles are reported per window. The long
version is bench/bench_soak.py."""

from __future__ import annotations

import asyncio
import os

import pytest

from . import load
from .server import SmallServer

SOAK_S = float(os.environ.get("TRAJGEN_SOAK_SECONDS", "30"))
pytestmark = [pytest.mark.slow, pytest.mark.timeout(SOAK_S + 120)]

LOAD_FRACTION = 0.8
GOALS_PER_REQUEST = 16
WINDOW_S = 10.0
# Generous bounds for a shared machine: RSS growth after the first window (allocator warm-up,
# JIT caches), and the share of requests that may be turned away (429 / RESOURCE_EXHAUSTED at the
# in-flight bound). Client and server share 2 cores here, and the 3 s closed-loop estimate of
# capacity overstates what the open loop sustains by a varying amount (estimates of 1,014 to
# 1,404 requests/s on one machine within an hour; a CI run offered 1,123/s from the 1,404 and
# turned away 10.7 %). 80 % of the estimate can lie at the cliff, where the share turned away
# says more about the neighbours than about the service; the bound catches a stall or a leak of
# in-flight slots, not a few percent of throughput, which bench/bench_soak.py measures.
MAX_RSS_GROWTH_MB = 200
MAX_TURNED_AWAY = 0.25


def _call(server: SmallServer):
    goals = load.goal_rows(GOALS_PER_REQUEST, seed=2)
    pool = load.HttpPool(server.http_port)
    channel = load.grpc_channel(server.grpc_target)
    rest = load.rest_caller(pool, load.post_json(load.GENERATE_PATH, load.rest_body(
        goals, num_samples=8)))
    grpc_call = load.grpc_caller(channel, load.grpc_request(goals, num_samples=8)
                                 .SerializeToString(), timeout_s=5.0)

    async def close():
        await pool.close()
        await channel.close()

    return load.alternating(rest, grpc_call), close


def test_soak_at_80_percent_has_bounded_memory_and_steady_latency():
    with SmallServer(batcher={"default_timeout_s": 5.0}) as server:
        async def run():
            call, close = _call(server)
            try:
                await load.closed_loop(call, workers=8, seconds=1.0)
                capacity = load.Phase("capacity", "24 closed-loop callers", await load.closed_loop(
                    call, workers=24, seconds=3.0), 3.0).throughput()
                rate = LOAD_FRACTION * capacity
                outcomes, samples, skipped = await load.soak(call, rate=rate, seconds=SOAK_S,
                                                             pid=server.pid)
            finally:
                await close()
            return capacity, rate, outcomes, samples, skipped

        capacity, rate, outcomes, samples, skipped = asyncio.run(run())
    rows = load.windows(outcomes, samples, window_s=WINDOW_S)
    first_window_rss = max(mb for t, mb in samples if t <= WINDOW_S)
    growth = max(mb for _, mb in samples) - first_window_rss
    load.report("soak (short)", seconds=SOAK_S, capacity_per_s=round(capacity, 1),
                offered=f"{rate:.0f} requests/s ({LOAD_FRACTION:.0%} of {capacity:.0f}/s), REST and "
                        f"gRPC alternating, {GOALS_PER_REQUEST} goals per request",
                rss_growth_mb=round(growth, 1), windows=rows, codes=load.count_codes(outcomes))
    codes = load.count_codes(outcomes)
    phase = load.Phase("soak", "", outcomes, SOAK_S, skipped)
    assert skipped == 0 and not phase.server_errors(), codes
    # UNAVAILABLE only as a stream refused beyond the per-connection limit (nothing processed),
    # as in test_overload.py; it counts as turned away.
    assert set(codes) <= {"200", "OK", "429", "RESOURCE_EXHAUSTED", "504",
                          "DEADLINE_EXCEEDED", "UNAVAILABLE"}, codes
    refused = [o for o in outcomes if o.code == "UNAVAILABLE"]
    assert all("RST_STREAM" in o.detail for o in refused), refused[:3]
    turned_away = 1 - len(phase.ok()) / len(outcomes)
    assert turned_away <= MAX_TURNED_AWAY, (f"capacity {capacity:.0f}/s, offered {rate:.0f}/s",
                                            codes, rows)
    assert growth < MAX_RSS_GROWTH_MB, samples
    assert all(row["ok"] > 0 for row in rows), rows  # served throughout, no stall
