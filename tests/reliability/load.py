"""Load generation for the reliability tests and bench scripts: cheap loopback clients, open and
closed loops, outcome records, percentiles and RSS.

The REST client is a minimal HTTP/1.1 keep-alive client on asyncio streams that sends pre-encoded
request bytes and reads status, headers and body without decoding JSON: on a 2-core machine an
httpx client costs about as much CPU per request as the server, which would hide the server's
behaviour under overload. gRPC calls go through a grpc.aio channel with raw bytes (no stub,
no response decoding). Nothing here talks to anything but 127.0.0.1.
"""

from __future__ import annotations

import asyncio
import dataclasses
import os
import re
import signal
import subprocess
import sys
import time
from collections.abc import Awaitable, Callable
from typing import Any, NamedTuple

import grpc
import numpy as np
import orjson

from trajgen.transports.proto.trajgen.v1 import trajgen_pb2 as pb

GENERATE_PATH = "/v1/trajectories:generate"
GRPC_GENERATE = "/trajgen.v1.TrajectoryService/Generate"
# The largest response the REST client reads (a guard against a runaway body).
MAX_RESPONSE_BYTES = 64 * 1024 * 1024
# Client-side per-request limit: a call that takes longer is recorded as "client-timeout".
CLIENT_TIMEOUT_S = 30.0


class Outcome(NamedTuple):
    """One request as the client saw it.

    Attributes:
      transport: "rest" or "grpc".
      sent_at: time.monotonic() when it was sent.
      latency_s: until the answer (or the error) arrived.
      code: HTTP status as a string ("200", "429") or gRPC code name ("OK", "RESOURCE_EXHAUSTED"),
        or "conn:<ExceptionName>" for a connection-level failure, "client-timeout", "cancelled".
      detail: problem detail / gRPC details, or "" for a success.
    """

    transport: str
    sent_at: float
    latency_s: float
    code: str
    detail: str = ""


# ------------------------------------------------------------------------------------ requests

def goal_rows(n: int, seed: int = 0) -> np.ndarray:
    """`(n, 5)` goals inside the trained domain (x 2..9 m, |y| <= 4 m, |theta| <= 0.8 rad)."""
    rng = np.random.default_rng(seed)
    return np.stack([rng.uniform(2, 9, n), rng.uniform(-4, 4, n), rng.uniform(-0.8, 0.8, n),
                     np.zeros(n), np.zeros(n)], axis=1)


def rest_body(goals: np.ndarray, **options: Any) -> dict[str, Any]:
    names = ("x", "y", "theta", "kappa0", "kappa_f")
    return {"goals": [dict(zip(names, map(float, g))) for g in goals], **options}


def grpc_request(goals: np.ndarray, **options: Any) -> pb.GenerateRequest:
    return pb.GenerateRequest(
        goals=[pb.Goal(x=g[0], y=g[1], theta=g[2], kappa0=g[3], kappa_f=g[4]) for g in goals],
        **options)


def http_request_bytes(method: str, path: str, body: bytes | None = None, *,
                       headers: dict[str, str] | None = None) -> bytes:
    """One HTTP/1.1 request (keep-alive) as bytes."""
    lines = [f"{method} {path} HTTP/1.1", "host: 127.0.0.1"]
    for name, value in (headers or {}).items():
        lines.append(f"{name}: {value}")
    if body is not None:
        lines += ["content-type: application/json", f"content-length: {len(body)}"]
    return ("\r\n".join(lines) + "\r\n\r\n").encode() + (body or b"")


def post_json(path: str, body: Any, *, headers: dict[str, str] | None = None) -> bytes:
    data = body if isinstance(body, bytes) else orjson.dumps(body)
    return http_request_bytes("POST", path, data, headers=headers)


# ------------------------------------------------------------------------------------ REST client

class HttpResponse(NamedTuple):
    status: int
    headers: dict[str, str]
    body: bytes

    def json(self) -> Any:
        return orjson.loads(self.body)


class HttpConnection:
    """One keep-alive HTTP/1.1 connection to 127.0.0.1:port (one request at a time)."""

    def __init__(self, port: int) -> None:
        self.port = port
        self._reader: asyncio.StreamReader | None = None
        self._writer: asyncio.StreamWriter | None = None

    async def request(self, raw: bytes) -> HttpResponse:
        if self._writer is None:
            self._reader, self._writer = await asyncio.open_connection("127.0.0.1", self.port)
        assert self._reader is not None
        self._writer.write(raw)
        await self._writer.drain()
        head = await self._reader.readuntil(b"\r\n\r\n")
        status_line, *header_lines = head.decode("latin-1").split("\r\n")
        status = int(status_line.split(" ", 2)[1])
        headers = {}
        for line in header_lines:
            if line:
                name, _, value = line.partition(":")
                headers[name.strip().lower()] = value.strip()
        length = int(headers.get("content-length", "0"))
        if length > MAX_RESPONSE_BYTES:
            raise ValueError(f"response of {length} bytes")
        body = await self._reader.readexactly(length) if length else b""
        if headers.get("connection", "").lower() == "close":
            await self.close()
        return HttpResponse(status, headers, body)

    async def close(self) -> None:
        if self._writer is not None:
            self._writer.close()
            try:
                await self._writer.wait_closed()
            except OSError:
                pass
        self._reader = self._writer = None


