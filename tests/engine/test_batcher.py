"""The micro-batcher around a real jitted spiral computation: batching, limits, deadlines, errors."""

from __future__ import annotations

import asyncio
import contextlib
import random
import threading
import time
from collections.abc import AsyncIterator, Hashable
from typing import Any, NamedTuple

import jax
import jax.numpy as jnp
import numpy as np
import pytest

from trajgen.core import spiral
from trajgen.engine.batcher import (
    DEADLINE_HEAP_SLACK,
    RETRY_AFTER_MAX_S,
    RETRY_AFTER_MIN_S,
    BatcherConfig,
    BatchOutput,
    Batcher,
    Priority,
    Result,
)
from trajgen.errors import DeadlineExceeded, InvalidRequest, NotReady, Overloaded

# Largest padded batch the tests use; every power of two up to it is compiled once per module.
MAX_TEST_ROWS = 128


@jax.jit
@jax.vmap
def _endpoint_rows(goal: jax.Array) -> jax.Array:
    """`(n, 5)` goals -> `(n, 3)` endpoint of the spiral (kappa0, 0.1, -0.1, kappa_f, 1 + |x|)."""
    k = jnp.float32
    return spiral.endpoint(jnp.stack([goal[3], k(0.1), k(-0.1), goal[4], 1.0 + jnp.abs(goal[0])]))


def _next_pow2(rows: int) -> int:
    return 1 << (rows - 1).bit_length()


def _compute(goals: np.ndarray) -> np.ndarray:
    """`(n, 5)` float32 -> `(n, 3)`, padded to the next power of two like a planner bucket."""
    rows = goals.shape[0]
    padded = np.zeros((_next_pow2(rows), 5), np.float32)
    padded[:rows] = goals
    return np.asarray(_endpoint_rows(padded))[:rows]


class SpiralDevice:
    """A RunBatch doing the real computation; optionally slow, failing on x < 0, or short by a row.

    Records (key, goals) of every call so tests can see how rows were batched.
    """

    def __init__(
        self,
        *,
        sleep_s: float = 0.0,
        fail_with: type[Exception] | None = None,
        short_keys: tuple[Hashable, ...] = (),
    ) -> None:
        self.sleep_s = sleep_s
        self.fail_with = fail_with
        self.short_keys = short_keys
        self.calls: list[tuple[Hashable, np.ndarray]] = []
        self.threads: set[str] = set()
        self._lock = threading.Lock()

    def __call__(self, goals: np.ndarray, key: Hashable) -> BatchOutput:
        with self._lock:
            self.calls.append((key, goals.copy()))
            self.threads.add(threading.current_thread().name)
        assert goals.dtype == np.float32 and goals.ndim == 2 and goals.shape[1] == 5
        if self.fail_with is not None and (goals[:, 0] < 0).any():
            if self.fail_with is InvalidRequest:
                raise InvalidRequest("x must be >= 0", field="goals")
            raise self.fail_with(f"negative x in a batch of {goals.shape[0]}")
        endpoint = _compute(goals)
        if self.sleep_s:
            time.sleep(self.sleep_s)
        rows = goals.shape[0]
        if key in self.short_keys:
            endpoint = endpoint[:-1]
        return BatchOutput({"endpoint": endpoint, "x": goals[:, 0].copy()}, _next_pow2(rows))

    def batch_sizes(self) -> list[int]:
        with self._lock:
            return [goals.shape[0] for _, goals in self.calls]

    def ran(self, goals: np.ndarray) -> bool:
        """Whether any row of `goals` (matched on its unique x) reached the device."""
        with self._lock:
            seen = np.concatenate([g[:, 0] for _, g in self.calls]) if self.calls else np.zeros(0)
        return bool(np.isin(goals[:, 0].astype(np.float32), seen).any())


_GOAL_SEED = iter(range(1_000_000))


def goals_of(n: int, *, negative: bool = False) -> np.ndarray:
    """`(n, 5)` float32 goals with x values unique across the whole test module."""
    rng = np.random.default_rng(next(_GOAL_SEED))
    goals = np.column_stack([
        rng.uniform(1.0, 10.0, n),
        rng.uniform(-3.0, 3.0, n),
        rng.uniform(-1.0, 1.0, n),
        rng.uniform(-0.5, 0.5, n),
        rng.uniform(-0.5, 0.5, n),
    ]).astype(np.float32)
    if negative:
        goals[:, 0] *= -1
    return goals


def assert_result_matches(result: Result, goals: np.ndarray) -> None:
    """The result equals the computation applied to that request alone, row for row, with the
    request's shapes (a 1-row request gets `(1, ...)` arrays)."""
    assert isinstance(result, Result)
    assert result.names == ("endpoint", "x") and len(result.values) == 2
    assert result.arrays == dict(zip(result.names, result.values))
    np.testing.assert_array_equal(result.arrays["x"], goals[:, 0], strict=True)
    np.testing.assert_allclose(result.arrays["endpoint"], _compute(goals), rtol=1e-6, atol=1e-6,
                               strict=True)


@contextlib.asynccontextmanager
async def running(device: SpiralDevice, **config: float) -> AsyncIterator[Batcher]:
    batcher = Batcher(device, BatcherConfig(**config))  # type: ignore[arg-type]
    await batcher.start()
    try:
        yield batcher
    finally:
        await batcher.stop(grace_s=2.0)


async def wait_until_running(device: SpiralDevice, calls: int = 1) -> None:
    """Sleep until the device has been called `calls` times."""
    while len(device.batch_sizes()) < calls:
        await asyncio.sleep(0.002)


async def occupy(batcher: Batcher, device: SpiralDevice, key: Hashable = "k") -> asyncio.Task:
    """Submit a 1-row request of `key` and return its task once the (slow) device runs it.

    Its deadline is far off: with the default (1 s) it raced a device that sleeps 1 s.
    """
    blocker = asyncio.create_task(batcher.submit(goals_of(1), key, timeout_s=30.0))
    await wait_until_running(device)
    return blocker


@pytest.fixture(scope="module", autouse=True)
def _compiled() -> None:
    """Compile every bucket once, so compile time never shows up as device time in a test."""
    rows = 1
    while rows <= MAX_TEST_ROWS:
        _endpoint_rows(np.zeros((rows, 5), np.float32)).block_until_ready()
        rows *= 2


