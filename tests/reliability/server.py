"""A test service in its own process: `run_service` with the harness's small buckets and warm-up
variant, so that a load generator in the test process does not share the server's GIL.

Run as `python -m tests.reliability.server '{"batcher": {...}}'` (settings overrides as JSON); it
prints `PORTS <http> <grpc>` once both servers listen, `READY` once warm, drains on SIGTERM and
prints `DRAINED` before exiting 0. `SmallServer` starts and stops it from a test.
"""

from __future__ import annotations

import asyncio
import json
import os
import signal
import subprocess
import sys
import time
from pathlib import Path
from typing import Any

ROOT = Path(__file__).resolve().parents[2]


def main(argv: list[str]) -> None:
    from trajgen.engine import loops
    from trajgen.engine.planner import Planner, set_cpu_async_dispatch
    from trajgen.transports.service import run_service

    from tests.transports.harness import TEST_BUCKETS, TEST_VARIANT, make_settings

    settings = make_settings(**json.loads(argv[0] if argv else "{}"))
    set_cpu_async_dispatch(settings.cpu_async_dispatch)  # as `trajgen serve` does
    planner = Planner.load(buckets=TEST_BUCKETS)

    async def serve() -> None:
        stop = asyncio.Event()
        loop = asyncio.get_running_loop()
        for sig in (signal.SIGTERM, signal.SIGINT):
            loop.add_signal_handler(sig, stop.set)
        await run_service(settings, planner, stop=stop, warmup_variants=(TEST_VARIANT,),
                          on_ports=lambda ports, engine: print(
                              f"PORTS {ports.http} {ports.grpc}", flush=True),
                          on_ready=lambda: print("READY", flush=True))

    loops.run(serve(), settings.event_loop)  # as `trajgen serve` does
    print("DRAINED", flush=True)


class SmallServer:
    """The process above, started from a test (context manager): `.http_port`, `.grpc_target`."""

    def __init__(self, **overrides: Any) -> None:
        self.overrides = overrides
        self.process: subprocess.Popen | None = None
        self.http_port = 0
        self.grpc_port = 0

    def __enter__(self) -> SmallServer:
        env = {**os.environ, "PYTHONPATH": os.pathsep.join(
            [str(ROOT), os.environ.get("PYTHONPATH", "")])}
        self.process = subprocess.Popen(
            [sys.executable, "-m", "tests.reliability.server", json.dumps(self.overrides)],
            cwd=ROOT, env=env, stdout=subprocess.PIPE, text=True)
        ports = self._expect("PORTS", 60).split()
        self.http_port, self.grpc_port = int(ports[1]), int(ports[2])
        self._expect("READY", 120)
        return self

    def _expect(self, word: str, timeout_s: float) -> str:
        assert self.process is not None and self.process.stdout is not None
        deadline = time.monotonic() + timeout_s
        while time.monotonic() < deadline:
            line = self.process.stdout.readline()
            if not line:
                break
            if line.startswith(word):
                return line
        raise AssertionError(f"the test server did not print {word}")

    @property
    def url(self) -> str:
        return f"http://127.0.0.1:{self.http_port}"

    @property
    def grpc_target(self) -> str:
        return f"127.0.0.1:{self.grpc_port}"

    @property
    def pid(self) -> int:
        assert self.process is not None
        return self.process.pid

    def stop(self, timeout_s: float = 30) -> int:
        """SIGTERM, wait for the drain; returns the exit status."""
        assert self.process is not None
        if self.process.poll() is None:
            self.process.send_signal(signal.SIGTERM)
        try:
            return self.process.wait(timeout_s)
        except subprocess.TimeoutExpired:
            self.process.kill()
            self.process.wait()
            raise AssertionError("the test server did not drain and exit") from None

    def __exit__(self, *exc_info: object) -> None:
        if self.process is not None and self.process.poll() is None:
            self.stop()


if __name__ == "__main__":
    main(sys.argv[1:])