class HttpPool:
    """Keep-alive connections handed out one request at a time; a new one when none is free."""

    def __init__(self, port: int) -> None:
        self.port = port
        self._free: list[HttpConnection] = []
        self.opened = 0

    async def request(self, raw: bytes) -> HttpResponse:
        reused = bool(self._free)
        conn = self._free.pop() if reused else HttpConnection(self.port)
        self.opened += not reused
        try:
            response = await conn.request(raw)
        except (asyncio.IncompleteReadError, ConnectionResetError, BrokenPipeError) as exc:
            await conn.close()
            stale = not isinstance(exc, asyncio.IncompleteReadError) or not exc.partial
            if not (reused and stale):
                raise
            # The server closed an idle keep-alive connection before reading this request (as
            # any HTTP client does, send it again once, on a new connection).
            conn = HttpConnection(self.port)
            self.opened += 1
            try:
                response = await conn.request(raw)
            except BaseException:
                await conn.close()
                raise
        except BaseException:
            await conn.close()
            raise
        self._free.append(conn)
        return response

    async def close(self) -> None:
        while self._free:
            await self._free.pop().close()


def _problem_detail(response: HttpResponse) -> str:
    if response.status == 200:
        return ""
    try:
        return str(response.json().get("detail", ""))
    except (orjson.JSONDecodeError, AttributeError):
        return response.body[:200].decode("latin-1")


def rest_caller(pool: HttpPool, raw: bytes) -> Callable[[], Awaitable[Outcome]]:
    """A call that POSTs `raw` and records its Outcome."""

    async def call() -> Outcome:
        t0 = time.monotonic()
        try:
            response = await asyncio.wait_for(pool.request(raw), CLIENT_TIMEOUT_S)
        except TimeoutError:
            return Outcome("rest", t0, time.monotonic() - t0, "client-timeout")
        except asyncio.CancelledError:
            return Outcome("rest", t0, time.monotonic() - t0, "cancelled")
        except (OSError, asyncio.IncompleteReadError, ValueError) as exc:
            return Outcome("rest", t0, time.monotonic() - t0, f"conn:{type(exc).__name__}",
                           str(exc))
        return Outcome("rest", t0, time.monotonic() - t0, str(response.status),
                       _problem_detail(response))

    return call


# ------------------------------------------------------------------------------------ gRPC client

def grpc_channel(target: str, *, token: str | None = None) -> grpc.aio.Channel:
    del token  # metadata is per call; see grpc_caller
    return grpc.aio.insecure_channel(target, options=[
        ("grpc.max_receive_message_length", 512 * 1024 * 1024)])


def grpc_caller(channel: grpc.aio.Channel, payload: bytes, *, method: str = GRPC_GENERATE,
                timeout_s: float = CLIENT_TIMEOUT_S,
                metadata: tuple[tuple[str, str], ...] | None = None
                ) -> Callable[[], Awaitable[Outcome]]:
    """A unary call with raw request bytes (no stub, no response decoding)."""
    rpc = channel.unary_unary(method)

    async def call() -> Outcome:
        t0 = time.monotonic()
        try:
            await rpc(payload, timeout=timeout_s, metadata=metadata)
        except grpc.aio.AioRpcError as exc:
            return Outcome("grpc", t0, time.monotonic() - t0, exc.code().name,
                           exc.details() or "")
        except asyncio.CancelledError:
            return Outcome("grpc", t0, time.monotonic() - t0, "cancelled")
        return Outcome("grpc", t0, time.monotonic() - t0, "OK")

    return call


# ------------------------------------------------------------------------------------ drivers

async def closed_loop(call: Callable[[], Awaitable[Outcome]], *, workers: int,
                      seconds: float) -> list[Outcome]:
    """`workers` callers, each sending its next request when the last one is answered."""
    out: list[Outcome] = []
    stop_at = time.monotonic() + seconds

    async def worker() -> None:
        while time.monotonic() < stop_at:
            out.append(await call())

    await asyncio.gather(*(worker() for _ in range(workers)))
    return out


