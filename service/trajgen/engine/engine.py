"""The engine both transports share: planner behind the batcher, readiness, metrics."""

from __future__ import annotations

import asyncio
import threading
import time
from concurrent.futures import ThreadPoolExecutor
from typing import Any, NamedTuple

import jax
import numpy as np

from trajgen.core.solver import as_goal_array
from trajgen.engine.affinity import PROCESS_CPUS, hold_one_cpu, pin_thread, release_cpu
from trajgen.engine.batcher import Batcher, BatcherConfig, BatchOutput, Priority
from trajgen.engine.controls import widen
from trajgen.engine.metrics import LATENCY_BUCKETS_S, OK, EngineMetrics
from trajgen.engine.optimize import CostSpec, OptimizeResult, optimize_goals
from trajgen.engine.planner import Plan, Planner, Variant
from trajgen.errors import DeadlineExceeded, InvalidRequest, NotReady, TrajgenError
from trajgen.limits import DEFAULT_COLOCATE_THREADS, DEFAULT_OPTIMIZE_TIME_MS


class Timing(NamedTuple):
    """Where a request's time went: queue_ms, compute_ms, batch_rows (the largest batch it ran in)."""

    queue_ms: float
    compute_ms: float
    batch_rows: int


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
        # Inline batches (config.inline_max_rows) only where compiled: never a compile on the loop.
        self.batcher = Batcher(self._run_batch, config, can_inline=planner.is_warm,
                               values_type=Plan, latency_bounds=LATENCY_BUCKETS_S)
        self.metrics.requests.attach(self.batcher.answered)  # the batcher counts its answers
        self.metrics.queue_rows.set_function(lambda: self.batcher.queued_rows)
        self._tally = self.metrics.requests
        # New variants compile here, one at a time, never on the batcher's device thread.
        self._compiler = ThreadPoolExecutor(max_workers=1, thread_name_prefix="trajgen-compile")
        self._compiling: dict[tuple[Variant, int], asyncio.Future[None]] = {}
        self.ready = False
        self._rows_done = 0
        self._rows_padded = 0

    def _run_batch(self, goals: np.ndarray, variant: Variant) -> BatchOutput:
        """Runs on the batcher's device thread, or inline on the event loop (never both at once)."""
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

    def _compile(self, variant: Variant, rows: int) -> None:
        """Compile thread: compile variant for the bucket of `rows` rows."""
        self._unpin_worker()
        t0 = time.perf_counter()
        self.planner.warmup([variant], rows=rows)
        self.metrics.variant_compiles.observe(time.perf_counter() - t0)

    def _compile_next_bucket(self, variant: Variant) -> None:
        """Compile thread: variant's smallest cold bucket, then queue the next one behind what
        has been queued meanwhile, so a request waiting for its own bucket of another variant
        waits for one bucket's compile at most, not for a whole background warm-up."""
        cold = [size for size in self.planner.buckets if not self.planner.is_warm(variant, size)]
        if not cold:
            return
        self._compile(variant, cold[0])
        if len(cold) > 1:
            try:
                self._compiler.submit(self._compile_next_bucket, variant)
            except RuntimeError:  # shut down (`stop`)
                pass

    async def _compiled(self, variant: Variant, rows: int,
                        timeout_s: float | None) -> float | None:
        """Wait (up to timeout_s) until variant, not warm for `rows` rows, is compiled for them;
        returns the time left of timeout_s.

        A cold variant compiles on the compile thread, first the bucket this request runs in
        (requests waiting for the same bucket share it), then its other buckets in the
        background, one at a time (`_compile_next_bucket`); the device thread never stalls on a
        compile for this request and requests of warm variants are not held up. (A batch that
        coalesces rows into a bucket not compiled yet still compiles it where it runs.) The
        compilation goes on when a waiter's deadline passes: the variant is warm for the next
        request.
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
            self._compiler.submit(self._compile_next_bucket, variant)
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
            warm = self.planner.is_warm(variant)  # compiled for every bucket, so checked then
            if not warm:
                variant.check()
            if bool(variant.speed_profile) != (profile is not None):
                raise InvalidRequest("a speed profile's kind and its numbers go together",
                                     field="speed_profile")
            rows = widen(as_goal_array(goals, dtype=np.float32), profile)  # a fresh array
            if not warm and not self.planner.is_warm(variant, len(rows)):
                timeout_s = await self._compiled(variant, len(rows), timeout_s)
            result = await self.batcher.submit(rows, variant, timeout_s=timeout_s,
                                               priority=priority, owned=True)
        except TrajgenError as exc:
            self._tally.count(type(exc).__name__)
            raise
        values = result.values  # a Plan already where run_bucket's names lead Plan's fields
        plan = values if type(values) is Plan else Plan.of(result.names, values)
        # Timing(...) without its Python-level __new__, which costs about as much again
        return plan, tuple.__new__(Timing, (result.queue_s * 1e3, result.compute_s * 1e3,
                                            result.batch_rows))

    def _check_ready(self) -> None:
        if not self.ready:
            self._tally.count("not_ready")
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
            self._tally.count(type(exc).__name__)
            raise
        self._tally.count(OK)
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
