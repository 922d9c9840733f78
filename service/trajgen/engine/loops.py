"""The asyncio event loop the engine runs on: uvloop where it is installed, else asyncio's own.

The batched path does little per request besides scheduling: a future resolved, a task woken,
a callback run. uvloop does that in C (limits.DEFAULT_EVENT_LOOP gives the figures).
"""

from __future__ import annotations

import asyncio
import importlib.util
from collections.abc import Callable, Coroutine
from typing import Any, TypeVar

from trajgen.errors import InvalidRequest
from trajgen.limits import DEFAULT_EVENT_LOOP, EVENT_LOOP_CHOICES

T = TypeVar("T")


def resolve(kind: str = DEFAULT_EVENT_LOOP) -> str:
    """The loop `kind` ("auto", "uvloop" or "asyncio") stands for here: "uvloop" or "asyncio".

    Raises:
      InvalidRequest: an unknown kind, or "uvloop" where it is not installed.
    """
    if kind not in EVENT_LOOP_CHOICES:
        raise InvalidRequest(f"event_loop must be one of {', '.join(EVENT_LOOP_CHOICES)}, got "
                             f"{kind!r}", field="event_loop")
    installed = importlib.util.find_spec("uvloop") is not None
    if kind == "uvloop" and not installed:
        raise InvalidRequest("event_loop is uvloop, which is not installed (pip install uvloop)",
                             field="event_loop")
    return "uvloop" if kind == "uvloop" or (kind == "auto" and installed) else "asyncio"


def loop_factory(kind: str = DEFAULT_EVENT_LOOP) -> Callable[[], asyncio.AbstractEventLoop]:
    """A function that makes a new event loop of `kind` (see `resolve`)."""
    if resolve(kind) == "uvloop":
        import uvloop

        return uvloop.new_event_loop
    return asyncio.new_event_loop


def run(main: Coroutine[Any, Any, T], kind: str = DEFAULT_EVENT_LOOP) -> T:
    """`asyncio.run(main)` on a new event loop of `kind` (see `resolve`)."""
    with asyncio.Runner(loop_factory=loop_factory(kind)) as runner:
        return runner.run(main)
