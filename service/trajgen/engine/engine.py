"""The engine both transports share: planner behind the batcher, readiness and Prometheus metrics."""

from __future__ import annotations

import asyncio
import math
import threading
import time
from concurrent.futures import ThreadPoolExecutor
from typing import Any, NamedTuple

import jax
import numpy as np
from prometheus_client import CollectorRegistry, Counter, Gauge, Histogram

from trajgen.core.solver import as_goal_array
from trajgen.engine.affinity import PROCESS_CPUS, hold_one_cpu, pin_thread, release_cpu
from trajgen.engine.batcher import Batcher, BatcherConfig, BatchOutput, Priority
from trajgen.engine.controls import widen
from trajgen.engine.optimize import CostSpec, OptimizeResult, optimize_goals
from trajgen.engine.planner import Plan, Planner, Variant
from trajgen.errors import DeadlineExceeded, InvalidRequest, NotReady, TrajgenError
from trajgen.limits import DEFAULT_COLOCATE_THREADS, DEFAULT_OPTIMIZE_TIME_MS

# Histogram buckets from 50 microseconds to 5 seconds: planning work is sub-millisecond per row.
LATENCY_BUCKETS_S = (5e-5, 1e-4, 2.5e-4, 5e-4, 1e-3, 2.5e-3, 5e-3, 1e-2, 2.5e-2, 5e-2, 0.1, 0.25,
                     0.5, 1.0, 2.5, 5.0)
ROW_BUCKETS = (1, 2, 4, 8, 16, 32, 64, 128, 256, 512, 1024, 2048, 4096)
# `Device.memory_stats()` keys exported as trajgen_device_memory_bytes{kind=...}.
DEVICE_MEMORY_KINDS = {"bytes_in_use": "in_use", "peak_bytes_in_use": "peak",
                       "bytes_limit": "limit"}


class Timing(NamedTuple):
    """Where a request's time went: queue_ms, compute_ms, batch_rows (the largest batch it ran in)."""

    queue_ms: float
    compute_ms: float
    batch_rows: int


