"""CPU pinning of the engine's threads (`trajgen.engine.affinity`), on real threads."""

from __future__ import annotations

import os
import threading

import pytest

from trajgen.engine import affinity

pytestmark = pytest.mark.skipif(not hasattr(os, "sched_setaffinity"),
                                reason="thread affinity is Linux-only")


def _in_thread(fn):
    """fn() on a fresh thread (a pin there cannot leak into the test's own thread)."""
    out: list = []
    thread = threading.Thread(target=lambda: out.append(fn()))
    thread.start()
    thread.join()
    return out[0]


def test_current_cpu_is_one_the_thread_may_use():
    assert affinity.current_cpu() in os.sched_getaffinity(0)


def test_pin_thread_pins_only_the_calling_thread_and_reports_what_it_had():
    everywhere = frozenset(os.sched_getaffinity(0))
    one = frozenset({max(everywhere)})

    def pin_and_look():
        before = affinity.pin_thread(one)
        return before, frozenset(os.sched_getaffinity(0))

    before, after = _in_thread(pin_and_look)
    assert before == everywhere and after == one
    assert frozenset(os.sched_getaffinity(0)) == everywhere  # this thread kept its CPUs
    assert affinity.pin_thread(None) is None


def test_a_refused_pin_changes_nothing():
    everywhere = frozenset(os.sched_getaffinity(0))
    assert _in_thread(lambda: affinity.pin_thread(frozenset({10_000}))) is None
    assert frozenset(os.sched_getaffinity(0)) == everywhere


def test_holds_nest_and_the_last_release_gives_the_cpus_back():
    def holds():
        everywhere = frozenset(os.sched_getaffinity(0))
        first = affinity.hold_one_cpu()
        second = affinity.hold_one_cpu()  # a second engine on the same loop: the same CPU
        seen = [frozenset(os.sched_getaffinity(0))]
        affinity.release_cpu()
        seen.append(frozenset(os.sched_getaffinity(0)))
        affinity.release_cpu()
        seen.append(frozenset(os.sched_getaffinity(0)))
        affinity.release_cpu()  # one too many: nothing is held, nothing changes
        seen.append(frozenset(os.sched_getaffinity(0)))
        return everywhere, first, second, seen

    everywhere, first, second, seen = _in_thread(holds)
    assert len(first) == 1 and first <= everywhere and second == first
    assert seen == [first, first, everywhere, everywhere]
