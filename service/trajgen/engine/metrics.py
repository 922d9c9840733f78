"""The engine's Prometheus metrics: per-request tallies kept on the event loop (most by the
batcher), the rest as prometheus_client metrics, all in one registry per engine."""

from __future__ import annotations

import math
from collections.abc import Callable, Iterator
from typing import Any

from prometheus_client import CollectorRegistry, Counter, Gauge, Histogram
from prometheus_client.core import CounterMetricFamily, HistogramMetricFamily
from prometheus_client.registry import Collector
from prometheus_client.utils import floatToGoString

from trajgen.engine.batcher import Answered, LatencyHistogram

# Histogram buckets from 50 microseconds to 5 seconds: planning work is sub-millisecond per row.
LATENCY_BUCKETS_S = (5e-5, 1e-4, 2.5e-4, 5e-4, 1e-3, 2.5e-3, 5e-3, 1e-2, 2.5e-2, 5e-2, 0.1, 0.25,
                     0.5, 1.0, 2.5, 5.0)
ROW_BUCKETS = (1, 2, 4, 8, 16, 32, 64, 128, 256, 512, 1024, 2048, 4096)
# `Device.memory_stats()` keys exported as trajgen_device_memory_bytes{kind=...}.
DEVICE_MEMORY_KINDS = {"bytes_in_use": "in_use", "peak_bytes_in_use": "peak",
                       "bytes_limit": "limit"}
OK = "ok"  # trajgen_requests{outcome} of an answered request; errors are their class names


def _histogram_family(name: str, documentation: str,
                      histogram: LatencyHistogram) -> HistogramMetricFamily:
    """The exposition form of a batcher histogram: cumulative `le` buckets, +Inf last."""
    counts, total = list(histogram.counts), 0  # a copy: the writer may go on meanwhile
    buckets = []
    for bound, count in zip((*map(floatToGoString, histogram.bounds), "+Inf"), counts):
        total += count
        buckets.append((bound, total))
    return HistogramMetricFamily(name, documentation, buckets=buckets, sum_value=histogram.sum)


class RequestTally(Collector):
    """trajgen_requests{outcome}, trajgen_goals, trajgen_queue_seconds, trajgen_compute_seconds.

    Kept on the event loop without locks. The batcher counts the requests it answers as it
    settles them, in compiled code (`Batcher.answered`, read through `attach`): done here, in
    Python, the same updates cost a 1-goal request about 0.7 us of its 12.5 on docs/benchmarks.md's
    VM, and prometheus_client's Counter and Histogram, which take a lock per update, about 4 us
    (docs/service.md, "GET /metrics"). Errors and the VJP's and optimisation's answers are counted
    here (`count`). A scrape from another thread reads a snapshot that may lag by a request.
    """

    def __init__(self) -> None:
        self.ok = 0  # answered outside the batcher (VJP, optimisation)
        self.failures: dict[str, int] = {}  # outcome (an error class name) -> requests
        self._answered: Callable[[], Answered] = lambda: _NOTHING_ANSWERED

    def attach(self, answered: Callable[[], Answered]) -> None:
        """Read the batcher's answered requests from `answered` (e.g. `Batcher.answered`)."""
        self._answered = answered

    def count(self, outcome: str) -> None:
        """Count one request that ended with `outcome` (OK, or an error class name)."""
        if outcome == OK:
            self.ok += 1
        else:
            self.failures[outcome] = self.failures.get(outcome, 0) + 1

    def outcomes(self) -> dict[str, int]:
        """outcome -> requests so far, OK included."""
        return self._outcomes(self._answered())

    def _outcomes(self, answered: Answered) -> dict[str, int]:
        return {OK: self.ok + answered.requests, **self.failures}

    def collect(self) -> Iterator[Any]:
        answered = self._answered()  # one snapshot for every series of the scrape
        requests = CounterMetricFamily("trajgen_requests", "Planning requests by outcome",
                                       labels=["outcome"])
        for outcome, count in self._outcomes(answered).items():
            requests.add_metric([outcome], count)
        yield requests
        yield CounterMetricFamily("trajgen_goals", "Goal rows planned", value=answered.rows)
        yield _histogram_family("trajgen_queue_seconds", "Time from admission to execution",
                                answered.queue)
        yield _histogram_family("trajgen_compute_seconds", "Device time of a request",
                                answered.compute)


# What a tally not attached to a batcher reports: nothing answered, empty histograms.
_NOTHING_ANSWERED = Answered(0, 0, LatencyHistogram(LATENCY_BUCKETS_S),
                             LatencyHistogram(LATENCY_BUCKETS_S))


class EngineMetrics:
    """The engine's Prometheus metrics, in their own registry (one engine, one registry)."""

    def __init__(self, registry: CollectorRegistry | None = None) -> None:
        self.registry = registry or CollectorRegistry()
        r = self.registry
        self.requests = RequestTally()
        r.register(self.requests)
        self.batch_rows = Histogram("trajgen_batch_rows", "Goal rows per device execution",
                                    buckets=ROW_BUCKETS, registry=r)
        self.padding_ratio = Gauge("trajgen_padding_ratio",
                                   "Padded rows / executed rows over all batches so far", registry=r)
        self.queue_rows = Gauge("trajgen_queue_rows", "Goal rows waiting in the queue", registry=r)
        self.compile_seconds = Gauge("trajgen_compile_seconds",
                                     "Time to compile every bucket at start-up", registry=r)
        self.variant_compiles = Histogram(
            "trajgen_variant_compile_seconds",
            "Time to compile one bucket of a variant first used after start-up",
            buckets=(0.1, 0.25, 0.5, 1.0, 2.5, 5.0, 10.0, 30.0, 60.0), registry=r)
        self.ready = Gauge("trajgen_ready", "1 once the model is loaded and warmed up", registry=r)
        self.in_flight_rejections = Counter(
            "trajgen_in_flight_rejections",
            "Requests a transport refused at its in-flight bound (before the engine saw them)",
            ["transport"], registry=r)
        self.device_memory: Gauge | None = None

    def watch_device_memory(self, device: Any) -> bool:
        """Export trajgen_device_memory_bytes{kind=in_use|peak|limit}, read from
        `device.memory_stats()` at each scrape, where the backend reports it (accelerators do;
        the CPU backend returns None, and then nothing is exported). Returns whether it is."""
        stats = device.memory_stats()
        if not stats or self.device_memory is not None:
            return self.device_memory is not None
        self.device_memory = Gauge("trajgen_device_memory_bytes",
                                   "Accelerator memory as its backend reports it", ["kind"],
                                   registry=self.registry)
        for key, kind in DEVICE_MEMORY_KINDS.items():
            if key in stats:
                self.device_memory.labels(kind).set_function(
                    lambda key=key: (device.memory_stats() or {}).get(key, math.nan))
        return True