# ---------------------------------------------------------------- configuration and input checks


@pytest.mark.parametrize(
    ("field", "value", "message"),
    [
        ("max_batch_rows", 0, "max_batch_rows must be an integer >= 1"),
        ("max_batch_rows", 2.5, "max_batch_rows must be an integer >= 1"),
        ("max_batch_rows", True, "max_batch_rows must be an integer >= 1"),
        ("max_delay_s", -0.001, "max_delay_s must be a finite number >= 0"),
        ("max_delay_s", float("nan"), "max_delay_s must be a finite number >= 0"),
        ("max_queue_rows", 0, "max_queue_rows must be an integer >= 1"),
        ("default_timeout_s", 0.0, "default_timeout_s must be a finite number > 0"),
        ("default_timeout_s", float("inf"), "default_timeout_s must be a finite number > 0"),
        ("stall_after_s", -1.0, "stall_after_s must be a finite number > 0"),
        ("inline_max_rows", -1, "inline_max_rows must be an integer >= 0"),
        ("inline_max_rows", 1.5, "inline_max_rows must be an integer >= 0"),
    ],
)
def test_config_rejects_bad_values(field: str, value: object, message: str) -> None:
    with pytest.raises(ValueError) as info:
        BatcherConfig(**{field: value})  # type: ignore[arg-type]
    assert str(info.value) == message


@pytest.mark.timeout(30)
@pytest.mark.parametrize(
    ("goals", "kwargs", "field"),
    [
        (np.zeros(5, np.float32), {}, "goals"),
        (np.zeros((2, 4), np.float32), {}, "goals"),
        (np.zeros((0, 5), np.float32), {}, "goals"),
        (np.zeros((2, 5), np.int64), {}, "goals"),
        (np.zeros((1, 2, 5), np.float32), {}, "goals"),
        ([["a", "b", "c", "d", "e"]], {}, "goals"),
        ([[1.0, 2.0, 3.0, 4.0, 5.0], [1.0]], {}, "goals"),  # ragged
        (np.zeros((100, 5), np.float32), {}, "goals"),  # more rows than the queue can ever hold
        (np.zeros((1, 5), np.float32), {"timeout_s": 0.0}, "timeout_s"),
        (np.zeros((1, 5), np.float32), {"timeout_s": -1.0}, "timeout_s"),
        (np.zeros((1, 5), np.float32), {"timeout_s": float("inf")}, "timeout_s"),
        (np.zeros((1, 5), np.float32), {"timeout_s": float("nan")}, "timeout_s"),
        (np.zeros((1, 5), np.float32), {"priority": 7}, "priority"),
    ],
)
def test_submit_rejects_bad_input(goals: object, kwargs: dict, field: str) -> None:
    async def scenario() -> None:
        device = SpiralDevice()
        async with running(device, max_queue_rows=64) as batcher:
            with pytest.raises(InvalidRequest) as info:
                await batcher.submit(goals, "k", **kwargs)  # type: ignore[arg-type]
            assert info.value.field == field
            assert batcher.stats().queued_requests == 0
        assert device.calls == []

    asyncio.run(scenario())


@pytest.mark.timeout(30)
def test_submit_before_start_and_after_stop_is_not_ready() -> None:
    async def scenario() -> None:
        device = SpiralDevice()
        batcher = Batcher(device)
        with pytest.raises(NotReady):
            await batcher.submit(goals_of(1), "k")
        assert not batcher.stats().alive
        await batcher.start()
        await batcher.start()  # idempotent
        assert batcher.stats().alive
        goals = goals_of(2)
        assert_result_matches(await batcher.submit(goals, "k"), goals)
        await batcher.stop()
        await batcher.stop()  # a second stop is a no-op
        with pytest.raises(NotReady):
            await batcher.submit(goals_of(1), "k")
        assert not batcher.stats().alive
        assert device.threads == {"trajgen-device"}

    asyncio.run(scenario())



@pytest.mark.timeout(30)
def test_submit_from_another_event_loop_is_refused() -> None:
    # The batcher's futures belong to the loop that started it: a request from a loop on another
    # thread, or from a later loop on the same thread, must fail at once, not hang.
    device = SpiralDevice()
    batcher = Batcher(device)
    started, release = threading.Event(), threading.Event()

    async def serve() -> None:
        await batcher.start()
        started.set()
        await asyncio.get_running_loop().run_in_executor(None, release.wait)
        await batcher.stop()

    server = threading.Thread(target=asyncio.run, args=(serve(),))
    server.start()
    try:
        assert started.wait(10)
        with pytest.raises(RuntimeError, match="the event loop that started the Batcher"):
            asyncio.run(batcher.submit(goals_of(1), "k"))
    finally:
        release.set()
        server.join(10)
    assert not server.is_alive() and device.calls == []

    later = Batcher(SpiralDevice())
    with asyncio.Runner() as first:
        first.run(later.start())  # its loop stays open but no longer runs
        with pytest.raises(RuntimeError, match="the event loop that started the Batcher"):
            asyncio.run(later.submit(goals_of(1), "k"))
        first.run(later.stop())


# ---------------------------------------------------------------- batching on rows


@pytest.mark.timeout(30)
def test_results_match_each_request_alone() -> None:
    async def scenario() -> None:
        device = SpiralDevice()
        async with running(device, max_batch_rows=16, max_delay_s=0.01) as batcher:
            requests = [goals_of(n) for n in (1, 3, 40, 7, 16)]
            results = await asyncio.gather(*(batcher.submit(g, "k") for g in requests))
            for goals, result in zip(requests, results):
                assert_result_matches(result, goals)
                assert 1 <= result.batch_rows <= 16
                assert result.queue_s >= 0 and result.compute_s > 0
            stats = batcher.stats()
        assert all(size <= 16 for size in device.batch_sizes())
        assert sum(device.batch_sizes()) == 67 == stats.rows
        assert stats.queued_rows == 0 and stats.queued_requests == 0
        assert stats.padded_rows == sum(_next_pow2(n) for n in device.batch_sizes())
        assert stats.batches == len(device.calls)

    asyncio.run(scenario())


