"""The engine end to end: real planner, real batcher thread, real asyncio, Prometheus metrics."""

from __future__ import annotations

import asyncio
import os
import threading

import numpy as np
import pytest
from prometheus_client import generate_latest

from trajgen import solve
from trajgen.engine.batcher import BatcherConfig
from trajgen.engine.engine import Engine
from trajgen.engine.planner import Planner, Variant
from trajgen.errors import DeadlineExceeded, NotReady

VARIANT = Variant(num_samples=16)


@pytest.fixture(scope="module")
def planner():
    return Planner.load()


def _goals(n: int, seed: int) -> np.ndarray:
    rng = np.random.default_rng(seed)
    goals = np.zeros((n, 5))
    goals[:, 0] = rng.uniform(2, 9, n)
    goals[:, 1] = rng.uniform(-4, 4, n)
    goals[:, 2] = rng.uniform(-0.8, 0.8, n)
    goals[:, 3] = rng.uniform(-0.5, 0.5, n)
    return goals


@pytest.mark.timeout(120)
def test_concurrent_small_requests_match_one_big_call_and_share_batches(planner):
    goals = _goals(96, 0)

    async def scenario():
        engine = Engine(planner, BatcherConfig(max_delay_s=0.005), warmup_variants=(VARIANT,))
        await engine.start()
        try:
            answers = await asyncio.gather(*(engine.generate(goals[i:i + 1], VARIANT)
                                             for i in range(len(goals))))
        finally:
            await engine.stop()
        return engine, answers

    engine, answers = asyncio.run(scenario())
    whole = planner.generate(goals, num_samples=16)
    params = np.concatenate([plan.params for plan, _ in answers])
    np.testing.assert_allclose(params, whole.params, rtol=1e-5, atol=1e-6)
    states = np.concatenate([plan.states for plan, _ in answers])
    np.testing.assert_allclose(states, whole.states, rtol=1e-5, atol=1e-5)
    stats = engine.batcher.stats()
    assert stats.batches < len(goals) / 4, stats  # rows were coalesced into few executions
    assert max(timing.batch_rows for _, timing in answers) > 1
    text = generate_latest(engine.metrics.registry).decode()
    assert 'trajgen_requests_total{outcome="ok"} 96.0' in text
    assert "trajgen_batch_rows_bucket" in text and "trajgen_compile_seconds" in text


@pytest.mark.timeout(120)
def test_refined_answers_match_the_exact_solver(planner):
    goals = _goals(40, 1)
    variant = Variant(num_samples=0, refine_steps=4)

    async def scenario():
        engine = Engine(planner, warmup_variants=(variant,))
        await engine.start()
        try:
            return await engine.generate(goals, variant)
        finally:
            await engine.stop()

    plan, _ = asyncio.run(scenario())
    exact = solve(goals)
    both = plan.converged & exact.converged
    assert both.mean() > 0.9
    # the same spiral: endpoints within 1e-5 m (float32 serving path vs float64 solver)
    np.testing.assert_allclose(plan.params[both][:, 4], exact.params[both][:, 4], atol=1e-4)
    assert plan.endpoint_error[both].max() < 1e-5


def test_not_ready_before_start(planner):
    engine = Engine(planner)
    with pytest.raises(NotReady):
        asyncio.run(engine.generate(_goals(1, 2), VARIANT))


