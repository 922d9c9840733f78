"""The engine's Prometheus metrics: per-request tallies kept on the event loop, the rest as
prometheus_client metrics, all in one registry per engine."""

from __future__ import annotations

import math
from bisect import bisect_left
from collections.abc import Iterator, Sequence
from typing import Any

from prometheus_client import CollectorRegistry, Counter, Gauge, Histogram
from prometheus_client.core import CounterMetricFamily, HistogramMetricFamily
from prometheus_client.registry import Collector
from prometheus_client.utils import floatToGoString

# Histogram buckets from 50 microseconds to 5 seconds: planning work is sub-millisecond per row.
LATENCY_BUCKETS_S = (5e-5, 1e-4, 2.5e-4, 5e-4, 1e-3, 2.5e-3, 5e-3, 1e-2, 2.5e-2, 5e-2, 0.1, 0.25,
                     0.5, 1.0, 2.5, 5.0)
ROW_BUCKETS = (1, 2, 4, 8, 16, 32, 64, 128, 256, 512, 1024, 2048, 4096)
# `Device.memory_stats()` keys exported as trajgen_device_memory_bytes{kind=...}.
DEVICE_MEMORY_KINDS = {"bytes_in_use": "in_use", "peak_bytes_in_use": "peak",
                       "bytes_limit": "limit"}
OK = "ok"  # trajgen_requests{outcome} of an answered request; errors are their class names


class LoopHistogram:
    """Observations counted into fixed buckets, by one thread, without a lock.

    Attributes:
      bounds: `(B,)` increasing upper bounds; a value v is counted in the first bound >= v.
      counts: `(B + 1,)` non-cumulative counts, the last one beyond every bound (+Inf).
      sum: sum of the observations.
    """

    __slots__ = ("bounds", "counts", "sum")

    def __init__(self, bounds: Sequence[float]) -> None:
        self.bounds = tuple(bounds)
        self.counts = [0] * (len(self.bounds) + 1)
        self.sum = 0.0

    def observe(self, value: float) -> None:
        self.counts[bisect_left(self.bounds, value)] += 1
        self.sum += value

    def family(self, name: str, documentation: str) -> HistogramMetricFamily:
        """The exposition form: cumulative `le` buckets, +Inf last."""
        counts, total = list(self.counts), 0  # a copy: the writer may go on meanwhile
        buckets = []
        for bound, count in zip((*map(floatToGoString, self.bounds), "+Inf"), counts):
            total += count
            buckets.append((bound, total))
        return HistogramMetricFamily(name, documentation, buckets=buckets, sum_value=self.sum)


class RequestTally(Collector):
    """trajgen_requests{outcome}, trajgen_goals, trajgen_queue_seconds, trajgen_compute_seconds.

    Written by the event-loop thread only (every Engine method that counts runs there), so the
    updates take no lock; a scrape from another thread reads a snapshot that may lag by the
    request being counted. prometheus_client's Counter and Histogram take a lock per update and
    walk a histogram's buckets in Python: their four updates per answered request cost ~4 us,
    about a sixth of a 1-goal request's event-loop time under load (docs/service.md, "GET /metrics").
    """

    def __init__(self) -> None:
        self.ok = 0
        self.failures: dict[str, int] = {}  # outcome (an error class name) -> requests
        self.goals = 0
        self.queue = LoopHistogram(LATENCY_BUCKETS_S)
        self.compute = LoopHistogram(LATENCY_BUCKETS_S)

    def answered(self, goals: int, queue_s: float, compute_s: float) -> None:
        """Count one request answered with `goals` goal rows, and where its time went."""
        self.ok += 1
        self.goals += goals
        self.queue.observe(queue_s)
        self.compute.observe(compute_s)

    def count(self, outcome: str) -> None:
        """Count one request that ended with `outcome` (OK, or an error class name)."""
        if outcome == OK:
            self.ok += 1
        else:
            self.failures[outcome] = self.failures.get(outcome, 0) + 1

    def outcomes(self) -> dict[str, int]:
        """outcome -> requests so far, OK included."""
        return {OK: self.ok, **self.failures}

    def collect(self) -> Iterator[Any]:
        requests = CounterMetricFamily("trajgen_requests", "Planning requests by outcome",
                                       labels=["outcome"])
        for outcome, count in self.outcomes().items():
            requests.add_metric([outcome], count)
        yield requests
        yield CounterMetricFamily("trajgen_goals", "Goal rows planned", value=self.goals)
        yield self.queue.family("trajgen_queue_seconds", "Time from admission to execution")
        yield self.compute.family("trajgen_compute_seconds", "Device time of a request")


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