@pytest.mark.timeout(30)
@pytest.mark.parametrize(("max_delay_s", "count"), [(0.05, 50), (0.0, 10)])
def test_small_requests_submitted_together_share_one_device_call(max_delay_s: float,
                                                                 count: int) -> None:
    # Without a delay too: an idle device gets the rows at the end of the loop iteration in
    # which they were submitted, so the requests of one iteration share one execution.
    async def scenario() -> None:
        device = SpiralDevice()
        async with running(device, max_batch_rows=64, max_delay_s=max_delay_s) as batcher:
            requests = [goals_of(1) for _ in range(count)]
            results = await asyncio.gather(*(batcher.submit(g, "k") for g in requests))
        for goals, result in zip(requests, results):
            assert_result_matches(result, goals)
            assert result.batch_rows == count
        assert device.batch_sizes() == [count]

    asyncio.run(scenario())


@pytest.mark.timeout(30)
def test_one_row_and_longer_requests_in_one_batch_get_their_own_rows() -> None:
    """A batch of only 1-row requests cuts its rows' views at once; a batch with a longer one
    slices each request's rows. Both give each request its rows, in its shape."""
    async def scenario() -> None:
        device = SpiralDevice(sleep_s=0.05)
        async with running(device, max_batch_rows=64, max_delay_s=0.0) as batcher:
            first = asyncio.ensure_future(batcher.submit(goals_of(1), "k"))
            await asyncio.sleep(0.01)  # the device holds the first batch; these queue behind it
            ones = [goals_of(1) for _ in range(5)]
            results = await asyncio.gather(*(batcher.submit(g, "k") for g in ones))
            mixed = [goals_of(1), goals_of(3), goals_of(1)]
            mixed_results = await asyncio.gather(*(batcher.submit(g, "k") for g in mixed))
            await first
        assert device.batch_sizes() == [1, 5, 5]
        for result, goals in zip(results + mixed_results, ones + mixed):
            assert_result_matches(result, goals)
            assert result.batch_rows == 5

    asyncio.run(scenario())


@pytest.mark.timeout(30)
def test_split_request_whose_batches_return_different_arrays_fails_alone() -> None:
    calls = 0

    def device(goals: np.ndarray, key: Hashable) -> BatchOutput:
        nonlocal calls
        calls += 1
        name = "x" if calls == 1 else "other"
        return BatchOutput({name: goals[:, 0].copy()}, goals.shape[0])

    async def scenario() -> None:
        batcher = Batcher(device, BatcherConfig(max_batch_rows=4, max_delay_s=0.0))
        await batcher.start()
        try:
            with pytest.raises(RuntimeError, match="could not reassemble a split request"):
                await batcher.submit(goals_of(6), "k")
            later = await batcher.submit(goals_of(2), "k")  # the batcher goes on
        finally:
            await batcher.stop(grace_s=2.0)
        assert later.names == ("other",) and later.values[0].shape == (2,)
        assert batcher.stats().failed_batches == 0

    asyncio.run(scenario())


@pytest.mark.timeout(30)
def test_large_request_is_split_and_reassembled_in_order() -> None:
    async def scenario() -> None:
        device = SpiralDevice()
        async with running(device, max_batch_rows=16, max_delay_s=0.0) as batcher:
            goals = goals_of(100)
            result = await batcher.submit(goals, "k")
        assert device.batch_sizes() == [16] * 6 + [4]
        assert_result_matches(result, goals)
        assert result.batch_rows == 16
        np.testing.assert_array_equal(np.concatenate([g for _, g in device.calls]), goals)

    asyncio.run(scenario())


class EndpointRows(NamedTuple):
    """A values_type for SpiralDevice's arrays, with two fields it does not give."""

    endpoint: np.ndarray
    x: np.ndarray
    note: object = None
    extra: object = None


def assert_typed_result_matches(result: Result, goals: np.ndarray) -> None:
    """The result's values are an EndpointRows with the request's own rows (as
    assert_result_matches checks them) and None in the fields the device does not give."""
    values = result.values
    assert type(values) is EndpointRows and values.note is None and values.extra is None
    assert_result_matches(Result(result.names, tuple(values[:2]), result.queue_s,
                                 result.compute_s, result.batch_rows), goals)


@pytest.mark.timeout(30)
def test_values_type_builds_every_requests_values_however_it_ran() -> None:
    """In a batch of 1-row requests (cut at once), beside a longer request (sliced), and split
    over two batches whose second holds only 1-row segments, each request gets its values as
    the values_type; a batch whose names do not lead its fields gets plain tuples."""
    def other_names(goals: np.ndarray, key: Hashable) -> BatchOutput:
        return BatchOutput({"x": goals[:, 0].copy()}, goals.shape[0])

    async def scenario() -> None:
        device = SpiralDevice(sleep_s=0.05)
        keyed = {"k": device, "other": other_names}
        batcher = Batcher(lambda goals, key: keyed[key](goals, key),
                          BatcherConfig(max_batch_rows=8, max_delay_s=0.0),
                          values_type=EndpointRows)
        await batcher.start()
        try:
            first = asyncio.ensure_future(batcher.submit(goals_of(1), "k"))
            await asyncio.sleep(0.01)  # the device holds the first batch; these queue behind it
            ones = [goals_of(1) for _ in range(5)]
            one_results = await asyncio.gather(*(batcher.submit(g, "k") for g in ones))
            mixed = [goals_of(1), goals_of(3)]
            mixed_results = await asyncio.gather(*(batcher.submit(g, "k") for g in mixed))
            blocker = asyncio.ensure_future(batcher.submit(goals_of(1), "k"))
            await asyncio.sleep(0.01)
            split, after = goals_of(9), [goals_of(1) for _ in range(3)]
            split_results = await asyncio.gather(batcher.submit(split, "k"),
                                                 *(batcher.submit(g, "k") for g in after))
            plain = await batcher.submit(goals_of(2), "other")
            assert_typed_result_matches(await first, device.calls[0][1])
            await blocker
        finally:
            await batcher.stop(grace_s=2.0)
        # the 9 rows ran as 8 (a full batch) and 1 beside the three 1-row requests
        assert device.batch_sizes() == [1, 5, 4, 1, 8, 4]
        for result, goals in zip(one_results + mixed_results + split_results,
                                 ones + mixed + [split, *after]):
            assert_typed_result_matches(result, goals)
        assert type(plain.values) is tuple and plain.names == ("x",)

    asyncio.run(scenario())