@pytest.mark.timeout(180)
def test_a_new_variant_compiles_off_the_device_thread(planner):
    """A cold variant waits for its own compile; warm requests meanwhile are served at once."""
    cold = Variant(num_samples=23)
    goals = _goals(4, 3)

    async def scenario():
        engine = Engine(planner, BatcherConfig(max_delay_s=0.0), warmup_variants=(VARIANT,))
        await engine.start()
        finished: list[str] = []

        async def tracked(name, variant, **kwargs):
            result = await engine.generate(goals, variant, **kwargs)
            finished.append(name)
            return result

        try:
            assert not planner.is_warm(cold)
            with pytest.raises(DeadlineExceeded, match="compiled"):
                await engine.generate(goals, cold, timeout_s=0.01)  # compile goes on regardless
            cold_task = asyncio.create_task(tracked("cold", cold, timeout_s=120))
            warm = [await tracked(f"warm{i}", VARIANT, timeout_s=120) for i in range(5)]
            plan, _ = await cold_task
            assert planner.is_warm(cold, len(goals))
            for _ in range(600):  # the other buckets compile in the background
                if planner.is_warm(cold):
                    break
                await asyncio.sleep(0.1)
            compiles = planner.compiles
            again, _ = await engine.generate(goals, cold)  # warm now: nothing compiles
            assert planner.compiles == compiles and planner.is_warm(cold)
        finally:
            await engine.stop()
        return finished, warm, plan, again

    finished, warm, plan, again = asyncio.run(scenario())
    assert finished.index("cold") == len(finished) - 1, finished  # warm requests did not wait
    np.testing.assert_array_equal(plan.params, again.params)
    np.testing.assert_allclose(plan.params, planner.generate(goals, num_samples=23).params,
                               rtol=1e-5, atol=1e-6)


@pytest.mark.timeout(300)
def test_a_cold_request_waits_for_one_background_bucket_not_a_whole_warm_up(planner):
    """Another variant's background warm-up yields to a waiting request after each bucket."""
    first, second = Variant(num_samples=29, jacobians=True), Variant(num_samples=31)
    goals = _goals(2, 5)

    async def scenario():
        engine = Engine(planner, BatcherConfig(max_delay_s=0.0), warmup_variants=(VARIANT,))
        await engine.start()
        try:
            await engine.generate(goals, first, timeout_s=120)  # its other buckets queue up
            await engine.generate(goals, second, timeout_s=120)
            return [size for size in planner.buckets if planner.is_warm(first, size)]
        finally:
            await engine.stop()  # drops first's buckets not started yet

    first_warm = asyncio.run(scenario())
    assert planner.bucket_of(len(goals)) in first_warm
    assert len(first_warm) < len(planner.buckets), first_warm  # second did not wait for them all


def test_compiled_variants_are_bounded_least_recently_used_first(planner, monkeypatch):
    from trajgen.engine import planner as planner_module

    small = Planner(planner.config, planner.weights, planner.metadata, buckets=(1,))
    monkeypatch.setattr(planner_module, "MAX_COMPILED_VARIANTS", 2)
    a, b, c = (Variant(num_samples=n) for n in (3, 4, 5))
    small.warmup([a, b])
    small.warmup([a])  # a is now the most recently used
    small.warmup([c])  # evicts b
    assert small.is_warm(a) and small.is_warm(c) and not small.is_warm(b)
    assert len(small._fns) == 2


@pytest.mark.skipif(not hasattr(os, "sched_setaffinity"), reason="thread affinity is Linux-only")
@pytest.mark.timeout(120)
def test_colocated_threads_share_one_cpu_and_answer_the_same(planner):
    goals = _goals(24, 3)
    everywhere = frozenset(os.sched_getaffinity(0))

    async def scenario(colocate: bool):
        engine = Engine(planner, BatcherConfig(max_delay_s=0.002), warmup_variants=(VARIANT,),
                        colocate_threads=colocate)
        await engine.start()
        try:
            loop_cpus = frozenset(os.sched_getaffinity(0))
            device_cpus = frozenset(os.sched_getaffinity(engine.batcher._device_thread.native_id))
            # a worker thread (VJP, optimisation) made by the pinned loop thread runs anywhere
            worker_cpus = await engine._on_worker("probe", 10.0,
                                                  lambda: frozenset(os.sched_getaffinity(0)))
            answers = await asyncio.gather(*(engine.generate(goals[i:i + 1], VARIANT)
                                             for i in range(len(goals))))
        finally:
            await engine.stop()
        return loop_cpus, device_cpus, worker_cpus, answers

    loop_cpus, device_cpus, worker_cpus, pinned = asyncio.run(scenario(True))
    assert len(loop_cpus) == 1 and device_cpus == loop_cpus and loop_cpus <= everywhere
    assert worker_cpus == everywhere
    assert frozenset(os.sched_getaffinity(0)) == everywhere  # stop gave the loop thread back
    loop_cpus, device_cpus, _, free = asyncio.run(scenario(False))
    assert loop_cpus == device_cpus == everywhere
    for (a, _), (b, _) in zip(pinned, free):
        np.testing.assert_array_equal(a.params, b.params)
        np.testing.assert_array_equal(a.states, b.states)


