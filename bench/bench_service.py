"""Benchmark: the served planner (REST and gRPC) against the in-process engine, same run.

This is a benchmark, not a test. `trajgen serve` runs in a subprocess on loopback ports (default
settings, bundled model); this process is the client: C concurrent asyncio callers (1, 16, 64),
each sending requests back to back for a fixed time, for 1-goal and 500-goal requests with 100
states per trajectory. REST uses one httpx.AsyncClient (JSON, decoded with orjson: 13 ms for a
500-goal response, where the standard library's json takes 28 ms); gRPC one grpc.aio channel with
the generated stub, with goal messages and states packed per trajectory ("gRPC"), and with the
goals as one float64 bytes field (goals_float64_le) and the states as one float32 bytes field
(states_encoding FLOAT32_LE: "gRPC packed bytes"). The in-process figure is `Engine.generate` in this process with the
same batcher settings, callers and goals. This process runs on the event loop `trajgen serve` uses
by default (`trajgen.engine.loops`: uvloop where installed). Reported: requests/s, goals/s, p50
and p99 latency (ms). Client and server share the machine: on a 2-core box the client's own cost
is part of the figure.

Each path's rate is also given as a share of the in-process rate for the same request size and
callers; the target of the service issue is gRPC 500-goal requests with states at >= 50 %.

"gRPC transport only" is the same client against a second gRPC server (grpc.aio on the same
event loop kind, in its own process) that answers every Generate with the bytes the planning
service returned for the same request, without parsing or planning: the cost of carrying the
response over gRPC on this machine, which no planner can go below. Its share of the in-process
rate bounds the served one.

Run: `python bench/bench_service.py [--seconds 2] [--sizes 1 500] [--clients 1 16 64]
[--no-doc]`; prints a markdown table and replaces its section of docs/benchmarks.md.
"""

from __future__ import annotations

import argparse
import asyncio
import contextlib
import datetime as _dt
import re
import signal
import subprocess
import sys
import tempfile
import time

import grpc
import httpx
import numpy as np
import orjson

sys.path.insert(0, str(__import__("pathlib").Path(__file__).resolve().parent))
import bench_solver  # noqa: E402  (machine description, source revision, doc writing)

from trajgen.engine import loops
from trajgen.engine.engine import Engine
from trajgen.engine.planner import Planner, Variant, set_cpu_async_dispatch
from trajgen.transports.proto.trajgen.v1 import trajgen_pb2 as pb
from trajgen.transports.proto.trajgen.v1 import trajgen_pb2_grpc as pb_grpc

CLIENTS = (1, 16, 64)
SIZES = (1, 500)
SECTION = "## Service: served throughput, REST and gRPC vs in-process"
TARGET_SHARE = 0.5  # gRPC 500-goal requests with states, of the in-process rate


def _goals(n: int) -> np.ndarray:
    rng = np.random.default_rng(n)
    return np.stack([rng.uniform(2, 9, n), rng.uniform(-4, 4, n), rng.uniform(-0.8, 0.8, n),
                     np.zeros(n), np.zeros(n)], axis=1)


# A gRPC server that answers Generate with fixed bytes (read from the file in argv[1]) without
# parsing the request; it prints its port, then serves until terminated.
TRANSPORT_ONLY_SERVER = r"""
import sys
import grpc
from trajgen.engine import loops

RESPONSE = open(sys.argv[1], "rb").read()


async def generate(request, context):
    return RESPONSE


async def main():
    server = grpc.aio.server()
    handler = grpc.unary_unary_rpc_method_handler(generate)
    server.add_generic_rpc_handlers((grpc.method_handlers_generic_handler(
        "trajgen.v1.TrajectoryService", {"Generate": handler}),))
    port = server.add_insecure_port("127.0.0.1:0")
    await server.start()
    print(port, flush=True)
    await server.wait_for_termination()


loops.run(main())
"""


@contextlib.contextmanager
def transport_only_server(response: bytes):
    """The port of a TRANSPORT_ONLY_SERVER subprocess answering `response`, while in the block."""
    with tempfile.NamedTemporaryFile(suffix=".bin") as file:
        file.write(response)
        file.flush()
        server = subprocess.Popen([sys.executable, "-c", TRANSPORT_ONLY_SERVER, file.name],
                                  stdout=subprocess.PIPE, text=True)
        try:
            yield int(server.stdout.readline())
        finally:
            server.terminate()
            server.wait(30)


class Rejected(Exception):
    """The service answered 429 / RESOURCE_EXHAUSTED (overloaded): counted, not timed."""