def test_values_type_must_be_a_named_tuple_class() -> None:
    for bad in (tuple, dict, EndpointRows(1, 2)):
        with pytest.raises(TypeError, match="values_type must be a NamedTuple class"):
            Batcher(SpiralDevice(), values_type=bad)


@pytest.mark.timeout(30)
def test_different_keys_never_share_a_batch() -> None:
    async def scenario() -> None:
        device = SpiralDevice()
        async with running(device, max_batch_rows=64, max_delay_s=0.02) as batcher:
            keys = [("samples", 16), ("samples", 32), "jacobians"]
            requests = [(keys[i % 3], goals_of(1 + i % 4)) for i in range(30)]
            results = await asyncio.gather(*(batcher.submit(g, k) for k, g in requests))
        for (_, goals), result in zip(requests, results):
            assert_result_matches(result, goals)
        owner = {float(x): key for key, goals in requests for x in goals[:, 0]}
        for key, goals in device.calls:
            assert {owner[float(x)] for x in goals[:, 0]} == {key}
        assert len(device.calls) <= 6, device.batch_sizes()

    asyncio.run(scenario())


@pytest.mark.timeout(30)
def test_realtime_goes_before_bulk_then_oldest_first() -> None:
    async def scenario() -> None:
        device = SpiralDevice(sleep_s=0.1)
        async with running(device, max_delay_s=0.0) as batcher:
            blocker = await occupy(batcher, device, "blocker")
            order = [("bulk-1", Priority.BULK), ("bulk-2", Priority.BULK),
                     ("rt-1", Priority.REALTIME), ("rt-2", Priority.REALTIME)]
            tasks = [asyncio.create_task(batcher.submit(goals_of(2), k, priority=p))
                     for k, p in order]
            # Same key, queued BULK first: the batch carries the REALTIME rows first.
            late_bulk, late_rt = goals_of(3), goals_of(2)
            tasks.append(asyncio.create_task(
                batcher.submit(late_bulk, "shared", priority=Priority.BULK)))
            tasks.append(asyncio.create_task(batcher.submit(late_rt, "shared")))
            await asyncio.gather(blocker, *tasks)
        keys = [key for key, _ in device.calls]
        assert keys == ["blocker", "rt-1", "rt-2", "shared", "bulk-1", "bulk-2"]
        shared = device.calls[3][1]
        np.testing.assert_array_equal(shared, np.concatenate([late_rt, late_bulk]))

    asyncio.run(scenario())


@pytest.mark.timeout(30)
def test_max_delay_waits_for_more_rows_of_the_same_key() -> None:
    async def scenario() -> None:
        device = SpiralDevice()
        async with running(device, max_batch_rows=64, max_delay_s=0.3) as batcher:
            first, second = goals_of(1), goals_of(2)
            task = asyncio.create_task(batcher.submit(first, "k"))
            await asyncio.sleep(0.1)
            assert device.calls == []  # still waiting for company
            results = await asyncio.gather(task, batcher.submit(second, "k"))
        assert device.batch_sizes() == [3]
        assert_result_matches(results[0], first)
        assert_result_matches(results[1], second)
        assert results[0].queue_s >= 0.25

    asyncio.run(scenario())


@pytest.mark.timeout(30)
def test_zero_delay_dispatches_as_soon_as_the_device_is_free() -> None:
    async def scenario() -> None:
        device = SpiralDevice()
        async with running(device, max_batch_rows=64, max_delay_s=0.0) as batcher:
            first = await batcher.submit(goals_of(1), "k")
            await asyncio.sleep(0.05)
            second = await batcher.submit(goals_of(1), "k")
        assert device.batch_sizes() == [1, 1]
        assert first.queue_s < 0.1 and second.queue_s < 0.1  # nobody waited for company

    asyncio.run(scenario())


@pytest.mark.timeout(30)
def test_only_a_full_batch_is_handed_over_behind_the_running_one() -> None:
    async def scenario() -> None:
        device = SpiralDevice(sleep_s=0.2)
        async with running(device, max_batch_rows=4, max_delay_s=0.0) as batcher:
            tasks = [asyncio.create_task(batcher.submit(goals_of(4), "k"))]
            await wait_until_running(device)
            tasks += [asyncio.create_task(batcher.submit(goals_of(1), "k")) for _ in range(2)]
            await asyncio.sleep(0.01)
            assert batcher.stats().queued_rows == 2  # not full: waits for the device
            tasks.append(asyncio.create_task(batcher.submit(goals_of(2), "k")))
            await asyncio.sleep(0.01)
            assert batcher.stats().queued_rows == 0  # now full: handed over at once
            tasks.append(asyncio.create_task(batcher.submit(goals_of(4), "k")))
            await asyncio.sleep(0.01)
            assert batcher.stats().queued_rows == 4  # full too, but two batches are in flight
            await asyncio.gather(*tasks)
        assert device.batch_sizes() == [4, 4, 4]

    asyncio.run(scenario())


@pytest.mark.timeout(30)
def test_full_batch_does_not_wait_for_the_delay() -> None:
    async def scenario() -> None:
        device = SpiralDevice()
        async with running(device, max_batch_rows=8, max_delay_s=10.0) as batcher:
            started = time.monotonic()
            goals = goals_of(8)
            assert_result_matches(await batcher.submit(goals, "k"), goals)
            assert time.monotonic() - started < 2.0
        assert device.batch_sizes() == [8]

    asyncio.run(scenario())


@pytest.mark.timeout(30)
def test_rows_that_fill_the_waiting_batch_dispatch_it() -> None:
    # A batch sleeping out its head's delay goes early only when it fills: here the second
    # request fills it; another key's full batch waits behind the older head.
    async def scenario() -> None:
        device = SpiralDevice()
        async with running(device, max_batch_rows=8, max_delay_s=10.0) as batcher:
            started = time.monotonic()
            first = asyncio.create_task(batcher.submit(goals_of(4), "k"))
            await asyncio.sleep(0.1)
            other = asyncio.create_task(batcher.submit(goals_of(8), "other"))
            await asyncio.sleep(0.1)
            assert device.calls == []  # the head's batch is not full yet: still waiting
            second = asyncio.create_task(batcher.submit(goals_of(4), "k"))
            await asyncio.gather(first, second, other)
            assert time.monotonic() - started < 5.0
        assert [(key, len(rows)) for key, rows in device.calls] == [("k", 8), ("other", 8)]

    asyncio.run(scenario())