class EngineMetrics:
    """The engine's Prometheus metrics, in their own registry (one engine, one registry)."""

    def __init__(self, registry: CollectorRegistry | None = None) -> None:
        self.registry = registry or CollectorRegistry()
        r = self.registry
        self.requests = Counter("trajgen_requests", "Planning requests by outcome", ["outcome"],
                                registry=r)
        self.goals = Counter("trajgen_goals", "Goal rows planned", registry=r)
        self.queue_seconds = Histogram("trajgen_queue_seconds", "Time from admission to execution",
                                       buckets=LATENCY_BUCKETS_S, registry=r)
        self.compute_seconds = Histogram("trajgen_compute_seconds", "Device time of a request",
                                         buckets=LATENCY_BUCKETS_S, registry=r)
        self.batch_rows = Histogram("trajgen_batch_rows", "Goal rows per device execution",
                                    buckets=ROW_BUCKETS, registry=r)
        self.padding_ratio = Gauge("trajgen_padding_ratio",
                                   "Padded rows / executed rows over all batches so far", registry=r)
        self.queue_rows = Gauge("trajgen_queue_rows", "Goal rows waiting in the queue", registry=r)
        self.compile_seconds = Gauge("trajgen_compile_seconds",
                                     "Time to compile every bucket at start-up", registry=r)
        self.variant_compiles = Histogram(
            "trajgen_variant_compile_seconds",
            "Time to compile every bucket of a variant first used after start-up",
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


class Engine:
    """Planner + batcher + metrics; `generate` is the one call a transport makes.

    Args:
      planner: the loaded model.
      config: the batcher's limits.
      warmup_variants: compiled for every bucket by `start`.
      metrics: where to count (default: a registry of its own).
      colocate_threads: `start` pins the event-loop thread (the one it runs on) and the device
        thread to one CPU (`affinity`), and `stop` gives the loop thread its CPUs back; the
        engine's worker threads (compilation, VJP, optimisation) keep every CPU.
    """

    def __init__(self, planner: Planner, config: BatcherConfig = BatcherConfig(), *,
                 warmup_variants: tuple[Variant, ...] = (Variant(),),
                 metrics: EngineMetrics | None = None,
                 colocate_threads: bool = DEFAULT_COLOCATE_THREADS) -> None:
        self.planner = planner
        self.config = config
        self.warmup_variants = warmup_variants
        self.colocate_threads = colocate_threads
        self._loop_cpu: frozenset[int] | None = None  # while the loop thread is pinned: its CPU
        self.metrics = metrics or EngineMetrics()
        self.batcher = Batcher(self._run_batch, config)
        self.metrics.queue_rows.set_function(lambda: self.batcher.queued_rows)
        self._ok = self.metrics.requests.labels("ok")
        # New variants compile here, one at a time, never on the batcher's device thread.
        self._compiler = ThreadPoolExecutor(max_workers=1, thread_name_prefix="trajgen-compile")
        self._compiling: dict[tuple[Variant, int], asyncio.Future[None]] = {}
        self.ready = False
        self._rows_done = 0
        self._rows_padded = 0

    def _run_batch(self, goals: np.ndarray, variant: Variant) -> BatchOutput:
        """Runs on the batcher's device thread only."""
        arrays, padded = self.planner.run_bucket(goals, variant)
        self.metrics.batch_rows.observe(len(goals))
        self._rows_done += len(goals)
        self._rows_padded += padded
        self.metrics.padding_ratio.set((self._rows_padded - self._rows_done) / self._rows_padded)
        return BatchOutput(arrays, padded)

    async def start(self) -> None:
        """Compile every bucket of the warm-up variants, start the batcher, then turn ready on."""
        t0 = time.perf_counter()
        self.planner.warmup(list(self.warmup_variants))
        self.metrics.compile_seconds.set(time.perf_counter() - t0)
        self.metrics.watch_device_memory(jax.devices()[0])  # the default device: the weights
        if self.colocate_threads and self._loop_cpu is None:
            self._loop_cpu = hold_one_cpu()  # before the batcher starts: its thread inherits it
        try:
            await self.batcher.start()
        except BaseException:
            self._release_loop_cpu()
            raise
        self.ready = True
        self.metrics.ready.set(1)

    def _unpin_worker(self) -> None:
        """On a worker thread: run on the process's CPUs (a thread created by the pinned loop
        thread inherits its one CPU)."""
        if self._loop_cpu is not None:
            pin_thread(PROCESS_CPUS)

    async def stop(self, *, grace_s: float = 5.0) -> None:
        """Stop admitting, finish what is queued (up to grace_s), then stop."""
        self.ready = False
        self.metrics.ready.set(0)
        await self.batcher.stop(grace_s=grace_s)
        self._compiler.shutdown(wait=False, cancel_futures=True)
        self._release_loop_cpu()

    def _release_loop_cpu(self) -> None:
        if self._loop_cpu is not None:
            release_cpu()
            self._loop_cpu = None

    def _compile(self, variant: Variant, rows: int | None) -> None:
        """Compile thread: compile variant for the bucket of `rows` rows (None: every bucket)."""
        self._unpin_worker()
        t0 = time.perf_counter()
        self.planner.warmup([variant], rows=rows)
        self.metrics.variant_compiles.observe(time.perf_counter() - t0)

    async def _compiled(self, variant: Variant, rows: int,
                        timeout_s: float | None) -> float | None:
        """Wait (up to timeout_s) until variant, not warm for `rows` rows, is compiled for them;
        returns the time left of timeout_s.

        A cold variant compiles on the compile thread, first the bucket this request runs in
        (requests waiting for the same bucket share it), then its other buckets in the
        background; the device thread never stalls on a compile for this request and requests
        of warm variants are not held up. (A batch that coalesces rows into a bucket not
        compiled yet still compiles it where it runs.) The compilation goes on when a waiter's
        deadline passes: the variant is warm for the next request.
        """
        t0 = time.monotonic()
        key = (variant, self.planner.bucket_of(rows))
        future = self._compiling.get(key)
        if future is None:
            loop = asyncio.get_running_loop()
            future = loop.run_in_executor(self._compiler, self._compile, variant, rows)
            self._compiling[key] = future
            future.add_done_callback(lambda _: self._compiling.pop(key, None))
            # then every other bucket, behind it on the same thread; nobody waits for these
            loop.run_in_executor(self._compiler, self._compile, variant, None)
        timeout = self.config.default_timeout_s if timeout_s is None else timeout_s
        try:
            await asyncio.wait_for(asyncio.shield(future), timeout)
        except TimeoutError:
            raise DeadlineExceeded(
                f"the deadline ({timeout:.3g} s) passed while this variant (num_samples, "
                "jacobians, refine_steps, vehicle, speed profile) was compiled for its first "
                "use; it is being compiled and later requests will not wait for it") from None
        return max(timeout - (time.monotonic() - t0), 1e-3)

    async def generate(self, goals: object, variant: Variant, *, timeout_s: float | None = None,
                       priority: Priority = Priority.REALTIME,
                       profile: np.ndarray | None = None) -> tuple[Plan, Timing]:
        """Plan goals `(n, 3..5)` through the batcher. Raises the TrajgenError subclasses.

        `profile` is the `(6,)` columns of a speed profile (`controls.columns_for`), required
        exactly when the variant has a speed profile; they travel with every goal row.
        """
        self._check_ready()
        try:
            if not self.planner.is_warm(variant):  # a warm variant was checked when compiled
                variant.check()
            if bool(variant.speed_profile) != (profile is not None):
                raise InvalidRequest("a speed profile's kind and its numbers go together",
                                     field="speed_profile")
            rows = widen(as_goal_array(goals, dtype=np.float32), profile)  # a fresh array
            if not self.planner.is_warm(variant, len(rows)):
                timeout_s = await self._compiled(variant, len(rows), timeout_s)
            result = await self.batcher.submit(rows, variant, timeout_s=timeout_s,
                                               priority=priority, owned=True)
        except TrajgenError as exc:
            self.metrics.requests.labels(type(exc).__name__).inc()
            raise
        self._ok.inc()
        self.metrics.goals.inc(len(rows))
        self.metrics.queue_seconds.observe(result.queue_s)
        self.metrics.compute_seconds.observe(result.compute_s)
        plan = Plan._make(map(result.arrays.get, Plan._fields))
        return plan, Timing(result.queue_s * 1e3, result.compute_s * 1e3, result.batch_rows)

    def _check_ready(self) -> None:
        if not self.ready:
            self.metrics.requests.labels("not_ready").inc()
            raise NotReady("the engine is not ready (warming up or draining)")

    async def _on_worker(self, what: str, timeout_s: float, fn: Any, *args: Any,
                         cancel: threading.Event | None = None, **kwargs: Any) -> Any:
        """`fn(*args, **kwargs)` on a worker thread (JAX is thread-safe), not on the batcher's
        device thread; waits up to timeout_s, then raises DeadlineExceeded (and sets `cancel`, which
        a cooperative fn watches). Outcomes are counted like the batched requests'."""
        def on_worker() -> Any:
            self._unpin_worker()
            return fn(*args, **kwargs)

        try:
            try:
                result = await asyncio.wait_for(asyncio.to_thread(on_worker), timeout_s)
            except TimeoutError:
                raise DeadlineExceeded(
                    f"the {what} did not finish within {timeout_s:.3g} s") from None
            finally:
                if cancel is not None:
                    cancel.set()  # the worker stops after its current step if still running
        except TrajgenError as exc:
            self.metrics.requests.labels(type(exc).__name__).inc()
            raise
        self._ok.inc()
        return result

    async def vjp(self, goals: object, state_cotangents: object, *, refine_steps: int = 0,
                  timeout_s: float | None = None, **controls: Any) -> np.ndarray:
        """`Planner.vjp` off the event loop: `(n, 5)` goal gradients. Raises TrajgenError types.

        The VJP is rare and not batched; it runs on a worker thread and gives up waiting after
        timeout_s (default the batcher's). `controls` are Planner.vjp's control_cotangents,
        speed_profile and vehicle.
        """
        self._check_ready()
        timeout = self.config.default_timeout_s if timeout_s is None else timeout_s
        return await self._on_worker("VJP", timeout, self.planner.vjp, goals, state_cotangents,
                                     refine_steps=refine_steps, **controls)

    async def optimize(self, goals: object, cost: CostSpec, *, timeout_s: float | None = None,
                       **options: Any) -> OptimizeResult:
        """`optimize.optimize_goals` off the event loop, like `vjp`. Raises TrajgenError types.

        `options` are optimize_goals' keywords (num_samples, refine_steps, vehicle, speed_profile,
        max_steering_rate, max_lateral_accel, steps, step_size, time_budget_s). The deadline is
        timeout_s, default the loop's time budget plus the batcher's default timeout; when it
        passes the loop is told to stop after its current step and DeadlineExceeded is raised.
        """
        self._check_ready()
        budget_s = options.get("time_budget_s", DEFAULT_OPTIMIZE_TIME_MS / 1e3)
        timeout = self.config.default_timeout_s + budget_s if timeout_s is None else timeout_s
        stop = threading.Event()
        return await self._on_worker("optimisation", timeout, optimize_goals, self.planner, goals,
                                     cost, cancel=stop, stop=stop, **options)

    def health(self) -> dict[str, Any]:
        """Liveness: the device thread is alive and not stuck."""
        stats = self.batcher.stats()
        return {"alive": bool(stats.alive), "queued_rows": stats.queued_rows}
