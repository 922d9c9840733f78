"""The event loop the service runs on: uvloop where installed, asyncio's own on request."""

from __future__ import annotations

import asyncio
import sys

import pytest

from trajgen.engine import loops
from trajgen.errors import InvalidRequest


async def _loop_module() -> str:
    await asyncio.sleep(0)
    return type(asyncio.get_running_loop()).__module__.split(".")[0]


def test_each_kind_runs_on_its_loop():
    pytest.importorskip("uvloop")
    assert loops.resolve("auto") == "uvloop"
    assert loops.run(_loop_module(), "auto") == "uvloop"
    assert loops.run(_loop_module(), "uvloop") == "uvloop"
    assert loops.run(_loop_module(), "asyncio") == "asyncio"


def test_without_uvloop_auto_falls_back_and_uvloop_is_refused(monkeypatch):
    monkeypatch.setitem(sys.modules, "uvloop", None)  # as if it were not installed
    assert loops.resolve("auto") == "asyncio"
    assert loops.run(_loop_module(), "auto") == "asyncio"
    with pytest.raises(InvalidRequest, match="uvloop, which is not installed") as info:
        loops.resolve("uvloop")
    assert info.value.field == "event_loop"


def test_an_unknown_kind_is_refused_naming_the_choices():
    with pytest.raises(InvalidRequest, match="auto, uvloop, asyncio, got 'trio'"):
        loops.resolve("trio")