# ---------------------------------------------------------------- bounded queue and admission


@pytest.mark.timeout(30)
def test_full_queue_raises_overloaded_at_once() -> None:
    async def scenario() -> None:
        device = SpiralDevice(sleep_s=0.3)
        async with running(device, max_queue_rows=10, max_delay_s=0.0) as batcher:
            running_task = asyncio.create_task(batcher.submit(goals_of(4), "a", timeout_s=5.0))
            await wait_until_running(device)
            queued = asyncio.create_task(batcher.submit(goals_of(6), "b", timeout_s=5.0))
            await asyncio.sleep(0.01)
            assert batcher.stats().queued_rows == 6
            started = time.monotonic()
            refused = goals_of(5)
            with pytest.raises(Overloaded) as info:
                await batcher.submit(refused, "b", timeout_s=5.0)
            assert time.monotonic() - started < 0.1
            assert RETRY_AFTER_MIN_S <= info.value.retry_after_s <= RETRY_AFTER_MAX_S
            stats = batcher.stats()
            assert stats.rejected == 1 and stats.queued_rows == 6
            await asyncio.gather(running_task, queued)
            # Now measured: the hint comes from the time per row (1 excess row, about 0.075 s/row).
            blocker = asyncio.create_task(batcher.submit(goals_of(4), "a", timeout_s=5.0))
            await wait_until_running(device, 3)
            queued = asyncio.create_task(batcher.submit(goals_of(6), "b", timeout_s=5.0))
            await asyncio.sleep(0.01)
            with pytest.raises(Overloaded) as info:
                await batcher.submit(goals_of(5), "b", timeout_s=5.0)
            row_time = batcher.stats().estimated_row_time_s
            assert row_time is not None
            assert info.value.retry_after_s == pytest.approx(row_time, rel=1e-6)
            await asyncio.gather(blocker, queued)
        assert not device.ran(refused)

    asyncio.run(scenario())


@pytest.mark.timeout(30)
def test_rejects_up_front_when_the_backlog_cannot_meet_the_deadline() -> None:
    async def scenario() -> None:
        device = SpiralDevice(sleep_s=0.1)
        async with running(device, max_batch_rows=4, max_delay_s=0.0) as batcher:
            assert batcher.stats().estimated_row_time_s is None
            await batcher.submit(goals_of(4), "k")  # measures about 0.025 s per row
            row_time = batcher.stats().estimated_row_time_s
            assert row_time is not None and 0.02 < row_time < 0.2
            backlog = [asyncio.create_task(batcher.submit(goals_of(4), "k", timeout_s=20.0,
                                                          priority=Priority.BULK))
                       for _ in range(10)]
            await asyncio.sleep(0.01)
            started = time.monotonic()
            with pytest.raises(Overloaded) as info:
                await batcher.submit(goals_of(4), "k", timeout_s=0.3, priority=Priority.BULK)
            assert time.monotonic() - started < 0.1  # rejected, not timed out
            assert RETRY_AFTER_MIN_S <= info.value.retry_after_s <= RETRY_AFTER_MAX_S
            assert batcher.stats().rejected == 1
            # A REALTIME request jumps the BULK backlog, so the same deadline is within reach.
            goals = goals_of(4)
            assert_result_matches(await batcher.submit(goals, "k", timeout_s=1.0), goals)
            for task in backlog:
                task.cancel()
            await asyncio.gather(*backlog, return_exceptions=True)
            assert batcher.stats().queued_rows == 0

    asyncio.run(scenario())


# ---------------------------------------------------------------- deadlines and cancellation


@pytest.mark.timeout(30)
def test_deadline_is_raised_promptly_while_the_device_is_busy() -> None:
    async def scenario() -> None:
        device = SpiralDevice(sleep_s=0.5)
        async with running(device, max_delay_s=0.0) as batcher:
            blocker = await occupy(batcher, device)
            # Nothing has been measured yet, so the request is admitted and then times out.
            late = goals_of(2)
            started = time.monotonic()
            with pytest.raises(DeadlineExceeded):
                await batcher.submit(late, "k", timeout_s=0.05)
            assert time.monotonic() - started < 0.3
            stats = batcher.stats()
            assert stats.expired == 1 and stats.queued_rows == 0 and stats.queued_requests == 0
            await blocker
            goals = goals_of(1)
            assert_result_matches(await batcher.submit(goals, "k"), goals)
        assert not device.ran(late)

    asyncio.run(scenario())


@pytest.mark.timeout(30)
def test_deadlines_fire_in_their_own_order_whatever_the_submit_order() -> None:
    async def scenario() -> None:
        device = SpiralDevice(sleep_s=1.0)
        async with running(device, max_delay_s=0.0) as batcher:
            blocker = await occupy(batcher, device)
            expired: list[float] = []
            started = time.monotonic()

            async def late(timeout_s: float) -> None:
                with pytest.raises(DeadlineExceeded):
                    await batcher.submit(goals_of(1), "k", timeout_s=timeout_s)
                expired.append(timeout_s)
                # never before its own deadline (a shared timer armed for another must not fire it)
                assert time.monotonic() - started >= timeout_s - 0.01

            await asyncio.gather(*(late(t) for t in (0.3, 0.1, 0.2)))
            assert expired == [0.1, 0.2, 0.3]
            assert time.monotonic() - started < 0.8  # each at its own deadline, not at the blocker's
            await blocker
        assert batcher.stats().expired == 3

    asyncio.run(scenario())


@pytest.mark.timeout(60)
def test_finished_requests_do_not_accumulate_in_the_deadline_heap() -> None:
    async def scenario() -> None:
        async with running(SpiralDevice(), max_delay_s=0.0) as batcher:
            for _ in range(400):  # each done long before its 30 s deadline
                await batcher.submit(goals_of(1), "k", timeout_s=30.0)
            # bounded by twice the waiters plus a constant, not by the requests served, and none
            # of the served requests (nor their results) is held
            assert len(batcher._deadlines) <= 2 + DEADLINE_HEAP_SLACK + 1
            assert all(entry[2] is None for entry in batcher._deadlines)

    asyncio.run(scenario())


