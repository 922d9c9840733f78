"""The engine's per-request tallies expose exactly what prometheus_client's own metrics would."""

from __future__ import annotations

import pytest
from prometheus_client import CollectorRegistry, Counter, Histogram, generate_latest

from trajgen.engine.batcher import Answered, LatencyHistogram
from trajgen.engine.metrics import LATENCY_BUCKETS_S, OK, EngineMetrics, RequestTally

# On the bounds (a bound counts values <= it), between them, below the first and beyond the last.
SECONDS = [0.0, 5e-5, 7e-5, 1e-4, 2.4e-3, 2.5e-3, 0.3, 5.0, 7.5, 12.0, 3e-5]


def _samples(registry: CollectorRegistry) -> set[str]:
    return {line for line in generate_latest(registry).decode().splitlines()
            if line and not line.startswith("#") and "_created" not in line}


def test_the_tally_exposes_what_prometheus_client_counters_and_histograms_would():
    reference = CollectorRegistry()
    requests = Counter("trajgen_requests", "r", ["outcome"], registry=reference)
    goals = Counter("trajgen_goals", "g", registry=reference)
    queue = Histogram("trajgen_queue_seconds", "q", buckets=LATENCY_BUCKETS_S, registry=reference)
    compute = Histogram("trajgen_compute_seconds", "c", buckets=LATENCY_BUCKETS_S,
                        registry=reference)
    # The batcher's side (Batcher.answered): its histograms and counts of answered requests.
    answered_queue, answered_compute = (LatencyHistogram(LATENCY_BUCKETS_S) for _ in range(2))
    answered_rows = 0
    for i, seconds in enumerate(SECONDS):
        rows, compute_s = i + 1, SECONDS[-1 - i]
        answered_queue.observe(seconds)
        answered_compute.observe(compute_s)
        answered_rows += rows
        requests.labels(OK).inc()
        goals.inc(rows)
        queue.observe(seconds)
        compute.observe(compute_s)
    tally, registry = RequestTally(), CollectorRegistry()
    registry.register(tally)
    tally.attach(lambda: Answered(len(SECONDS), answered_rows, answered_queue, answered_compute))
    for outcome in ("Overloaded", "DeadlineExceeded", "Overloaded", "not_ready"):
        tally.count(outcome)
        requests.labels(outcome).inc()
    tally.count(OK)  # answered outside the batcher (a VJP, say)
    requests.labels(OK).inc()
    assert _samples(registry) == _samples(reference)
    assert tally.outcomes() == {OK: len(SECONDS) + 1, "Overloaded": 2, "DeadlineExceeded": 1,
                                "not_ready": 1}


def test_a_histogram_observation_with_a_count_is_that_many_observations():
    once, repeated = LatencyHistogram((1e-3, 1e-2)), LatencyHistogram((1e-3, 1e-2))
    for seconds in (5e-4, 1e-3, 2e-3, 0.5):
        once.observe(seconds, 3)
        for _ in range(3):
            repeated.observe(seconds)
    assert once.counts == repeated.counts == [6, 3, 3]
    assert once.sum == pytest.approx(repeated.sum)


def test_a_fresh_engine_reports_zero_answered_requests():
    text = generate_latest(EngineMetrics().registry).decode()
    assert 'trajgen_requests_total{outcome="ok"} 0.0' in text
    assert "trajgen_goals_total 0.0" in text
    assert 'trajgen_queue_seconds_bucket{le="+Inf"} 0.0' in text
