"""CPU affinity of the engine's threads: the event loop and the device thread on one CPU.

Every batch crosses from the event-loop thread to the batcher's device thread and back. On
separate CPUs each crossing wakes an idle CPU, which then runs cold (on a virtual machine, a halted
virtual CPU is woken by an interrupt through the hypervisor); on one CPU the thread that goes on
is the one the CPU switches to. The two threads share the GIL, so they rarely ran at once anyway;
JAX's own worker threads keep every CPU, so the kernels of a large batch still use them all.
docs/benchmarks.md (engine section) has the figures. Linux only: elsewhere nothing is pinned.
"""

from __future__ import annotations

import os
import threading

# os's affinity calls; None where the platform lacks them (only Linux has them).
_getaffinity = getattr(os, "sched_getaffinity", None)
_setaffinity = getattr(os, "sched_setaffinity", None)


def thread_cpus() -> frozenset[int] | None:
    """The CPUs the calling thread may run on; None where affinity is not supported."""
    if _getaffinity is None:
        return None
    return frozenset(_getaffinity(0))


def pin_thread(cpus: frozenset[int] | None) -> frozenset[int] | None:
    """Restrict the calling thread (only it: on Linux affinity is per thread) to `cpus`.

    Args:
      cpus: CPU numbers; None leaves the thread as it is.
    Returns:
      the thread's CPUs before the call (to restore them), or None when nothing was changed:
      cpus None, affinity unsupported, or the system refused (a container's cpuset, say).
    """
    if cpus is None or _setaffinity is None or _getaffinity is None:
        return None
    before = frozenset(_getaffinity(0))
    try:
        _setaffinity(0, cpus)
    except OSError:
        return None
    return before


# The CPUs of the thread that imported trajgen, normally every CPU of the process: where the
# engine's worker threads run, though the pinned loop thread they were created by has one.
PROCESS_CPUS = thread_cpus()

_lock = threading.Lock()
_holds: dict[int, tuple[int, frozenset[int]]] = {}  # thread ident -> (holds, CPUs before the first)


def current_cpu() -> int | None:
    """The CPU the calling thread runs on now (Linux: field 39 of /proc/thread-self/stat), or
    None where that cannot be read."""
    try:
        with open("/proc/thread-self/stat", encoding="ascii") as f:
            stat = f.read()
        return int(stat[stat.rindex(")") + 2 :].split()[36])
    except (OSError, ValueError, IndexError):
        return None


def hold_one_cpu() -> frozenset[int] | None:
    """Pin the calling thread to one CPU: the one it runs on (so that processes pinned this way
    spread as the scheduler spread them), else the highest it may use. Held until as many
    `release_cpu` calls, so that engines sharing an event loop share its CPU.

    Returns:
      the CPU as a set (for `pin_thread`), or None when the thread was not pinned.
    """
    ident = threading.get_ident()
    with _lock:
        held = _holds.get(ident)
        if held is not None:
            _holds[ident] = (held[0] + 1, held[1])
            return thread_cpus()
        cpus = thread_cpus()
        if not cpus:
            return None
        cpu = current_cpu()
        one = frozenset({cpu if cpu in cpus else max(cpus)})
        before = pin_thread(one)
        if before is None:
            return None
        _holds[ident] = (1, before)
        return one


def release_cpu() -> None:
    """Undo one `hold_one_cpu` of the calling thread; the last gives it its CPUs back."""
    ident = threading.get_ident()
    with _lock:
        held = _holds.pop(ident, None)
        if held is None:
            return
        if held[0] > 1:
            _holds[ident] = (held[0] - 1, held[1])
        else:
            pin_thread(held[1])