@pytest.mark.timeout(30)
def test_device_skips_rows_that_expired_in_the_queue() -> None:
    async def scenario() -> None:
        device = SpiralDevice(sleep_s=0.2)
        async with running(device, max_delay_s=0.0) as batcher:
            blocker = await occupy(batcher, device)
            victim_goals = goals_of(3)
            victim = asyncio.create_task(batcher.submit(victim_goals, "k", timeout_s=0.1))
            await asyncio.sleep(0)  # let it queue
            assert batcher.stats().queued_rows == 3
            time.sleep(0.4)  # a stalled event loop: the caller cannot withdraw it in time
            with pytest.raises(DeadlineExceeded):
                await victim
            await blocker
            assert batcher.stats().expired == 1
        assert not device.ran(victim_goals)
        assert len(device.calls) == 1

    asyncio.run(scenario())


@pytest.mark.timeout(30)
def test_cancelled_requests_leave_the_queue_and_never_run() -> None:
    async def scenario() -> None:
        device = SpiralDevice(sleep_s=0.3)
        async with running(device, max_delay_s=0.0) as batcher:
            first = goals_of(2)
            in_flight = asyncio.create_task(batcher.submit(first, "k"))
            await wait_until_running(device)
            queued_goals = goals_of(5)
            queued = asyncio.create_task(batcher.submit(queued_goals, "k"))
            await asyncio.sleep(0.01)
            assert batcher.stats().queued_rows == 5
            queued.cancel()
            in_flight.cancel()  # already on the device: its result is discarded
            for task in (queued, in_flight):
                with pytest.raises(asyncio.CancelledError):
                    await task
            stats = batcher.stats()
            assert stats.cancelled == 2 and stats.queued_rows == 0 and stats.queued_requests == 0
            goals = goals_of(1)
            assert_result_matches(await batcher.submit(goals, "k"), goals)
        assert not device.ran(queued_goals)
        assert device.ran(first)

    asyncio.run(scenario())


@pytest.mark.timeout(30)
@pytest.mark.parametrize("rows", [2, 6])  # in one piece, and split over two batches
@pytest.mark.parametrize("inline_max_rows", [0, 4])  # batches on the device thread, or inline
def test_a_cancel_that_lands_just_before_the_results_spares_the_rest_of_the_batch(
        rows: int, inline_max_rows: int) -> None:
    # The task is cancelled (its future with it) in the loop iteration that settles the batch,
    # before the task itself has heard: its result is dropped, its batch-mates get theirs.
    async def scenario() -> None:
        loop = asyncio.get_running_loop()
        victim: list[asyncio.Task] = []

        class CancellingDevice(SpiralDevice):
            def __call__(self, goals: np.ndarray, key: Hashable) -> BatchOutput:
                output = super().__call__(goals, key)
                if victim and len(self.calls) == (1 if rows == 2 else 2):
                    loop.call_soon_threadsafe(victim[0].cancel)  # queued before the results
                return output

        device = CancellingDevice()
        async with running(device, max_batch_rows=4, max_delay_s=0.0,
                           inline_max_rows=inline_max_rows) as batcher:
            first, second = goals_of(rows), goals_of(1)
            victim.append(asyncio.create_task(batcher.submit(first, "k")))
            mate = asyncio.create_task(batcher.submit(second, "k"))
            with pytest.raises(asyncio.CancelledError):
                await victim[0]
            assert_result_matches(await mate, second)
            stats = batcher.stats()
            assert stats.cancelled == 1 and stats.queued_rows == 0 and stats.alive
            goals = goals_of(1)
            assert_result_matches(await batcher.submit(goals, "k"), goals)

    asyncio.run(scenario())


@pytest.mark.timeout(30)
@pytest.mark.parametrize("inline_max_rows", [0, 64])  # batches on the device thread, or inline
def test_survives_a_storm_of_cancellations_and_tiny_deadlines(inline_max_rows: int) -> None:
    async def scenario() -> None:
        rng = random.Random(7)
        device = SpiralDevice(sleep_s=0.002)
        async with running(device, max_batch_rows=64, max_delay_s=0.001,
                           inline_max_rows=inline_max_rows) as batcher:

            async def one(goals: np.ndarray, timeout_s: float, cancel_after: float | None) -> Any:
                task = asyncio.create_task(batcher.submit(goals, rng.choice("ab"),
                                                          timeout_s=timeout_s))
                if cancel_after is not None:
                    await asyncio.sleep(cancel_after)
                    task.cancel()
                try:
                    return await task
                except (asyncio.CancelledError, DeadlineExceeded, Overloaded) as exc:
                    return exc

            plans = []
            for _ in range(500):
                goals = goals_of(rng.randint(1, 4))
                timeout_s = rng.choice([1e-4, 1e-3, 5e-3, 5.0])
                cancel_after = rng.choice([None, 0.0, 0.001, 0.005])
                plans.append((goals, one(goals, timeout_s, cancel_after)))
            outcomes = await asyncio.gather(*(coro for _, coro in plans))
            kinds = {type(o).__name__ for o in outcomes}
            assert kinds <= {"Result", "CancelledError", "DeadlineExceeded", "Overloaded"}
            for (goals, _), outcome in zip(plans, outcomes):
                if isinstance(outcome, Result):
                    assert_result_matches(outcome, goals)
            stats = batcher.stats()
            assert stats.queued_rows == 0 and stats.queued_requests == 0
            assert stats.alive
            assert stats.cancelled > 0 and stats.expired + stats.rejected > 0, stats
            goals = goals_of(3)
            assert_result_matches(await batcher.submit(goals, "a"), goals)

    asyncio.run(scenario())


# ---------------------------------------------------------------- failure isolation


@pytest.mark.timeout(30)
def test_failing_batch_fails_only_its_own_requests() -> None:
    async def scenario() -> None:
        device = SpiralDevice(fail_with=ValueError)
        async with running(device, max_delay_s=0.02) as batcher:
            bad = [goals_of(2, negative=True), goals_of(1)]  # same key, same batch
            good = [goals_of(3), goals_of(1)]
            outcomes = await asyncio.gather(
                *(batcher.submit(g, "bad") for g in bad),
                *(batcher.submit(g, "good") for g in good),
                return_exceptions=True,
            )
            for error in outcomes[:2]:
                assert isinstance(error, RuntimeError)
                assert isinstance(error.__cause__, ValueError)
                assert "negative x" in str(error)
            for goals, result in zip(good, outcomes[2:]):
                assert_result_matches(result, goals)
            stats = batcher.stats()
            assert stats.failed_batches == 1 and stats.alive
            goals = goals_of(2)
            assert_result_matches(await batcher.submit(goals, "bad"), goals)

    asyncio.run(scenario())