async def _drive(call, clients: int, seconds: float) -> tuple[list[float], int]:
    """Latencies of the calls answered within `seconds`, and how many were rejected."""
    latencies: list[float] = []
    rejected = 0
    stop_at = time.perf_counter() + seconds

    async def worker():
        nonlocal rejected
        while time.perf_counter() < stop_at:
            t0 = time.perf_counter()
            try:
                await call()
            except Rejected:
                rejected += 1
                await asyncio.sleep(0.01)
                continue
            latencies.append(time.perf_counter() - t0)

    await asyncio.gather(*(worker() for _ in range(clients)))
    return latencies, rejected


async def _cells(name: str, size: int, call, client_counts, seconds: float) -> list[dict]:
    """One path's figures at each client count (after 0.2 s that warms the connections)."""
    cells = []
    for clients in client_counts:
        await _drive(call, clients, 0.2)
        cells.append(_figures(name, size, clients, await _drive(call, clients, seconds), seconds))
        print(cells[-1], file=sys.stderr)
    return cells


def _figures(name, size, clients, answered, seconds) -> dict:
    latencies, rejected = answered
    lat = np.array(latencies) * 1e3
    return {"path": name, "size": size, "clients": clients, "rate": len(lat) / seconds,
            "rejected": rejected,
            "p50": float(np.percentile(lat, 50)), "p99": float(np.percentile(lat, 99))}


def _row(r: dict, local_rate: float) -> str:
    share = r["rate"] / local_rate
    return (f"| {r['path']} | {r['size']} | {r['clients']} | {r['rate']:,.0f} | "
            f"{r['rate'] * r['size']:,.0f} | {share:.0%} | {r['p50']:.2f} | {r['p99']:.2f} | "
            f"{r['rejected']} |")


async def _bench(url: str, target: str, seconds: float, sizes, client_counts) -> list[dict]:
    rows = []
    planner = Planner.load()
    engine = Engine(planner, warmup_variants=(Variant(),))
    await asyncio.to_thread(planner.warmup, [Variant()])
    await engine.start()
    limit = 512 * 1024 * 1024
    async with httpx.AsyncClient(base_url=url, timeout=30,
                                 limits=httpx.Limits(max_connections=64)) as client, \
            grpc.aio.insecure_channel(target, options=[
                ("grpc.max_receive_message_length", limit)]) as channel:
        stub = pb_grpc.TrajectoryServiceStub(channel)
        for size in sizes:
            goals = _goals(size)
            body = {"goals": [dict(zip(("x", "y", "theta"), map(float, g[:3]))) for g in goals]}
            message = pb.GenerateRequest(goals=[pb.Goal(x=g[0], y=g[1], theta=g[2]) for g in goals])
            as_bytes = pb.GenerateRequest(goals_float64_le=np.asarray(goals, "<f8").tobytes(),
                                          states_encoding=pb.STATES_ENCODING_FLOAT32_LE)

            async def rest():
                response = await client.post("/v1/trajectories:generate", json=body)
                if response.status_code == 429:
                    raise Rejected
                response.raise_for_status()
                orjson.loads(response.content)

            async def unary(request):
                try:
                    return await stub.Generate(request, timeout=30)
                except grpc.aio.AioRpcError as error:
                    if error.code() == grpc.StatusCode.RESOURCE_EXHAUSTED:
                        raise Rejected from None
                    raise

            async def rpc():
                await unary(message)

            async def rpc_bytes():
                response = await unary(as_bytes)
                np.frombuffer(response.states_float32_le, "<f4")

            async def local():
                await engine.generate(goals, Variant(), timeout_s=30)

            for name, call in (("in-process", local), ("gRPC", rpc), ("gRPC packed bytes", rpc_bytes),
                               ("REST", rest)):
                rows += await _cells(name, size, call, client_counts, seconds)
            # the same client and answer bytes, from a server that does nothing else
            answer = await channel.unary_unary("/trajgen.v1.TrajectoryService/Generate")(
                as_bytes.SerializeToString(), timeout=30)
            with transport_only_server(answer) as port:
                async with grpc.aio.insecure_channel(f"127.0.0.1:{port}", options=[
                        ("grpc.max_receive_message_length", limit)]) as bare:
                    bare_stub = pb_grpc.TrajectoryServiceStub(bare)

                    async def transport_only():
                        response = await bare_stub.Generate(as_bytes, timeout=30)
                        np.frombuffer(response.states_float32_le, "<f4")

                    rows += await _cells("gRPC transport only", size, transport_only,
                                         client_counts, seconds)
    await engine.stop()
    return rows


