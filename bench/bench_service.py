"""Benchmark: the served planner (REST and gRPC) against the in-process engine, same run.

This is a benchmark, not a test. `trajgen serve` runs in a subprocess on loopback ports (default
settings, bundled model); this process is the client: C concurrent asyncio callers (1, 16, 64),
each sending requests back to back for a fixed time, for 1-goal and 500-goal requests with 100
states per trajectory. REST uses one httpx.AsyncClient (JSON); gRPC one grpc.aio channel with the
generated stub, with states packed per trajectory and as one float32 bytes field
(states_encoding FLOAT32_LE). The in-process figure is `Engine.generate` in this process with the same
batcher settings, callers and goals. Reported: requests/s, goals/s, p50 and p99 latency (ms).
Client and server share the machine: on a 2-core box the client's own cost is part of the figure.

Run: `python bench/bench_service.py [--seconds 2]`; prints a markdown table.
"""

from __future__ import annotations

import argparse
import asyncio
import re
import signal
import subprocess
import sys
import time

import grpc
import httpx
import numpy as np

from trajgen.engine.engine import Engine
from trajgen.engine.planner import Planner, Variant
from trajgen.transports.proto.trajgen.v1 import trajgen_pb2 as pb
from trajgen.transports.proto.trajgen.v1 import trajgen_pb2_grpc as pb_grpc

CLIENTS = (1, 16, 64)
SIZES = (1, 500)


def _goals(n: int) -> np.ndarray:
    rng = np.random.default_rng(n)
    return np.stack([rng.uniform(2, 9, n), rng.uniform(-4, 4, n), rng.uniform(-0.8, 0.8, n),
                     np.zeros(n), np.zeros(n)], axis=1)


async def _drive(call, clients: int, seconds: float) -> list[float]:
    latencies: list[float] = []
    stop_at = time.perf_counter() + seconds

    async def worker():
        while time.perf_counter() < stop_at:
            t0 = time.perf_counter()
            await call()
            latencies.append(time.perf_counter() - t0)

    await asyncio.gather(*(worker() for _ in range(clients)))
    return latencies


def _row(name, size, clients, latencies, seconds):
    lat = np.array(latencies) * 1e3
    rate = len(lat) / seconds
    return (f"| {name} | {size} | {clients} | {rate:,.0f} | {rate * size:,.0f} | "
            f"{np.percentile(lat, 50):.2f} | {np.percentile(lat, 99):.2f} |")


async def _bench(url: str, target: str, seconds: float) -> list[str]:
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
        for size in SIZES:
            goals = _goals(size)
            body = {"goals": [dict(zip(("x", "y", "theta"), map(float, g[:3]))) for g in goals]}
            message = pb.GenerateRequest(goals=[pb.Goal(x=g[0], y=g[1], theta=g[2]) for g in goals])
            as_bytes = pb.GenerateRequest(goals=message.goals,
                                          states_encoding=pb.STATES_ENCODING_FLOAT32_LE)

            async def rest():
                response = await client.post("/v1/trajectories:generate", json=body)
                response.raise_for_status()
                response.json()

            async def rpc():
                await stub.Generate(message, timeout=30)

            async def rpc_bytes():
                response = await stub.Generate(as_bytes, timeout=30)
                np.frombuffer(response.states_float32_le, "<f4")

            async def local():
                await engine.generate(goals, Variant(), timeout_s=30)

            for name, call in (("in-process", local), ("gRPC", rpc), ("gRPC float32 bytes", rpc_bytes),
                               ("REST", rest)):
                for clients in CLIENTS:
                    await _drive(call, clients, 0.2)  # warm the connections
                    rows.append(_row(name, size, clients, await _drive(call, clients, seconds),
                                     seconds))
                    print(rows[-1], file=sys.stderr)
    await engine.stop()
    return rows


def main() -> None:
    parser = argparse.ArgumentParser(description=__doc__.splitlines()[0])
    parser.add_argument("--seconds", type=float, default=2.0, help="per cell (default 2)")
    args = parser.parse_args()
    server = subprocess.Popen([sys.executable, "-m", "trajgen", "serve", "--host", "127.0.0.1",
                               "--http-port", "0", "--grpc-port", "0"],
                              stderr=subprocess.PIPE, text=True)
    try:
        line = server.stderr.readline()
        http_port, grpc_port = re.search(r":(\d+), gRPC on [\d.]+:(\d+)", line).groups()
        while "ready" not in server.stderr.readline():
            pass
        rows = asyncio.run(_bench(f"http://127.0.0.1:{http_port}", f"127.0.0.1:{grpc_port}",
                                  args.seconds))
    finally:
        server.send_signal(signal.SIGTERM)
        server.wait(30)
    print("| path | goals/request | clients | requests/s | goals/s | p50 ms | p99 ms |")
    print("|---|---|---|---|---|---|---|")
    print("\n".join(rows))


if __name__ == "__main__":
    main()
