"""Benchmark: a soak of `trajgen serve` (default settings) at a fraction of its capacity.

This is a benchmark, not a test (tests/reliability/test_soak.py is the one-minute test).
Capacity = OK answers/s of 32 closed-loop callers (REST and gRPC requests alternating) for 5 s;
then an open-loop arrival rate of --fraction x capacity for --minutes. Reported per window
(--window-s, default 60 s): requests sent, OK answers, other codes, latency p50/p99 of OK answers
and the server's RSS at the end of the window; at the end the server's own drain line (requests
answered OK, accepted requests dropped).

Run: `python bench/bench_soak.py [--minutes 10] [--fraction 0.8] [--write-docs]`; prints a
markdown table; --write-docs replaces the soak section of docs/reliability.md.
"""

from __future__ import annotations

import argparse
import asyncio
import os
import platform
import sys
import time
from pathlib import Path

ROOT = Path(__file__).resolve().parents[1]
sys.path.insert(0, str(ROOT))

from tests.reliability import load

DOC = ROOT / "docs" / "reliability.md"


async def _soak(server: load.ServeProcess, args) -> tuple[float, float, list[dict], float]:
    goals = load.goal_rows(args.goals, seed=2)
    pool = load.HttpPool(server.http_port)
    channel = load.grpc_channel(server.grpc_target)
    rest = load.rest_caller(pool, load.post_json(load.GENERATE_PATH, load.rest_body(goals)))
    rpc = load.grpc_caller(channel, load.grpc_request(goals).SerializeToString(), timeout_s=5.0)
    call = load.alternating(rest, rpc)
    try:
        await load.closed_loop(call, workers=8, seconds=1.0)
        capacity = load.Phase("capacity", "", await load.closed_loop(
            call, workers=32, seconds=5.0), 5.0).throughput()
        rate = args.fraction * capacity
        print(f"capacity {capacity:.0f}/s; soaking at {rate:.0f}/s for {args.minutes:g} min",
              file=sys.stderr)
        outcomes, samples, skipped = await load.soak(call, rate=rate, seconds=args.minutes * 60,
                                                     pid=server.pid,
                                                     sample_s=min(10.0, args.window_s / 2))
    finally:
        await pool.close()
        await channel.close()
    if skipped:
        print(f"warning: the client skipped {skipped} requests (it could not keep up)",
              file=sys.stderr)
    rows = load.windows(outcomes, samples, window_s=args.window_s)
    first = max(mb for t, mb in samples if t <= args.window_s)
    return capacity, rate, rows, max(mb for _, mb in samples) - first


def main() -> None:
    parser = argparse.ArgumentParser(description=__doc__.splitlines()[0])
    parser.add_argument("--minutes", type=float, default=10.0, help="soak length (default 10)")
    parser.add_argument("--fraction", type=float, default=0.8, help="of capacity (default 0.8)")
    parser.add_argument("--goals", type=int, default=16, help="goals per request (default 16)")
    parser.add_argument("--window-s", type=float, default=60.0, help="report window (60 s)")
    parser.add_argument("--write-docs", action="store_true", help="update docs/reliability.md")
    parser.add_argument("serve_args", nargs="*", help="extra `trajgen serve` flags (after --)")
    args = parser.parse_args()
    server = load.ServeProcess(*args.serve_args)
    try:
        capacity, rate, rows, growth = asyncio.run(_soak(server, args))
    finally:
        drain = server.stop()
    lines = ["| window | sent | OK | other codes | OK p50 ms | OK p99 ms | server RSS MiB |",
             "|---|---|---|---|---|---|---|"]
    for r in rows:
        other = ", ".join(f"{k} {v}" for k, v in r["codes"].items() if k not in ("200", "OK"))
        lines.append(f"| {r['window']} | {r['sent']} | {r['ok']} | {other or '-'} | "
                     f"{load.fmt_ms(r['p50_ms'])} | {load.fmt_ms(r['p99_ms'])} | {r['rss_mb']} |")
    text = (f"Measured {time.strftime('%Y-%m-%d %H:%M UTC', time.gmtime())}, "
            f"{os.cpu_count()} cores, Python {platform.python_version()}: `trajgen serve` "
            f"defaults, {args.goals} goals per request, 100 states, REST and gRPC alternating, "
            f"{rate:.0f} requests/s = {args.fraction:.0%} of the measured {capacity:.0f}/s, "
            f"{args.minutes:g} min. RSS growth after the first window: {growth:.1f} MiB.\n"
            f"Server at the end: `{drain.strip()}`.\n\n" + "\n".join(lines))
    print(text)
    if args.write_docs:
        load.update_section(DOC, "bench_soak", text)


if __name__ == "__main__":
    main()
