"""Micro-batcher: a bounded, deadline-aware queue of goal rows in front of one device thread.

Batches are formed and settled on the event loop; the device thread only runs them. It never
touches a request: each object a request is made of stays on the event loop's thread (and CPU),
which under many small requests saves more than the queue bookkeeping costs there. Small batches
may run on the event loop itself, when configured (BatcherConfig.inline_max_rows).

Where a C compiler is found, setup.py compiles this module with mypyc: the event loop's share of
a small request costs 15-20 % less (docs/architecture.md, "Compiled modules"). Its classes
are then native: their declared attribute types are enforced at run time and their methods cannot
be replaced on an instance or the class. `trajgen.engine` runs this source instead where the
compiled module was built from another version of it, or TRAJGEN_PURE_PYTHON=1 asks for it.
"""

from __future__ import annotations

import asyncio
import bisect
import collections
import dataclasses
import enum
import heapq
import itertools
import math
import numbers
import threading
import time
from collections.abc import Callable, Hashable, Mapping, Sequence
from queue import SimpleQueue
from typing import Any, NamedTuple

import numpy as np
from mypy_extensions import mypyc_attr

from trajgen.errors import DeadlineExceeded, InvalidRequest, NotReady, Overloaded, TrajgenError
from trajgen.limits import GOAL_COLUMNS

# Goal rows are (x, y, theta, kappa0, kappa_f): the batcher only ever sees full rows. A key's rows
# may carry more columns after the goal (per-row inputs of its variant, e.g. a speed profile's
# numbers); all rows queued under one key must then have the same width.
GOAL_WIDTH = len(GOAL_COLUMNS)
# Bounds of the retry_after_s hint on Overloaded: at least a millisecond (a zero hint invites a
# busy retry loop), at most five seconds (beyond that the estimate is a guess and the client should
# back off on its own schedule).
RETRY_AFTER_MIN_S = 0.001
RETRY_AFTER_MAX_S = 5.0
# The hint when the queue is full before any batch has been timed: about one batch on a CPU.
UNMEASURED_RETRY_AFTER_S = 0.1
# The seconds-per-row estimate is total compute time over total rows of this many recent
# successful batches: long enough to smooth one slow batch, short enough to follow a change of load.
ROW_TIME_WINDOW = 16
# How long stop() waits for an exited device thread to finish joining (it only has to return).
JOIN_TIMEOUT_S = 1.0
# Entries the deadline heap may hold beyond twice its waiters before it drops finished ones.
DEADLINE_HEAP_SLACK = 64


# Batches handed to the device thread and not yet settled: the running one and at most one more,
# handed over only when it is full (see Batcher._dispatch).
MAX_IN_FLIGHT = 2


class Priority(enum.IntEnum):
    """Queue class of a request: queued REALTIME rows are dispatched before any BULK row."""

    REALTIME = 0
    BULK = 1


def _is_int(value: object) -> bool:
    return isinstance(value, numbers.Integral) and not isinstance(value, bool)


def _is_real(value: object) -> bool:
    # float and int first, without the ABC checks below (once per submit)
    if type(value) is float:
        return math.isfinite(value)
    if type(value) is int:
        return True
    return isinstance(value, numbers.Real) and not isinstance(value, bool) and math.isfinite(value)


@mypyc_attr(native_class=False)  # a plain class: __post_init__ checks the values' types itself
@dataclasses.dataclass(frozen=True)
class BatcherConfig:
    """Limits of one batcher.

    Attributes:
      max_batch_rows: goal rows per device execution (requests are split to fit).
      max_delay_s: how long a batch that is not full waits, after its oldest request arrived,
        for more rows of the same key before it is dispatched; 0 (the default) dispatches as
        soon as the device is free. Rows still share executions under load, as they queue
        while the device works; a delay only holds a lone request back (in process
        on docs/benchmarks.md's machine, 1 ms took one caller's 1-goal requests from 0.45 ms to
        1.5 ms at the median and cut 16 callers' throughput by a third, without gaining at 64).
      max_queue_rows: bound of the queue in goal rows (not requests); beyond it, Overloaded.
      default_timeout_s: per-request deadline when the caller gives none, seconds.
      stall_after_s: the device thread counts as stuck (stats().alive is False) when it holds a
        batch and has finished none for this long; keep it above the slowest batch.
      inline_max_rows: a batch of at most this many rows runs on the event loop itself, when the
        device thread holds no batch and the Batcher's can_inline allows it, instead of on the
        device thread; 0 (the default) never. It saves the two handoffs between threads of each
        batch (on docs/benchmarks.md's virtual machine each wakes an idle CPU, which then runs
        cold) but blocks the loop while the batch runs, and a batch that hangs there hangs the
        loop. In process it paid; served over gRPC it did not (docs/service.md).
    """

    max_batch_rows: int = 4096
    max_delay_s: float = 0.0
    max_queue_rows: int = 65536
    default_timeout_s: float = 1.0
    stall_after_s: float = 10.0
    inline_max_rows: int = 0

    def __post_init__(self) -> None:
        # The values as given: compiled, an attribute read as its declared type is converted
        # first (2.5 raises TypeError, True becomes 1) rather than checked here.
        values: dict[str, Any] = vars(self)
        for name in ("max_batch_rows", "max_queue_rows"):
            if not _is_int(values[name]) or values[name] < 1:
                raise ValueError(f"{name} must be an integer >= 1")
        if not _is_real(values["max_delay_s"]) or values["max_delay_s"] < 0:
            raise ValueError("max_delay_s must be a finite number >= 0")
        for name in ("default_timeout_s", "stall_after_s"):
            if not _is_real(values[name]) or values[name] <= 0:
                raise ValueError(f"{name} must be a finite number > 0")
        if not _is_int(values["inline_max_rows"]) or values["inline_max_rows"] < 0:
            raise ValueError("inline_max_rows must be an integer >= 0")