def _report(rows: list[dict], seconds: float, started: str, took: float) -> str:
    local = {(r["size"], r["clients"]): r["rate"] for r in rows if r["path"] == "in-process"}
    m = bench_solver.machine()
    lines = [SECTION, "",
             "The planning service (`trajgen serve` in a subprocess, default settings, bundled "
             "model, 100 states per trajectory) against `Engine.generate` in the client's own "
             "process, in one run (the docstring of `bench/bench_service.py` gives the method). "
             "Client and server share the machine's cores, so the client's decoding is in the "
             "served figures (REST JSON decoded with orjson). Server, clients and the in-process "
             f"engine all run on the {loops.resolve()} event loop (`trajgen serve`'s default).", "",
             f"- Command: `{bench_solver.command_line()}`",
             f"- Date: {started}; the whole run took {took:.0f} s; {seconds:g} s per cell",
             f"- Source: {bench_solver.source_revision()}",
             f"- Machine: {m['platform']}, Python {m['python']}, os.cpu_count() = "
             f"{m['cpu_count']}, CPU \"{m['cpu_model']}\"; jax {m['jax']} ({m['jax_backend']}); "
             f"1-minute load average {__import__('os').getloadavg()[0]:.1f} at the end "
             "(the machine is shared: treat figures as +-30 %)", "",
             "| path | goals/request | clients | requests/s | goals/s | of in-process | p50 ms "
             "| p99 ms | rejected (429) |", "|---|---|---|---|---|---|---|---|---|"]
    lines += [_row(r, local[(r["size"], r["clients"])]) for r in rows]
    def shares(path: str) -> list[float]:
        return [r["rate"] / local[(r["size"], r["clients"])] for r in rows
                if r["size"] == 500 and r["path"] == path]

    for path, states in (("gRPC packed bytes", "packed goals and float32 bytes states"),
                         ("gRPC", "packed states (per trajectory)")):
        found = shares(path)
        if found:
            low, high = min(found), max(found)
            verdict = "PASS" if low >= TARGET_SHARE else "MISS"
            lines += ["", f"gRPC 500-goal requests with {states}: {low:.0%}-{high:.0%} of the "
                      f"in-process rate over the client counts; target >= {TARGET_SHARE:.0%} at "
                      f"every client count: **{verdict}**."]
    floor = shares("gRPC transport only")
    if floor:
        lines += ["", f"The transport alone (\"gRPC transport only\": the same 500-goal answer "
                  "bytes from a server that neither parses nor plans) runs at "
                  f"{min(floor):.0%}-{max(floor):.0%} of the in-process rate over the client "
                  "counts: no planner behind this client and gRPC can go above that share on "
                  "this machine."]
    return "\n".join(lines) + "\n"


def main() -> None:
    parser = argparse.ArgumentParser(description=__doc__.splitlines()[0])
    parser.add_argument("--seconds", type=float, default=2.0, help="per cell (default 2)")
    parser.add_argument("--sizes", type=int, nargs="+", default=list(SIZES),
                        help="goals per request (default 1 500)")
    parser.add_argument("--clients", type=int, nargs="+", default=list(CLIENTS),
                        help="concurrent callers (default 1 16 64)")
    parser.add_argument("--no-doc", action="store_true", help="do not touch docs/benchmarks.md")
    args = parser.parse_args()
    set_cpu_async_dispatch()  # the in-process baseline runs as the server does
    started = _dt.datetime.now(_dt.timezone.utc).strftime("%Y-%m-%d %H:%M UTC")
    t_start = time.perf_counter()
    server = subprocess.Popen([sys.executable, "-m", "trajgen", "serve", "--host", "127.0.0.1",
                               "--http-port", "0", "--grpc-port", "0"],
                              stderr=subprocess.PIPE, text=True)
    try:
        line = server.stderr.readline()
        http_port, grpc_port = re.search(r":(\d+), gRPC on [\d.]+:(\d+)", line).groups()
        while "ready" not in server.stderr.readline():
            pass
        # on the event loop the server runs on by default, like the in-process baseline
        rows = loops.run(_bench(f"http://127.0.0.1:{http_port}", f"127.0.0.1:{grpc_port}",
                                args.seconds, args.sizes, args.clients))
    finally:
        server.send_signal(signal.SIGTERM)
        server.wait(30)
    report = _report(rows, args.seconds, started, time.perf_counter() - t_start)
    print(report)
    if not args.no_doc:
        bench_solver.write_section(report)


if __name__ == "__main__":
    main()
