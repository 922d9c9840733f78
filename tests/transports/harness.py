"""A real service (uvicorn + grpc.aio, `run_service`) on free loopback ports in a thread."""

from __future__ import annotations

import asyncio
import threading
from typing import Any

from trajgen.config import Settings
from trajgen.engine import loops
from trajgen.engine.engine import Engine
from trajgen.engine.planner import Planner, Variant
from trajgen.transports.service import Ports, run_service

# Small buckets and a small warm-up variant keep start-up to a few seconds on 2 CPU cores.
TEST_BUCKETS = (1, 8, 64)
TEST_VARIANT = Variant(num_samples=8)


def make_settings(**overrides: Any) -> Settings:
    # A generous default deadline: the machine is shared, and first use of a variant compiles.
    base: dict[str, Any] = {"host": "127.0.0.1", "http": {"port": 0}, "grpc": {"port": 0},
                            "drain_grace_s": 5.0, "batcher": {"default_timeout_s": 30.0}}
    for key, value in overrides.items():
        if isinstance(value, dict) and isinstance(base.get(key), dict):
            base[key] = {**base[key], **value}
        else:
            base[key] = value
    return Settings(**base)


class ServiceThread:
    """`run_service` on its own event loop in a daemon thread; `stop()` drains it."""

    def __init__(self, settings: Settings, planner: Planner, *, grpc: bool = True,
                 warmup_variants: tuple[Variant, ...] = (TEST_VARIANT,)) -> None:
        self.settings = settings
        self.planner = planner
        self.grpc = grpc
        self.warmup_variants = warmup_variants
        self.ports: Ports | None = None
        self.engine: Engine | None = None
        self.error: BaseException | None = None
        self._listening = threading.Event()
        self._loop: asyncio.AbstractEventLoop | None = None
        self._stop: asyncio.Event | None = None
        self._thread = threading.Thread(target=self._main, daemon=True, name="test-service")

    def _main(self) -> None:
        async def body() -> None:
            self._loop = asyncio.get_running_loop()
            self._stop = asyncio.Event()
            await run_service(self.settings, self.planner, stop=self._stop,
                              on_ports=self._on_ports, warmup_variants=self.warmup_variants,
                              grpc=self.grpc)

        try:
            loops.run(body(), self.settings.event_loop)  # as `trajgen serve` runs it
        except BaseException as exc:  # surfaced by start()
            self.error = exc
            self._listening.set()

    def _on_ports(self, ports: Ports, engine: Engine) -> None:
        self.ports, self.engine = ports, engine
        self._listening.set()

    def start(self) -> ServiceThread:
        """Start and return once both servers listen (readiness may still be 503)."""
        self._thread.start()
        self._listening.wait(60)
        if self.error is not None:
            raise self.error
        return self

    @property
    def url(self) -> str:
        assert self.ports is not None
        return f"http://127.0.0.1:{self.ports.http}"

    @property
    def grpc_target(self) -> str:
        assert self.ports is not None and self.ports.grpc is not None
        return f"127.0.0.1:{self.ports.grpc}"

    def wait_ready(self, timeout_s: float = 120.0) -> None:
        import time

        import httpx

        deadline = time.monotonic() + timeout_s
        while time.monotonic() < deadline:
            if httpx.get(self.url + "/readyz").status_code == 200:
                return
            time.sleep(0.05)
        raise TimeoutError("the service did not become ready")

    def stop(self) -> None:
        if self._loop is not None and self._stop is not None:
            self._loop.call_soon_threadsafe(self._stop.set)
        self._thread.join(30)
        assert not self._thread.is_alive(), "the service did not drain and exit"
