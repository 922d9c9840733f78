"""`trajgen serve` as a user runs it: a real process, both ports, SIGTERM drains and exits 0."""

from __future__ import annotations

import re
import signal
import subprocess
import sys
import time
from concurrent.futures import ThreadPoolExecutor

import httpx
import numpy as np
import pytest

from trajgen.engine import loops

pytestmark = pytest.mark.timeout(180)

REQUESTS = 6


def _read_line(process: subprocess.Popen, pattern: str, timeout_s: float) -> re.Match:
    deadline = time.monotonic() + timeout_s
    while time.monotonic() < deadline:
        line = process.stderr.readline()
        if not line:
            break
        match = re.search(pattern, line)
        if match:
            return match
    raise AssertionError(f"no line matching {pattern!r} from trajgen serve")


def test_sigterm_drains_accepted_requests_and_exits_0():
    # A long batching delay holds every request in the queue (6 x 512 rows < one 4096-row batch)
    # until SIGTERM: all of them are accepted, none has run, and the drain must finish them.
    process = subprocess.Popen(
        [sys.executable, "-m", "trajgen", "serve", "--host", "127.0.0.1", "--http-port", "0",
         "--grpc-port", "0", "--max-delay-s", "5", "--default-timeout-s", "60",
         "--drain-grace-s", "30"],
        stderr=subprocess.PIPE, text=True)
    try:
        ports = _read_line(process, r"http://127\.0\.0\.1:(\d+), gRPC on 127\.0\.0\.1:(\d+) "
                                    r"\((\w+) event loop, batcher ([\w ]+)\)", 60)
        assert ports.group(3) == loops.resolve()  # uvloop where installed
        assert ports.group(4) == "compiled"  # by mypyc, as built here (tests/engine/test_compiled.py)
        url = f"http://127.0.0.1:{ports.group(1)}"
        _read_line(process, r"ready", 150)
        assert httpx.get(url + "/readyz").status_code == 200
        rng = np.random.default_rng(0)
        goals = [{"x": float(x), "y": 0.5, "theta": 0.1} for x in rng.uniform(2, 9, 512)]

        def post(_):
            return httpx.post(url + "/v1/trajectories:generate", timeout=60,
                              json={"goals": goals, "priority": "bulk"}).status_code

        with ThreadPoolExecutor(REQUESTS) as pool:
            futures = [pool.submit(post, i) for i in range(REQUESTS)]
            deadline = time.monotonic() + 4
            while httpx.get(url + "/healthz").json()["queued_rows"] < REQUESTS * 512:
                assert time.monotonic() < deadline, "the requests were not all queued"
                time.sleep(0.01)
            assert not any(f.done() for f in futures)
            process.send_signal(signal.SIGTERM)
            try:  # readiness turns off at once (or the listener is already closed)
                assert httpx.get(url + "/readyz", timeout=2).status_code == 503
            except httpx.TransportError:
                pass
            codes = [f.result() for f in futures]
        assert codes == [200] * REQUESTS  # accepted before SIGTERM: none lost
        assert process.wait(30) == 0
        assert "drained" in process.stderr.read()
    finally:
        if process.poll() is None:
            process.kill()
            process.wait()


def test_the_rest_socket_sends_without_nagle_delay():
    # uvicorn leaves Nagle on for a socket handed to it: every keep-alive response written as
    # head + body would wait 40 ms for the client's delayed ACK. Accepted sockets inherit this.
    import socket

    from trajgen.transports.service import _bind_http

    sock = _bind_http("127.0.0.1", 0)
    try:
        assert sock.getsockopt(socket.IPPROTO_TCP, socket.TCP_NODELAY) != 0
    finally:
        sock.close()