async def open_loop(call: Callable[[], Awaitable[Outcome]], *, rate: float, seconds: float,
                    max_in_flight: int = 2000) -> tuple[list[Outcome], int]:
    """Send at a fixed rate regardless of answers (an arrival process a server cannot slow down).

    Returns:
      (outcomes of the requests sent, how many the client skipped because max_in_flight of its
      own requests were still unanswered: a bound on the client, reported, never silent).
    """
    out: list[Outcome] = []
    tasks: set[asyncio.Task] = set()
    skipped = 0
    interval = 1.0 / rate
    start = time.monotonic()
    sent = 0
    while True:
        now = time.monotonic()
        if now - start >= seconds:
            break
        due = int((now - start) / interval) + 1 - sent  # catch up after a slow wake-up
        for _ in range(max(due, 0)):
            sent += 1
            if len(tasks) >= max_in_flight:
                skipped += 1
                continue
            task = asyncio.ensure_future(call())
            tasks.add(task)
            task.add_done_callback(lambda t: (tasks.discard(t), out.append(t.result())))
        await asyncio.sleep(max(0.0, start + sent * interval - time.monotonic()))
    if tasks:
        await asyncio.wait(tasks)
    return out, skipped


# ------------------------------------------------------------------------------------ figures

def percentile_ms(latencies_s: list[float] | np.ndarray, q: float) -> float | None:
    values = np.asarray(latencies_s, dtype=float)
    return float(np.percentile(values, q) * 1e3) if values.size else None


def fmt_ms(value: float | None) -> str:
    return "-" if value is None else f"{value:.1f}"


def count_codes(outcomes: list[Outcome]) -> dict[str, int]:
    counts: dict[str, int] = {}
    for o in outcomes:
        counts[o.code] = counts.get(o.code, 0) + 1
    return dict(sorted(counts.items()))


def rss_mb(pid: int | None = None) -> float:
    """Resident set size of a process (default this one), MiB, from /proc (Linux)."""
    with open(f"/proc/{pid or os.getpid()}/status") as handle:
        for line in handle:
            if line.startswith("VmRSS:"):
                return int(line.split()[1]) / 1024
    raise RuntimeError("no VmRSS line in /proc/<pid>/status")


@dataclasses.dataclass
class Phase:
    """Figures of one phase of a scenario (a table row of docs/reliability.md)."""

    name: str
    offered: str
    outcomes: list[Outcome]
    seconds: float
    skipped: int = 0

    def ok(self) -> list[Outcome]:
        return [o for o in self.outcomes if o.code in ("200", "OK")]

    def rejected(self) -> list[Outcome]:
        """Turned away unprocessed: 429, RESOURCE_EXHAUSTED, or UNAVAILABLE from an HTTP/2
        stream the server refused (its limit of concurrent calls per connection)."""
        return [o for o in self.outcomes if o.code in ("429", "RESOURCE_EXHAUSTED")
                or (o.code == "UNAVAILABLE" and "RST_STREAM" in o.detail)]

    def server_errors(self) -> list[Outcome]:
        bad = {"INTERNAL", "UNKNOWN", "DATA_LOSS", "UNIMPLEMENTED"}
        return [o for o in self.outcomes if o.code in bad or (o.code.isdigit()
                                                              and int(o.code) >= 500
                                                              and o.code not in ("503", "504"))]

    def throughput(self) -> float:
        return len(self.ok()) / self.seconds

    def row(self) -> dict[str, Any]:
        ok = [o.latency_s for o in self.ok()]
        rej = [o.latency_s for o in self.rejected()]
        return {"phase": self.name, "offered": self.offered, "sent": len(self.outcomes),
                "ok_per_s": round(self.throughput(), 1), "codes": count_codes(self.outcomes),
                "ok_p50_ms": percentile_ms(ok, 50), "ok_p99_ms": percentile_ms(ok, 99),
                "rejected_p50_ms": percentile_ms(rej, 50), "rejected_p99_ms": percentile_ms(rej, 99),
                "client_skipped": self.skipped}


# Where the reliability tests append their figures (one JSON object per line) when set; the
# table of docs/reliability.md is built from such a run (see bench/bench_overload.py --table).
REPORT_ENV = "TRAJGEN_RELIABILITY_REPORT"


def report(scenario: str, **figures: Any) -> None:
    """Record a scenario's figures (offered load, codes seen, latencies) if REPORT_ENV is set."""
    path = os.environ.get(REPORT_ENV)
    if not path:
        return
    line = orjson.dumps({"scenario": scenario, "at": time.strftime("%Y-%m-%dT%H:%M:%SZ",
                                                                    time.gmtime()), **figures},
                        option=orjson.OPT_SERIALIZE_NUMPY | orjson.OPT_NON_STR_KEYS)
    with open(path, "ab") as handle:
        handle.write(line + b"\n")