@pytest.mark.timeout(120)
def test_inline_batches_run_on_the_loop_thread_and_answer_the_same(planner):
    goals = _goals(24, 4)
    real_run_bucket = planner.run_bucket

    async def scenario(inline_max_rows: int):
        loop_thread = threading.get_ident()
        on_loop: list[bool] = []

        def run_bucket(rows, variant):  # the real planner, watched
            on_loop.append(threading.get_ident() == loop_thread)
            return real_run_bucket(rows, variant)

        engine = Engine(planner, BatcherConfig(inline_max_rows=inline_max_rows),
                        warmup_variants=(VARIANT,))
        await engine.start()
        planner.run_bucket = run_bucket
        try:
            answers = [await engine.generate(goals[i:i + 1], VARIANT) for i in range(8)]
            answers.append(await engine.generate(goals[8:], VARIANT))  # 16 rows
        finally:
            del planner.run_bucket
            await engine.stop()
        return on_loop, answers

    on_loop, inline = asyncio.run(scenario(8))
    assert on_loop == [True] * 8 + [False]
    on_loop, threaded = asyncio.run(scenario(0))
    assert not any(on_loop)
    for (a, _), (b, _) in zip(inline, threaded):
        np.testing.assert_array_equal(a.params, b.params)
        np.testing.assert_array_equal(a.states, b.states)


@pytest.mark.skipif(not hasattr(os, "sched_setaffinity"), reason="thread affinity is Linux-only")
def test_a_failed_start_gives_the_loop_thread_its_cpus_back(planner):
    everywhere = frozenset(os.sched_getaffinity(0))

    async def scenario():
        engine = Engine(planner, warmup_variants=(VARIANT,), colocate_threads=True)
        await engine.batcher.stop()  # a stopped batcher cannot be started
        with pytest.raises(RuntimeError, match="cannot be started again"):
            await engine.start()
        return frozenset(os.sched_getaffinity(0))

    assert asyncio.run(scenario()) == everywhere


class _ReportingDevice:
    """A device whose backend reports memory, as accelerators' do (the CPU's reports None)."""

    def __init__(self) -> None:
        self.in_use = 1000

    def memory_stats(self) -> dict:
        return {"bytes_in_use": self.in_use, "peak_bytes_in_use": 4096, "bytes_limit": 1 << 30,
                "num_allocs": 7}


def test_device_memory_is_exported_where_the_backend_reports_it():
    import jax

    from trajgen.engine.metrics import EngineMetrics

    on_cpu = EngineMetrics()
    assert on_cpu.watch_device_memory(jax.devices("cpu")[0]) is False
    assert "trajgen_device_memory_bytes" not in generate_latest(on_cpu.registry).decode()

    metrics, device = EngineMetrics(), _ReportingDevice()
    assert metrics.watch_device_memory(device) is True
    assert metrics.watch_device_memory(device) is True  # a second engine start: no duplicate
    device.in_use = 2048  # read at scrape time, not at registration
    text = generate_latest(metrics.registry).decode()
    assert 'trajgen_device_memory_bytes{kind="in_use"} 2048.0' in text
    assert 'trajgen_device_memory_bytes{kind="peak"} 4096.0' in text
    assert 'trajgen_device_memory_bytes{kind="limit"} 1.073741824e+09' in text
    assert "num_allocs" not in text