@pytest.mark.timeout(30)
def test_answered_counts_every_result_once_with_its_queue_and_compute_times() -> None:
    bounds = (1e-4, 1e-3, 1e-2, 0.1)

    def histogram_of(seconds: list[float]) -> list[int]:
        # counted in the first bound >= the value, the last bucket beyond them all
        return np.bincount(np.searchsorted(bounds, seconds, side="left"),
                           minlength=len(bounds) + 1).tolist()

    async def scenario() -> None:
        device = SpiralDevice(fail_with=ValueError)
        batcher = Batcher(device, BatcherConfig(max_batch_rows=16, max_delay_s=0.02),
                          latency_bounds=bounds)
        fresh = batcher.answered()
        assert (fresh.requests, fresh.rows, fresh.queue.counts, fresh.compute.sum) == (
            0, 0, [0] * 5, 0.0)
        await batcher.start()
        try:
            # one-row requests, a 3-row one and a 40-row one split over several batches; a
            # failing batch and a refused submit, which are not answers
            good = [goals_of(1) for _ in range(5)] + [goals_of(3), goals_of(40)]
            outcomes = await asyncio.gather(*(batcher.submit(g, "k") for g in good),
                                            batcher.submit(goals_of(2, negative=True), "bad"),
                                            return_exceptions=True)
            with pytest.raises(InvalidRequest):
                await batcher.submit(np.zeros((0, 5), np.float32), "k")
            results = outcomes[:-1]
            assert isinstance(outcomes[-1], RuntimeError)
            answered = batcher.answered()
        finally:
            await batcher.stop(grace_s=2.0)
        assert answered.requests == len(good) and answered.rows == sum(map(len, good))
        queue_s = [r.queue_s for r in results]
        compute_s = [r.compute_s for r in results]
        assert answered.queue.counts == histogram_of(queue_s)
        assert answered.compute.counts == histogram_of(compute_s)
        assert answered.queue.sum == pytest.approx(sum(queue_s))
        assert answered.compute.sum == pytest.approx(sum(compute_s))
        assert max(device.batch_sizes()) == 16 < len(good[-1])  # the 40-row request was split

    asyncio.run(scenario())


@pytest.mark.timeout(30)
def test_trajgen_errors_from_run_batch_pass_through() -> None:
    async def scenario() -> None:
        device = SpiralDevice(fail_with=InvalidRequest)
        async with running(device) as batcher:
            with pytest.raises(InvalidRequest) as info:
                await batcher.submit(goals_of(1, negative=True), "k")
            assert info.value.field == "goals"
            goals = goals_of(1)
            assert_result_matches(await batcher.submit(goals, "k"), goals)

    asyncio.run(scenario())


@pytest.mark.timeout(30)
def test_output_with_wrong_row_count_fails_the_batch() -> None:
    async def scenario() -> None:
        device = SpiralDevice(short_keys=("short",))
        async with running(device) as batcher:
            with pytest.raises(RuntimeError, match="run_batch returned 3 rows for a batch of 4"):
                await batcher.submit(goals_of(4), "short")
            goals = goals_of(4)
            assert_result_matches(await batcher.submit(goals, "fine"), goals)
            stats = batcher.stats()
            assert stats.failed_batches == 1 and stats.batches == 1 and stats.rows == 4

    asyncio.run(scenario())


# ---------------------------------------------------------------- stop and health


@pytest.mark.timeout(30)
@pytest.mark.parametrize("inline_max_rows", [0, 64])  # batches on the device thread, or inline
def test_stop_finishes_queued_work_then_refuses(inline_max_rows: int) -> None:
    async def scenario() -> None:
        device = SpiralDevice(sleep_s=0.05)
        batcher = Batcher(device, BatcherConfig(max_delay_s=0.0, inline_max_rows=inline_max_rows))
        await batcher.start()
        requests = [(f"key-{i}", goals_of(2)) for i in range(5)]
        tasks = [asyncio.create_task(batcher.submit(g, k)) for k, g in requests]
        await asyncio.sleep(0.01)
        await batcher.stop(grace_s=5.0)
        for (_, goals), task in zip(requests, tasks):
            assert_result_matches(await task, goals)
        with pytest.raises(NotReady):
            await batcher.submit(goals_of(1), "key-0")
        stats = batcher.stats()
        assert not stats.alive and stats.queued_rows == 0 and stats.batches == 5

    asyncio.run(scenario())


@pytest.mark.timeout(30)
def test_stop_fails_leftovers_with_not_ready_after_the_grace() -> None:
    async def scenario() -> None:
        device = SpiralDevice(sleep_s=0.4)
        batcher = Batcher(device, BatcherConfig(max_delay_s=0.0))
        await batcher.start()
        tasks = [asyncio.create_task(batcher.submit(goals_of(1), f"key-{i}")) for i in range(3)]
        await wait_until_running(device)
        started = time.monotonic()
        await batcher.stop(grace_s=0.1)
        assert time.monotonic() - started < 0.35  # did not wait for the running batch
        outcomes = await asyncio.gather(*tasks, return_exceptions=True)
        assert all(isinstance(o, NotReady) for o in outcomes), outcomes
        assert batcher.stats().queued_rows == 0
        await asyncio.sleep(0.5)  # the device thread finishes its batch and exits
        assert len(device.calls) == 1 and not batcher.stats().alive

    asyncio.run(scenario())


@pytest.mark.timeout(30)
def test_alive_turns_false_while_the_device_is_stuck() -> None:
    async def scenario() -> None:
        device = SpiralDevice(sleep_s=0.6)
        async with running(device, max_delay_s=0.0, stall_after_s=0.2) as batcher:
            assert batcher.stats().alive
            task = asyncio.create_task(batcher.submit(goals_of(1), "k"))
            await wait_until_running(device)
            await asyncio.sleep(0.35)
            assert not batcher.stats().alive  # stuck in run_batch longer than stall_after_s
            await task
            assert batcher.stats().alive
            await asyncio.sleep(0.3)
            assert batcher.stats().alive  # idle is not stuck

    asyncio.run(scenario())


# ---------------------------------------------------------------- inline batches