# ------------------------------------------------------------------------------------ soak

def alternating(*calls: Callable[[], Awaitable[Outcome]]) -> Callable[[], Awaitable[Outcome]]:
    """One call that cycles through `calls` (e.g. REST, gRPC, REST, ...)."""
    state = {"i": 0}

    async def call() -> Outcome:
        state["i"] += 1
        return await calls[state["i"] % len(calls)]()

    return call


async def soak(call: Callable[[], Awaitable[Outcome]], *, rate: float, seconds: float,
               pid: int, sample_s: float = 5.0) -> tuple[list[Outcome], list[tuple[float, float]],
                                                          int]:
    """Open loop at `rate` for `seconds`, sampling the RSS of process `pid` every sample_s.

    Returns:
      (outcomes, [(seconds since start, RSS MiB)], requests the client skipped).
    """
    samples: list[tuple[float, float]] = []
    start = time.monotonic()

    async def sampler() -> None:
        while True:
            samples.append((time.monotonic() - start, rss_mb(pid)))
            await asyncio.sleep(sample_s)

    task = asyncio.ensure_future(sampler())
    try:
        outcomes, skipped = await open_loop(call, rate=rate, seconds=seconds)
    finally:
        task.cancel()
    samples.append((time.monotonic() - start, rss_mb(pid)))
    return outcomes, samples, skipped


def windows(outcomes: list[Outcome], samples: list[tuple[float, float]], *,
            window_s: float) -> list[dict[str, Any]]:
    """Per-window figures of a soak: requests, codes, latency percentiles, RSS at the end."""
    if not outcomes:
        return []
    start = min(o.sent_at for o in outcomes)
    rows = []
    count = int(max(o.sent_at - start for o in outcomes) // window_s) + 1
    for w in range(count):
        lo, hi = w * window_s, (w + 1) * window_s
        part = [o for o in outcomes if lo <= o.sent_at - start < hi]
        ok = [o.latency_s for o in part if o.code in ("200", "OK")]
        rss = [mb for t, mb in samples if t <= hi] or [samples[0][1]]
        rows.append({"window": f"{lo:.0f}-{hi:.0f} s", "sent": len(part), "ok": len(ok),
                     "codes": count_codes(part), "p50_ms": percentile_ms(ok, 50),
                     "p99_ms": percentile_ms(ok, 99), "rss_mb": round(rss[-1], 1)})
    return rows


# ------------------------------------------------------------------------------------ docs

def update_section(path: str | os.PathLike[str], name: str, text: str) -> None:
    """Replace the text between `<!-- name:start -->` and `<!-- name:end -->` in a markdown file
    (appending the section if the markers are missing)."""
    start, end = f"<!-- {name}:start -->", f"<!-- {name}:end -->"
    with open(path) as handle:
        doc = handle.read()
    block = f"{start}\n{text.rstrip()}\n{end}"
    if start in doc and end in doc:
        doc = doc[:doc.index(start)] + block + doc[doc.index(end) + len(end):]
    else:
        doc = doc.rstrip() + "\n\n" + block + "\n"
    with open(path, "w") as handle:
        handle.write(doc)


class ServeProcess:
    """`trajgen serve` on free loopback ports in a subprocess (the bench scripts' server)."""

    def __init__(self, *args: str) -> None:
        self.process = subprocess.Popen(
            [sys.executable, "-m", "trajgen", "serve", "--host", "127.0.0.1", "--http-port", "0",
             "--grpc-port", "0", *args], stderr=subprocess.PIPE, text=True)
        self.http_port = self.grpc_port = 0
        self.drain_line = ""
        while True:
            line = self.process.stderr.readline()
            if not line:
                raise RuntimeError("trajgen serve exited during start-up")
            if "REST on" in line:
                http, grpc_port = re.search(r":(\d+), gRPC on [\d.]+:(\d+)", line).groups()
                self.http_port, self.grpc_port = int(http), int(grpc_port)
            if "ready" in line:
                break

    @property
    def pid(self) -> int:
        return self.process.pid

    @property
    def grpc_target(self) -> str:
        return f"127.0.0.1:{self.grpc_port}"

    def stop(self) -> str:
        """SIGTERM; returns the drain line (requests answered OK, accepted ones dropped)."""
        self.process.send_signal(signal.SIGTERM)
        rest = self.process.communicate(timeout=60)[1]
        self.drain_line = next((line for line in rest.splitlines() if "drained" in line), "")
        return self.drain_line