class BatchOutput(NamedTuple):
    """What a RunBatch returns for one batch.

    Attributes:
      arrays: name -> array whose leading dimension is the rows of the batch.
      padded_rows: rows actually executed (>= rows; the planner pads to a bucket).
    """

    arrays: dict[str, np.ndarray]
    padded_rows: int


# (goals `(rows, 5)` float32, variant key) -> BatchOutput; called on the device thread, or on the
# event loop for a batch that runs inline (BatcherConfig.inline_max_rows), never on both at once.
RunBatch = Callable[[np.ndarray, Hashable], BatchOutput]
# (variant key, rows) -> whether a batch of them may run inline on the event loop.
CanInline = Callable[[Hashable, int], bool]


class Result(NamedTuple):
    """The answer to one submit.

    Attributes:
      names: the names of run_batch's arrays, in its order.
      values: one array per name, each with leading dimension n = the request's rows, in the
        request's order. (Tuples, not a dict: a dict per request costs the event loop more than
        a small request's share of its batch.) With the Batcher's values_type, an instance of
        it whenever the names are its leading fields.
      queue_s: seconds from submit to the start of the first batch that ran it.
      compute_s: device seconds of the batches that ran it (summed when it was split).
      batch_rows: rows of the largest batch it ran in.
    """

    names: tuple[str, ...]
    values: tuple[np.ndarray, ...]
    queue_s: float
    compute_s: float
    batch_rows: int

    @property
    def arrays(self) -> dict[str, np.ndarray]:
        """name -> array (a new dict each time)."""
        return dict(zip(self.names, self.values))


class BatcherStats(NamedTuple):
    """A snapshot of the batcher for metrics and health.

    Attributes:
      queued_rows: goal rows waiting in the queue (not counting the running batch).
      queued_requests: requests with at least one row waiting.
      batches: successful run_batch calls.
      rows: goal rows of the successful batches.
      padded_rows: rows the successful batches executed, padding included.
      rejected: submits refused with Overloaded (queue full or deadline out of reach).
      expired: requests that got DeadlineExceeded.
      cancelled: requests whose caller was cancelled.
      failed_batches: run_batch calls that raised or returned a malformed output.
      alive: the device thread runs and, holding a batch, finished one within stall_after_s.
      estimated_row_time_s: measured device seconds per goal row; None before the first batch.
    """

    queued_rows: int
    queued_requests: int
    batches: int
    rows: int
    padded_rows: int
    rejected: int
    expired: int
    cancelled: int
    failed_batches: int
    alive: bool
    estimated_row_time_s: float | None


class LatencyHistogram:
    """Seconds counted into fixed buckets by the event loop, without a lock.

    Compiled with the batcher, which observes every request it answers: an observation costs the
    loop no interpreted call (`metrics.RequestTally` exports them). A reader on another thread
    copies `counts`.

    Attributes:
      bounds: `(B,)` increasing upper bounds; a value v is counted in the first bound >= v.
      counts: `(B + 1,)` non-cumulative counts, the last one beyond every bound (+Inf).
      sum: sum of the observations.
    """

    def __init__(self, bounds: Sequence[float]) -> None:
        self.bounds: tuple[float, ...] = tuple(bounds)
        self.counts: list[int] = [0] * (len(self.bounds) + 1)
        self.sum = 0.0

    def observe(self, value: float, count: int = 1) -> None:
        """Count `value`, `count` times."""
        self.counts[bisect.bisect_left(self.bounds, value)] += count
        self.sum += value * count


class Answered(NamedTuple):
    """The requests a batcher answered with a result (not an error) since it was made.

    Attributes:
      requests: how many.
      rows: their goal rows.
      queue: their queue_s (Result.queue_s), live: it goes on counting.
      compute: their compute_s (Result.compute_s), live.
    """

    requests: int
    rows: int
    queue: LatencyHistogram
    compute: LatencyHistogram


class _State(enum.Enum):
    NEW = "new"
    RUNNING = "running"
    DRAINING = "draining"
    STOPPED = "stopped"


class _Outcome(enum.Enum):
    """How a request left the batcher; set exactly once, on the event loop."""

    DONE = "done"
    FAILED = "failed"
    EXPIRED = "expired"
    CANCELLED = "cancelled"
    STOPPED = "stopped"


# (names, values) of some rows of a request: a Result's arrays, before they are whole.
_Piece = tuple[tuple[str, ...], tuple[np.ndarray, ...]]


@dataclasses.dataclass(eq=False, slots=True)
class _Request:
    """One submit. Fields after `future` change on the event loop, as the batcher serves it.

    `submit` passes the fields up to `future` by position: a call with nine keywords costs the
    event loop 0.3 us more per request.
    """

    goals: np.ndarray  # (n, 5) float32, the batcher's own copy
    rows: int  # n
    key: Hashable
    priority: Priority
    seq: int  # submit order, for age
    submitted_at: float  # time.monotonic()
    timeout_s: float
    deadline: float  # time.monotonic()
    future: asyncio.Future[Result]
    next_row: int = 0  # rows handed to batches so far
    outcome: _Outcome | None = None
    pieces: list[_Piece] | None = None  # of a split request, once rows ran
    rows_done: int = 0
    queue_s: float | None = None
    compute_s: float = 0.0
    batch_rows: int = 0


# (request, start, stop, offset): rows start:stop of the request, placed at offset in a batch. A
# plain tuple: the event loop makes one per request of every batch.
_Segment = tuple[_Request, int, int, int]


class _Batch(NamedTuple):
    """Rows handed to the device thread (or run inline); formed and settled on the event loop."""

    key: Hashable
    segments: list[_Segment]
    rows: int
    goals: np.ndarray  # (rows, w) float32: the segments' rows, in order
    inline: bool  # run on the event loop (BatcherConfig.inline_max_rows)