class ThreadLog:
    """A RunBatch around a SpiralDevice that records (rows, key, ran on the loop's thread)."""

    def __init__(self, device: SpiralDevice) -> None:
        self.device = device
        self.loop_thread: int | None = None  # set by the scenario, on the loop
        self.runs: list[tuple[int, Hashable, bool]] = []

    def __call__(self, goals: np.ndarray, key: Hashable) -> BatchOutput:
        self.runs.append((goals.shape[0], key, threading.get_ident() == self.loop_thread))
        return self.device(goals, key)


@contextlib.asynccontextmanager
async def running_logged(device: SpiralDevice, can_inline: Any = None,
                         **config: float) -> AsyncIterator[tuple[Batcher, ThreadLog]]:
    log = ThreadLog(device)
    log.loop_thread = threading.get_ident()
    batcher = Batcher(log, BatcherConfig(**config), can_inline=can_inline)  # type: ignore[arg-type]
    await batcher.start()
    try:
        yield batcher, log
    finally:
        await batcher.stop(grace_s=2.0)


@pytest.mark.timeout(30)
def test_small_batches_run_inline_on_the_loop_and_larger_ones_on_the_device_thread() -> None:
    async def scenario() -> None:
        device = SpiralDevice()
        async with running_logged(device, max_batch_rows=64, inline_max_rows=8) as (batcher, log):
            small = [goals_of(1) for _ in range(5)]
            results = await asyncio.gather(*(batcher.submit(g, "k") for g in small))
            for goals, result in zip(small, results):
                assert_result_matches(result, goals)
                assert result.batch_rows == 5 and result.compute_s > 0
            large = goals_of(9)
            assert_result_matches(await batcher.submit(large, "k"), large)
            edge = goals_of(8)
            assert_result_matches(await batcher.submit(edge, "k"), edge)
            stats = batcher.stats()
        assert log.runs == [(5, "k", True), (9, "k", False), (8, "k", True)]
        assert stats.batches == 3 and stats.rows == 22 and stats.alive

    asyncio.run(scenario())


@pytest.mark.timeout(30)
def test_no_batch_runs_inline_while_another_is_in_flight() -> None:
    # The rule for partial batches holds: rows that arrive while the device thread works wait
    # for it, and form the next batch, which then runs inline.
    async def scenario() -> None:
        device = SpiralDevice(sleep_s=0.2)
        async with running_logged(device, max_batch_rows=64, inline_max_rows=8) as (batcher, log):
            busy = asyncio.create_task(batcher.submit(goals_of(9), "k", timeout_s=30.0))
            await wait_until_running(device)
            waiting = [goals_of(1) for _ in range(3)]
            tasks = [asyncio.create_task(batcher.submit(g, "k", timeout_s=30.0)) for g in waiting]
            await asyncio.sleep(0.05)
            assert batcher.stats().queued_rows == 3  # not inline: a batch is in flight
            for goals, result in zip(waiting, await asyncio.gather(*tasks)):
                assert_result_matches(result, goals)
            await busy
        assert log.runs == [(9, "k", False), (3, "k", True)]

    asyncio.run(scenario())


@pytest.mark.timeout(30)
def test_full_batches_formed_behind_an_inline_one_run_inline_in_order() -> None:
    async def scenario() -> None:
        device = SpiralDevice()
        async with running_logged(device, max_batch_rows=1, inline_max_rows=1) as (batcher, log):
            requests = [goals_of(1) for _ in range(6)]
            results = await asyncio.gather(*(batcher.submit(g, "k") for g in requests))
            for goals, result in zip(requests, results):
                assert_result_matches(result, goals)
            assert batcher.stats().batches == 6
        assert log.runs == [(1, "k", True)] * 6
        np.testing.assert_array_equal(np.concatenate([g for _, g in device.calls]),
                                      np.concatenate(requests))

    asyncio.run(scenario())


@pytest.mark.timeout(30)
def test_a_full_batch_behind_a_running_one_goes_to_the_device_thread() -> None:
    # Inline, it would run on the loop while the device thread runs the first one.
    async def scenario() -> None:
        device = SpiralDevice(sleep_s=0.2)
        async with running_logged(device, lambda key, rows: key != "slow", max_batch_rows=4,
                                  inline_max_rows=4) as (batcher, log):
            slow = asyncio.create_task(batcher.submit(goals_of(4), "slow", timeout_s=30.0))
            await wait_until_running(device)
            goals = goals_of(4)
            assert_result_matches(await batcher.submit(goals, "fast", timeout_s=30.0), goals)
            await slow
        assert log.runs == [(4, "slow", False), (4, "fast", False)]

    asyncio.run(scenario())


@pytest.mark.timeout(30)
def test_can_inline_decides_which_batches_may_run_on_the_loop() -> None:
    asked: list[tuple[Hashable, int]] = []

    def can_inline(key: Hashable, rows: int) -> bool:
        asked.append((key, rows))
        return key != "cold"

    async def scenario() -> None:
        device = SpiralDevice()
        async with running_logged(device, can_inline, inline_max_rows=64) as (batcher, log):
            for key in ("cold", "warm"):
                goals = goals_of(2)
                assert_result_matches(await batcher.submit(goals, key), goals)
        assert log.runs == [(2, "cold", False), (2, "warm", True)]
        assert asked == [("cold", 2), ("warm", 2)]

    asyncio.run(scenario())
    with pytest.raises(TypeError, match="can_inline must be callable"):
        Batcher(SpiralDevice(), can_inline=3)  # type: ignore[arg-type]


@pytest.mark.timeout(30)
def test_a_failing_inline_batch_fails_only_its_own_requests() -> None:
    async def scenario() -> None:
        device = SpiralDevice(fail_with=ValueError)
        async with running_logged(device, max_delay_s=0.02, inline_max_rows=64) as (batcher, log):
            bad, good = goals_of(2, negative=True), goals_of(3)
            outcomes = await asyncio.gather(batcher.submit(bad, "bad"),
                                            batcher.submit(good, "good"),
                                            return_exceptions=True)
            assert isinstance(outcomes[0], RuntimeError)
            assert isinstance(outcomes[0].__cause__, ValueError)
            assert_result_matches(outcomes[1], good)
            stats = batcher.stats()
            assert stats.failed_batches == 1 and stats.batches == 1 and stats.alive
        assert all(inline for _, _, inline in log.runs) and len(log.runs) == 2

    asyncio.run(scenario())