class _Ran(NamedTuple):
    """What the device thread hands back for a batch.

    Attributes:
      names: the names of run_batch's arrays (empty when it failed).
      values: `(rows, ...)` numpy copies of its arrays, one per name.
      padded_rows: rows executed, padding included.
      error: the exception for the batch's requests, or None.
      started: time.monotonic() when run_batch was called.
      finished: time.monotonic() when its outputs were on the host.
    """

    names: tuple[str, ...]
    values: tuple[np.ndarray, ...]
    padded_rows: int
    error: Exception | None
    started: float
    finished: float


# (future, result, exception) to settle on the event loop.
_Settlement = tuple["asyncio.Future[Result]", "Result | None", "BaseException | None"]


def _settle_all(settlements: list[_Settlement]) -> None:
    """Runs on the event loop: resolve each future that nobody has given up on."""
    for future, result, error in settlements:
        if future.done():
            continue
        if error is not None:
            future.set_exception(error)
        else:
            assert result is not None, "a settlement has a result or an error"
            future.set_result(result)


def _clamp_retry_after(seconds: float) -> float:
    return min(max(seconds, RETRY_AFTER_MIN_S), RETRY_AFTER_MAX_S)


def _check_goals(goals: Any, *, owned: bool = False) -> np.ndarray:
    """Validate and copy the goals of a submit.

    Args:
      goals: `(n, w)` float array, n >= 1, w >= 5 (the goal, then any per-row inputs).
      owned: the caller hands `goals` over: a valid float32 C-contiguous array is taken as it is.
    Returns:
      `(n, w)` float32, a fresh C-contiguous copy (the caller may reuse its buffer) unless owned.
    """
    if (owned and type(goals) is np.ndarray and goals.dtype == np.float32 and goals.ndim == 2
            and goals.shape[0] >= 1 and goals.shape[1] >= GOAL_WIDTH
            and goals.flags.c_contiguous):
        return goals
    try:
        array = np.asarray(goals)
    except (TypeError, ValueError) as exc:  # ragged nested lists, objects numpy cannot read
        message = f"goals must be an (n, {GOAL_WIDTH}) float array: {exc}"
        raise InvalidRequest(message, field="goals") from exc
    if array.dtype.kind != "f":
        raise InvalidRequest(f"goals must be a float array, got dtype {array.dtype}", field="goals")
    if array.ndim != 2 or array.shape[1] < GOAL_WIDTH:
        raise InvalidRequest(
            f"goals must have shape (n, {GOAL_WIDTH}) (or more columns), got {array.shape}",
            field="goals",
        )
    if array.shape[0] < 1:
        raise InvalidRequest("goals must have at least 1 row", field="goals")
    return np.array(array, dtype=np.float32, order="C", copy=True)


def _check_timeout(timeout_s: Any) -> float:
    if not _is_real(timeout_s) or timeout_s <= 0:
        raise InvalidRequest(
            f"timeout_s must be a finite number > 0, got {timeout_s!r}", field="timeout_s"
        )
    return float(timeout_s)


def _check_priority(priority: Any) -> Priority:
    if type(priority) is Priority:
        return priority
    try:
        return Priority(priority)
    except ValueError:
        raise InvalidRequest(f"unknown priority {priority!r}", field="priority") from None


def _check_output(output: Any, rows: int) -> tuple[dict[str, np.ndarray], int]:
    """Validate what run_batch returned for a batch of `rows` rows.

    Returns:
      arrays as numpy (each `(rows, ...)`) and padded_rows.
    Raises:
      RuntimeError naming what is wrong.
    """
    if not isinstance(output, tuple) or len(output) != 2:
        raise RuntimeError(f"run_batch must return a BatchOutput, got {type(output).__name__}")
    arrays, padded_rows = output
    if not isinstance(arrays, Mapping):
        raise RuntimeError(f"run_batch must return a dict of arrays, got {type(arrays).__name__}")
    if not _is_int(padded_rows) or padded_rows < rows:
        raise RuntimeError(f"run_batch reported padded_rows={padded_rows!r} for a batch of {rows}")
    checked: dict[str, np.ndarray] = {}
    for name, value in arrays.items():
        try:
            # For jax outputs this is the device-to-host copy, so it is timed as device work.
            array = np.asarray(value)
        except Exception as exc:
            raise RuntimeError(f"run_batch returned array {name!r} that is not an array") from exc
        if array.ndim == 0:
            raise RuntimeError(f"run_batch returned a scalar {name!r} for a batch of {rows}")
        if array.shape[0] != rows:
            raise RuntimeError(
                f"run_batch returned {array.shape[0]} rows for a batch of {rows} (array {name!r})"
            )
        checked[name] = array
    return checked, int(padded_rows)


def _batch_error(error: Exception, rows: int) -> Exception:
    """The exception for the requests of a failed batch: TrajgenError as is, others wrapped."""
    if isinstance(error, TrajgenError):
        return error
    wrapped = RuntimeError(f"run_batch failed on a batch of {rows} rows: {error!r}")
    wrapped.__cause__ = error
    return wrapped


def _typed(values: tuple[np.ndarray, ...], values_type: Any) -> tuple[np.ndarray, ...]:
    """values as an instance of values_type (None: as they are), its other fields None."""
    if values_type is None:
        return values
    return tuple.__new__(values_type, values + (None,) * (len(values_type._fields) - len(values)))


def _values_type_for(names: tuple[str, ...], values_type: Any) -> Any:
    """values_type where names are its leading fields (whose values the batch gives), else None."""
    if values_type is None or names != values_type._fields[:len(names)]:
        return None
    return values_type


def _assemble(request: _Request, values_type: Any = None) -> Result:
    """Concatenate the pieces of a finished request, in row order (as values_type, where its
    leading fields are the pieces' names)."""
    pieces = request.pieces
    assert pieces, "a finished split request has pieces"
    names, values = pieces[0]
    if any(piece_names != names for piece_names, _ in pieces):
        raise ValueError(f"its batches returned different arrays: {[p[0] for p in pieces]}")
    if len(pieces) > 1:
        values = tuple(np.concatenate(parts) for parts in zip(*(p[1] for p in pieces)))
    return Result(
        names=names,
        values=_typed(values, _values_type_for(names, values_type)),
        queue_s=request.queue_s if request.queue_s is not None else 0.0,
        compute_s=request.compute_s,
        batch_rows=request.batch_rows,
    )


class Batcher:
    """Coalesces goal rows of concurrent requests into batches run by one device thread.

    Everything but running a batch happens on the event loop: queueing, admission, deadlines,
    forming a batch (its rows concatenated) and settling its requests. The device thread takes
    batches from a queue, runs them and hands the outputs back with loop.call_soon_threadsafe, so
    no lock guards the queue and no request object crosses to the device thread's CPU. Queued
    work leaves the queue as soon as its caller gives up (deadline or cancellation), so a storm of
    abandoned requests cannot clog it.

    Dispatch: when the device is free, queued rows go at the end of the current loop iteration
    (rows submitted in the same iteration share the batch; with max_delay_s > 0 a batch that is
    not full waits for company up to that long). While it runs, only a full batch is handed over
    behind it (MAX_IN_FLIGHT), so that the device does not wait for the loop between full
    batches; a partial one waits for the device to finish, gathering the rows that arrive
    meanwhile. A batch handed over goes before rows that arrive later, REALTIME ones included
    (one batch at most), and runs whole: a request of it that expires or is cancelled is
    answered at once, its rows' results discarded.

    With config.inline_max_rows, a small batch formed while the device thread holds none runs on
    the event loop, in the iteration that forms it, and its requests are settled in the next
    one. It counts as in flight until then, so the rules above hold: a partial batch waits for
    it, and a full one may be formed behind it (and runs inline too).

    Args:
      run_batch: the compiled computation; called on the device thread (or inline).
      config: limits; see BatcherConfig.
      can_inline: `(key, rows) -> bool`, asked before a batch within config.inline_max_rows runs
        inline (the engine allows only buckets that are compiled); None allows every one.
      values_type: a NamedTuple class (its fields after the given ones defaulting to None), or
        None: each Result.values is built as an instance of it, when run_batch's names are its
        leading fields, so that a caller who wants one (the engine: `Plan`) does not build a
        second object per request from the tuple (Result.values stays a plain tuple otherwise).
      latency_bounds: the buckets (seconds) of the queue and compute histograms of the requests
        it answers (`answered`); none: only their counts and sums.
    """

    def __init__(self, run_batch: RunBatch, config: BatcherConfig = BatcherConfig(), *,
                 can_inline: CanInline | None = None, values_type: Any = None,
                 latency_bounds: Sequence[float] = ()) -> None:
        if not callable(run_batch):
            raise TypeError("run_batch must be callable")
        if can_inline is not None and not callable(can_inline):
            raise TypeError("can_inline must be callable or None")
        if values_type is not None and not (isinstance(values_type, type)
                                            and issubclass(values_type, tuple)
                                            and hasattr(values_type, "_fields")):
            raise TypeError("values_type must be a NamedTuple class or None")
        self._run_batch = run_batch
        self._values_type: Any = values_type
        self._can_inline = can_inline
        self._config = config
        self._state = _State.NEW
        self._loop: asyncio.AbstractEventLoop | None = None
        self._loop_thread = 0  # threading.get_ident() of self._loop's thread
        # (Not `_thread`: mypyc's C name for that attribute, `__thread`, is a C keyword.)
        self._device_thread: threading.Thread | None = None
        self._exited: asyncio.Event | None = None
        self._drained: asyncio.Event | None = None  # set, while draining, once nothing is left
        # priority -> key -> requests in submit order; entries retired meanwhile are skipped lazily.
        self._queues: dict[Priority, dict[Hashable, collections.deque[_Request]]] = {
            p: {} for p in Priority
        }
        self._seq = 0
        self._queued_rows = 0
        self._queued_requests = 0
        self._priority_rows = [0 for _ in Priority]
        self._key_rows: dict[Hashable, int] = {}
        self._key_width: dict[Hashable, int] = {}  # columns of the queued rows of each key
        # To the device thread: batches, then None to make it exit.
        self._inbox: SimpleQueue[_Batch | None] = SimpleQueue()
        self._in_flight: collections.deque[_Batch] = collections.deque()  # handed over, unsettled
        self._in_flight_rows = 0
        self._on_device = 0  # batches of _in_flight the device thread holds (the others ran inline)
        self._dispatch_handle: asyncio.Handle | None = None  # _dispatch_soon, scheduled
        self._delay_timer: asyncio.TimerHandle | None = None
        self._delay_until = math.inf
        # The last hand-over to an idle device or settled batch: about when the device started
        # on the oldest batch in flight (for the wait estimate and the watchdog).
        self._progress_at = time.monotonic()
        self._timings: collections.deque[tuple[float, int]] = collections.deque()
        self._timed_s = 0.0
        self._timed_rows = 0
        self._batches = 0
        self._rows = 0
        self._padded_rows = 0
        self._rejected = 0
        self._expired = 0
        self._cancelled = 0
        self._failed_batches = 0
        self._answered = 0
        self._answered_rows = 0
        self._queue_latency = LatencyHistogram(latency_bounds)
        self._compute_latency = LatencyHistogram(latency_bounds)
        # Deadlines of the requests awaited on the event loop (see _watch_deadline).
        self._deadlines: list[list[Any]] = []  # [deadline, seq, request or None]
        self._waiters = 0
        self._sweep_timer: asyncio.TimerHandle | None = None
        self._sweep_at = math.inf

    # ---------------------------------------------------------------- lifecycle

    async def start(self) -> None:
        """Start the device thread on the running event loop; a second call does nothing."""
        loop = asyncio.get_running_loop()
        if self._state is _State.RUNNING:
            if loop is not self._loop:
                raise RuntimeError("Batcher was started on another event loop")
            return
        if self._state is not _State.NEW:
            raise RuntimeError("a stopped Batcher cannot be started again")
        self._loop = loop
        self._loop_thread = threading.get_ident()
        self._exited = asyncio.Event()
        self._drained = asyncio.Event()
        self._device_thread = threading.Thread(target=self._device_loop, name="trajgen-device",
                                               daemon=True)
        self._state = _State.RUNNING
        self._progress_at = time.monotonic()
        self._device_thread.start()

    async def stop(self, *, grace_s: float = 5.0) -> None:
        """Stop accepting, finish queued work within grace_s, then fail what is left with NotReady.

        Args:
          grace_s: seconds to let the device thread drain the queue (>= 0).
        """
        if not _is_real(grace_s) or grace_s < 0:
            raise ValueError("grace_s must be a finite number >= 0")
        if self._state is _State.NEW:
            self._state = _State.STOPPED
            return
        if self._state is not _State.RUNNING:
            return
        assert self._exited is not None and self._drained is not None
        assert self._device_thread is not None
        self._state = _State.DRAINING
        self._dispatch()  # the batching delay no longer applies
        if self._queued_rows or self._in_flight:
            try:
                await asyncio.wait_for(self._drained.wait(), timeout=grace_s)
            except TimeoutError:
                pass
        self._state = _State.STOPPED
        for handle in (self._dispatch_handle, self._delay_timer, self._sweep_timer):
            if handle is not None:
                handle.cancel()
        leftovers = [r for by_key in self._queues.values() for q in by_key.values() for r in q]
        leftovers += [segment[0] for batch in self._in_flight for segment in batch.segments]
        error = NotReady("the batcher stopped before the request finished")
        _settle_all([(r.future, None, error) for r in leftovers
                     if self._retire(r, _Outcome.STOPPED)])
        for by_key in self._queues.values():
            by_key.clear()
        drained = not self._on_device
        self._in_flight.clear()
        self._in_flight_rows = 0
        self._on_device = 0
        self._deadlines.clear()
        self._inbox.put(None)  # behind any batch handed over: the thread exits after it
        if drained:  # otherwise it is still inside run_batch; a daemon, it exits when that returns
            try:
                await asyncio.wait_for(self._exited.wait(), timeout=JOIN_TIMEOUT_S)
            except TimeoutError:
                return
            self._device_thread.join(timeout=JOIN_TIMEOUT_S)

    # ---------------------------------------------------------------- submit

    async def submit(
        self,
        goals: np.ndarray,
        key: Hashable,
        *,
        timeout_s: object = None,
        priority: object = Priority.REALTIME,
        owned: bool = False,
    ) -> Result:
        """Queue goal rows and wait for their results.

        Args:
          goals: `(n, 5)` float rows (x, y, theta, kappa0, kappa_f), n >= 1.
          key: the compiled variant; rows of different keys never share a batch.
          timeout_s: deadline from now, seconds (a finite number > 0); default
            config.default_timeout_s.
          priority: a Priority or its value; REALTIME rows are dispatched before BULK rows.
          (Both typed object: they are checked here, in the same way where mypyc compiled this.)
          owned: the caller gives `goals` up (it will not touch the array again), so a float32
            C-contiguous array is queued without a copy; by default the batcher copies.
        Returns:
          Result whose arrays have leading dimension n, in the order of `goals`.
        Raises:
          InvalidRequest: bad goals, timeout_s or priority.
          NotReady: not started, or stopping.
          Overloaded: the queue is full, or the measured backlog cannot finish before the deadline.
          DeadlineExceeded: the deadline passed before the result was ready.
        """
        rows_array = _check_goals(goals, owned=owned)
        rows = rows_array.shape[0]
        if rows > self._config.max_queue_rows:
            raise InvalidRequest(
                f"goals has {rows} rows; this batcher queues at most "
                f"{self._config.max_queue_rows}",
                field="goals",
            )
        timeout = self._config.default_timeout_s if timeout_s is None else _check_timeout(timeout_s)
        level = _check_priority(priority)
        if self._state is not _State.RUNNING:
            raise NotReady(
                "the batcher is not started" if self._state is _State.NEW
                else "the batcher is stopping"
            )
        # Whether this runs on the loop that started the batcher, without
        # asyncio.get_running_loop(): on Python 3.11 that makes a getpid() system call (653 ns
        # against 76 ns for this check on docs/benchmarks.md's family 25 VM, about 3 % of a 1-goal
        # request's time on the event loop). A thread runs one loop at a time, so self._loop
        # running on its thread is the running loop.
        loop = self._loop
        if loop is None or threading.get_ident() != self._loop_thread or not loop.is_running():
            raise RuntimeError("submit must run on the event loop that started the Batcher")
        width = self._key_width.get(key)  # an unhashable key raises here, before queueing
        if width is not None and width != rows_array.shape[1]:
            raise InvalidRequest(  # they would share a batch, which needs one width
                f"rows of this key have {width} columns, got {rows_array.shape[1]}",
                field="goals",
            )
        now = time.monotonic()
        self._admit(rows, level, timeout, now)
        if width is None:
            self._key_width[key] = rows_array.shape[1]
        request = _Request(rows_array, rows, key, level, self._seq, now, timeout, now + timeout,
                           loop.create_future())
        self._seq += 1
        self._enqueue(request)
        if self._dispatch_handle is None and len(self._in_flight) < MAX_IN_FLIGHT:
            self._dispatch_handle = loop.call_soon(self._dispatch_soon)
        # Its deadline withdraws it (`_expire`, from `_sweep`); a caller that gives up withdraws
        # it at once. (Awaited here rather than in a helper coroutine: one frame less per request.)
        future = request.future
        watch = self._watch_deadline(request)
        try:
            return await future
        except asyncio.CancelledError:
            if self._retire(request, _Outcome.CANCELLED):
                self._cancelled += 1
            if future.done() and not future.cancelled():
                future.exception()  # settled just now; mark it retrieved so nothing warns
            future.cancel()
            raise
        finally:
            self._waiters -= 1
            watch[2] = None  # the heap no longer holds the request, nor its result

    def _admit(self, rows: int, priority: Priority, timeout_s: float, now: float) -> None:
        """Raise Overloaded if the request does not fit or cannot finish in time."""
        limit = self._config.max_queue_rows
        row_time = self._row_time()
        if self._queued_rows + rows > limit:
            self._rejected += 1
            excess = self._queued_rows + rows - limit
            hint = UNMEASURED_RETRY_AFTER_S if row_time is None else excess * row_time
            raise Overloaded(
                f"queue full: {self._queued_rows} goal rows queued, {rows} more would exceed "
                f"the bound of {limit}",
                retry_after_s=_clamp_retry_after(hint),
            )
        if row_time is None:
            return  # nothing measured yet: no estimate, admit
        # Rows dispatched before this one: queued rows of its priority or higher, then its own,
        # after what is left of the batches in flight. With its own rows it is the time to finish.
        ahead = sum(self._priority_rows[: priority + 1])
        in_flight_left = 0.0
        if self._in_flight_rows:
            in_flight_left = max(0.0, self._in_flight_rows * row_time
                                 - (now - self._progress_at))
        wait_s = (ahead + rows) * row_time + in_flight_left
        if wait_s > timeout_s:
            self._rejected += 1
            raise Overloaded(
                f"estimated wait {wait_s:.3f} s exceeds the deadline of {timeout_s:.3f} s",
                retry_after_s=_clamp_retry_after(wait_s - timeout_s),
            )

    def _enqueue(self, request: _Request) -> None:
        """Append to its queue and count its rows."""
        by_key = self._queues[request.priority]
        queue = by_key.get(request.key)
        if queue is None:
            queue = by_key[request.key] = collections.deque()
        queue.append(request)
        self._count_queued(request.priority, request.key, request.rows)
        self._queued_requests += 1

    # ------------------------------------------------- deadlines (on the event loop)
    #
    # One timer for all waiting requests, armed at the earliest deadline of a heap of
    # [deadline, seq, request] entries, instead of a timer handle per request: asyncio orders its
    # timers with a comparison written in Python and keeps cancelled ones in its heap, which cost
    # the event loop ~10 % of its throughput under many small requests (lists compare in C, and
    # seq is unique, so the request is never compared). A waiter that returns empties its entry's
    # request slot; empty entries stay until the heap holds twice as many entries as waiters,
    # then it is rebuilt (amortised O(1) per request; only waiting requests are held).

    def _watch_deadline(self, request: _Request) -> list[Any]:
        """Add the request's deadline; returns its heap entry."""
        self._waiters += 1
        deadlines = self._deadlines
        if len(deadlines) > 2 * self._waiters + DEADLINE_HEAP_SLACK:
            deadlines[:] = [e for e in deadlines if e[2] is not None]
            heapq.heapify(deadlines)
        entry = [request.deadline, request.seq, request]
        heapq.heappush(deadlines, entry)
        if request.deadline < self._sweep_at:
            self._arm_sweep(request.deadline)
        return entry

    def _arm_sweep(self, at: float) -> None:
        assert self._loop is not None
        if self._sweep_timer is not None:
            self._sweep_timer.cancel()
        self._sweep_at = at
        self._sweep_timer = self._loop.call_later(max(0.0, at - time.monotonic()), self._sweep)

    def _sweep(self) -> None:
        """At the earliest deadline: expire every request whose deadline has passed, then arm
        the timer for the next one still waiting."""
        self._sweep_timer, self._sweep_at = None, math.inf
        deadlines = self._deadlines
        now = time.monotonic()
        while deadlines and (deadlines[0][0] <= now or deadlines[0][2] is None):
            _, _, request = heapq.heappop(deadlines)
            if request is not None:
                self._expire(request)
        if deadlines:
            self._arm_sweep(deadlines[0][0])

    def _expire(self, request: _Request) -> None:
        """At the request's deadline: fail it unless it already finished. Queued, it leaves the
        queue; in flight, its rows still run and their results are discarded."""
        if self._retire(request, _Outcome.EXPIRED):
            self._expired += 1
            if not request.future.done():
                request.future.set_exception(DeadlineExceeded(
                    f"the request did not finish within its deadline of {request.timeout_s:.3g} s"))

    # ---------------------------------------------------------------- bookkeeping

    def _count_queued(self, priority: Priority, key: Hashable, rows: int) -> None:
        """Add `rows` (negative to remove) to the queued-row counters of a priority and key."""
        self._queued_rows += rows
        self._priority_rows[priority] += rows
        left = self._key_rows.get(key, 0) + rows
        if left:
            self._key_rows[key] = left
        else:
            self._key_rows.pop(key, None)
            self._key_width.pop(key, None)

    def _retire(self, request: _Request, outcome: _Outcome) -> bool:
        """Mark the request finished and drop its queued rows; False when it already was."""
        if request.outcome is not None:
            return False
        request.outcome = outcome
        remaining = request.rows - request.next_row
        if remaining:
            self._count_queued(request.priority, request.key, -remaining)
            self._queued_requests -= 1
        return True

    def _row_time(self) -> float | None:
        return self._timed_s / self._timed_rows if self._timed_rows else None

    def _record_timing(self, seconds: float, rows: int) -> None:
        self._timings.append((seconds, rows))
        self._timed_s += seconds
        self._timed_rows += rows
        if len(self._timings) > ROW_TIME_WINDOW:
            old_s, old_rows = self._timings.popleft()
            self._timed_s -= old_s
            self._timed_rows -= old_rows

    def _head(self) -> _Request | None:
        """The next request to serve: highest priority, then oldest. Drops retired heads."""
        for level in Priority:
            by_key = self._queues[level]
            best: _Request | None = None
            for key in list(by_key):
                queue = by_key[key]
                while queue and queue[0].outcome is not None:
                    queue.popleft()
                if not queue:
                    del by_key[key]
                elif best is None or queue[0].seq < best.seq:
                    best = queue[0]
            if best is not None:
                return best
        return None

    def _take(self, key: Hashable, now: float) -> tuple[list[_Segment], list[_Settlement]]:
        """Move up to max_batch_rows queued rows of `key` into a batch, by priority then age.

        Returns:
          the segments of the batch, and DeadlineExceeded settlements for expired requests skipped.
        """
        budget = self._config.max_batch_rows
        segments: list[_Segment] = []
        expired: list[_Settlement] = []
        offset = 0
        for level in Priority:
            queue = self._queues[level].get(key)
            taken = 0  # rows of this level, counted out of the queue once
            while queue and budget:
                request = queue[0]
                if request.outcome is not None:
                    queue.popleft()
                    continue
                if now >= request.deadline:
                    self._retire(request, _Outcome.EXPIRED)
                    self._expired += 1
                    error = DeadlineExceeded(
                        f"the deadline of {request.timeout_s:.3g} s passed while the request "
                        "was queued"
                    )
                    expired.append((request.future, None, error))
                    queue.popleft()
                    continue
                take = min(budget, request.rows - request.next_row)
                start = request.next_row
                request.next_row += take
                segments.append((request, start, start + take, offset))
                offset += take
                taken += take
                budget -= take
                if request.next_row == request.rows:
                    self._queued_requests -= 1
                    queue.popleft()
            if taken:
                self._count_queued(level, key, -taken)
            if queue is not None and not queue:
                del self._queues[level][key]
        return segments, expired

    # ---------------------------------------------------------------- dispatch (event loop)

    def _dispatch_soon(self) -> None:
        """The end of the loop iteration in which rows were submitted: dispatch them."""
        self._dispatch_handle = None
        self._dispatch()

    def _dispatch(self) -> None:
        """Hand the device thread the batches it can take now (see the class docstring)."""
        if self._state is _State.STOPPED:
            return
        max_rows = self._config.max_batch_rows
        while len(self._in_flight) < MAX_IN_FLIGHT and self._queued_rows:
            head = self._head()
            if head is None:
                return
            full = self._key_rows.get(head.key, 0) >= max_rows
            if self._in_flight and not full:
                return  # after the running batch, with the rows that arrive meanwhile
            now = time.monotonic()
            due = head.submitted_at + self._config.max_delay_s
            if now < due and not full and self._state is _State.RUNNING:
                self._delay_until_due(due)
                return
            segments, expired = self._take(head.key, now)
            if expired:
                _settle_all(expired)
            if not segments:
                continue
            goals = np.concatenate([request.goals if stop - start == request.rows
                                    else request.goals[start:stop]
                                    for request, start, stop, _ in segments])
            rows = goals.shape[0]
            # Not while the device thread holds a batch: batches finish in the order formed.
            inline = not self._on_device and self._runs_inline(head.key, rows)
            batch = _Batch(head.key, segments, rows, goals, inline)
            if not self._in_flight:
                self._progress_at = now
            self._in_flight.append(batch)
            self._in_flight_rows += rows
            if inline:
                assert self._loop is not None
                self._loop.call_soon(self._finish, batch, self._run(batch))
            else:
                self._on_device += 1
                self._inbox.put(batch)

    def _runs_inline(self, key: Hashable, rows: int) -> bool:
        """A batch of `rows` rows of `key` is small enough to run on the event loop, and
        can_inline allows it."""
        if rows > self._config.inline_max_rows:
            return False
        return self._can_inline is None or bool(self._can_inline(key, rows))

    def _delay_until_due(self, due: float) -> None:
        """Dispatch again at `due`, the head's end of its batching delay (unless due sooner)."""
        if self._delay_timer is not None:
            if self._delay_until <= due:
                return
            self._delay_timer.cancel()
        assert self._loop is not None
        self._delay_until = due
        self._delay_timer = self._loop.call_later(max(0.0, due - time.monotonic()),
                                                  self._on_delay)

    def _on_delay(self) -> None:
        self._delay_timer, self._delay_until = None, math.inf
        self._dispatch()

    def _finish(self, batch: _Batch, ran: _Ran) -> None:
        """On the event loop: settle the requests of a batch the device thread ran."""
        if self._state is _State.STOPPED:
            return  # its requests were failed with NotReady
        in_flight = self._in_flight
        assert in_flight and in_flight[0] is batch, "batches finish in the order handed over"
        in_flight.popleft()
        self._in_flight_rows -= batch.rows
        if not batch.inline:
            self._on_device -= 1
        self._progress_at = ran.finished
        # The next batch first: the device works while the loop settles this one's requests
        # (an inline one runs here, before them).
        if self._queued_rows:
            self._dispatch()
        compute_s = ran.finished - ran.started
        error = ran.error
        if error is not None:
            self._failed_batches += 1
            _settle_all([(request.future, None, error) for request, *_ in batch.segments
                         if not request.future.done() and self._retire(request, _Outcome.FAILED)])
        else:
            self._batches += 1
            self._rows += batch.rows
            self._padded_rows += ran.padded_rows
            self._record_timing(compute_s, batch.rows)
            names, values = ran.names, ran.values
            segments = batch.segments
            values_type = _values_type_for(names, self._values_type)
            answered = answered_rows = 0  # requests settled in one piece here, and their rows
            # Views of the copy. When every segment is one row (small requests), each array's
            # row views are cut at once, in C (and made values_type at once, also in C: its
            # missing fields from one endless iterator of None): cheaper for the loop than
            # slicing row by row.
            one_row_views: list[Any] | None = None
            if values and len(segments) == batch.rows:
                columns = [list(a[:, None]) for a in values]
                if values_type is None:
                    one_row_views = list(zip(*columns))
                else:
                    absent = [itertools.repeat(None)] * (len(values_type._fields) - len(values))
                    one_row_views = list(map(tuple.__new__, itertools.repeat(values_type),
                                             zip(*columns, *absent)))
            for request, start, stop, offset in segments:
                if request.outcome is not None or request.future.done():
                    # cancelled, expired or stopped meanwhile (a done future with no outcome: its
                    # task was cancelled and will retire it when told): discard
                    continue
                rows = stop - start
                if one_row_views is not None:
                    piece: tuple[np.ndarray, ...] = one_row_views[offset]
                else:
                    piece = tuple([a[offset:offset + rows] for a in values])
                    if rows == request.rows:
                        piece = _typed(piece, values_type)
                if rows == request.rows:  # in one piece
                    request.outcome = _Outcome.DONE  # _retire's work: nothing is queued
                    queue_s = ran.started - request.submitted_at
                    request.future.set_result(Result(names, piece, queue_s, compute_s,
                                                     batch.rows))
                    self._queue_latency.observe(queue_s)
                    answered += 1
                    answered_rows += rows
                    continue
                if request.queue_s is None:
                    request.queue_s = ran.started - request.submitted_at
                request.compute_s += compute_s
                request.batch_rows = max(request.batch_rows, batch.rows)
                if request.pieces is None:
                    request.pieces = []
                # (a one-row piece of a split request may be values_type: its arrays only)
                request.pieces.append((names, tuple(piece[:len(names)])))
                request.rows_done += rows
                if request.rows_done == request.rows and self._retire(request, _Outcome.DONE):
                    self._settle_split(request)
            if answered:  # their compute_s is the batch's: observed once, `answered` times
                self._answered += answered
                self._answered_rows += answered_rows
                self._compute_latency.observe(compute_s, answered)
        if self._state is _State.DRAINING and not self._queued_rows and not in_flight:
            assert self._drained is not None
            self._drained.set()

    def _settle_split(self, request: _Request) -> None:
        """Resolve a split request whose last rows ran: its pieces concatenated in row order."""
        try:
            result = _assemble(request, self._values_type)
        except Exception as exc:  # pieces that do not concatenate: fail this request only
            failure = RuntimeError(f"could not reassemble a split request: {exc!r}")
            failure.__cause__ = exc
            request.future.set_exception(failure)
        else:
            request.future.set_result(result)
            self._answered += 1
            self._answered_rows += request.rows
            self._queue_latency.observe(result.queue_s)
            self._compute_latency.observe(result.compute_s)
        request.pieces = None

    # ---------------------------------------------------------------- device thread

    def _post(self, callback: Callable[..., None], *args: Any) -> None:
        """Schedule callback(*args) on the event loop from the device thread."""
        assert self._loop is not None
        try:
            self._loop.call_soon_threadsafe(callback, *args)
        except RuntimeError:
            pass  # the loop is closed: nobody is waiting any more

    def _run(self, batch: _Batch) -> _Ran:
        """Run one batch (on the device thread, or inline); a failing batch fails only its own
        requests."""
        started = time.monotonic()
        try:
            output = self._run_batch(batch.goals, batch.key)
            # For jax outputs np.asarray is the device-to-host copy, so it is timed as device work.
            arrays, padded_rows = _check_output(output, batch.rows)
        except Exception as exc:
            return _Ran((), (), batch.rows, _batch_error(exc, batch.rows), started,
                        time.monotonic())
        finished = time.monotonic()
        # Copy the outputs once per array (run_batch may reuse its buffers next batch); each
        # request gets views of its rows, cut on the event loop.
        return _Ran(tuple(arrays), tuple([a.copy() for a in arrays.values()]), padded_rows, None,
                    started, finished)

    def _device_loop(self) -> None:
        """Body of the device thread: run the batches handed over until told to stop (None)."""
        try:
            while (batch := self._inbox.get()) is not None:
                self._post(self._finish, batch, self._run(batch))
        finally:
            if self._exited is not None:
                self._post(self._exited.set)

    # ---------------------------------------------------------------- stats

    def answered(self) -> Answered:
        """The requests answered with a result so far, with live histograms of their times."""
        return Answered(self._answered, self._answered_rows, self._queue_latency,
                        self._compute_latency)

    @property
    def queued_rows(self) -> int:
        """Goal rows waiting now (one read: for a gauge read at every scrape, from any thread)."""
        return self._queued_rows

    def stats(self) -> BatcherStats:
        """A snapshot of queue depth, counters and health (call it on the event loop)."""
        now = time.monotonic()
        thread_ok = self._device_thread is not None and self._device_thread.is_alive()
        progressing = not self._in_flight or now - self._progress_at <= self._config.stall_after_s
        return BatcherStats(
            queued_rows=self._queued_rows,
            queued_requests=self._queued_requests,
            batches=self._batches,
            rows=self._rows,
            padded_rows=self._padded_rows,
            rejected=self._rejected,
            expired=self._expired,
            cancelled=self._cancelled,
            failed_batches=self._failed_batches,
            alive=thread_ok and self._state is not _State.STOPPED and progressing,
            estimated_row_time_s=self._row_time(),
        )
