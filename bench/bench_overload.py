"""Benchmark: `trajgen serve` (default settings, bundled model) at twice its measured capacity.

This is a benchmark, not a test (tests/reliability/test_overload.py is the test). For each
transport: capacity = OK answers/s of closed-loop callers for --seconds; then an open-loop
arrival rate of --factor x that capacity for --seconds (arrivals do not wait for answers, as
independent clients would not); then the closed loop again (does throughput come back?). Every
request carries a deadline (--deadline-ms: `timeout_ms` on REST, the gRPC deadline on gRPC).
Reported per phase: requests sent, OK answers/s, status codes, latency p50/p99 of OK answers and
of rejections (429 / RESOURCE_EXHAUSTED), server RSS growth, and at the end the server's own count
of requests answered and accepted requests dropped (SIGTERM drain line).

The client is the cheap loopback client of tests/reliability/load.py (pre-encoded requests, no
response decoding); on a 2-core machine it still shares the cores with the server.

Run: `python bench/bench_overload.py [--seconds 3] [--goals 16] [--write-docs]`; prints a
markdown table; --write-docs replaces the overload section of docs/reliability.md.
`--scenarios-from FILE` instead renders the figures the reliability tests recorded in FILE
(TRAJGEN_RELIABILITY_REPORT=FILE pytest tests/reliability) as the scenario table.
"""

from __future__ import annotations

import argparse
import asyncio
import json
import os
import platform
import sys
import time
from pathlib import Path

ROOT = Path(__file__).resolve().parents[1]
sys.path.insert(0, str(ROOT))

from tests.reliability import load

DOC = ROOT / "docs" / "reliability.md"


def _callers(server: load.ServeProcess, transport: str, goals: int, deadline_s: float):
    rows = load.goal_rows(goals, seed=1)
    if transport == "REST":
        pool = load.HttpPool(server.http_port)
        raw = load.post_json(load.GENERATE_PATH, load.rest_body(rows, timeout_ms=deadline_s * 1e3))
        return load.rest_caller(pool, raw), pool.close
    channel = load.grpc_channel(server.grpc_target)
    raw = load.grpc_request(rows).SerializeToString()
    return load.grpc_caller(channel, raw, timeout_s=deadline_s), channel.close


async def _transport(server: load.ServeProcess, transport: str, args) -> list[dict]:
    call, close = _callers(server, transport, args.goals, args.deadline_ms / 1e3)
    try:
        await load.closed_loop(call, workers=8, seconds=0.5)
        before = load.Phase("capacity", f"{args.workers} closed-loop callers", await
                            load.closed_loop(call, workers=args.workers, seconds=args.seconds),
                            args.seconds)
        rate = args.factor * before.throughput()
        rss0 = load.rss_mb(server.pid)
        outcomes, skipped = await load.open_loop(call, rate=rate, seconds=args.seconds)
        over = load.Phase(f"{args.factor:g}x capacity", f"{rate:.0f} requests/s, open loop",
                          outcomes, args.seconds, skipped)
        growth = load.rss_mb(server.pid) - rss0
        after = load.Phase("after", f"{args.workers} closed-loop callers", await
                           load.closed_loop(call, workers=args.workers, seconds=args.seconds),
                           args.seconds)
    finally:
        await close()
    rows = []
    for phase in (before, over, after):
        row = phase.row()
        row.update(transport=transport, rss_growth_mb=round(growth, 1) if phase is over else None)
        rows.append(row)
    return rows


def _table(rows: list[dict]) -> str:
    lines = ["| transport | phase | offered | sent | OK/s | codes | OK p50 ms | OK p99 ms | "
             "rejected p50 ms | rejected p99 ms | RSS growth MiB |",
             "|---|---|---|---|---|---|---|---|---|---|---|"]
    for r in rows:
        codes = ", ".join(f"{k} {v}" for k, v in r["codes"].items())
        growth = "-" if r["rss_growth_mb"] is None else f"{r['rss_growth_mb']:.1f}"
        lines.append(f"| {r['transport']} | {r['phase']} | {r['offered']} | {r['sent']} | "
                     f"{r['ok_per_s']:.0f} | {codes} | {load.fmt_ms(r['ok_p50_ms'])} | "
                     f"{load.fmt_ms(r['ok_p99_ms'])} | {load.fmt_ms(r['rejected_p50_ms'])} | "
                     f"{load.fmt_ms(r['rejected_p99_ms'])} | {growth} |")
    return "\n".join(lines)


def _machine() -> str:
    return (f"{time.strftime('%Y-%m-%d %H:%M UTC', time.gmtime())}, {platform.node() or 'host'}: "
            f"{os.cpu_count()} cores, Python {platform.python_version()}")


def _overload(args) -> str:
    server = load.ServeProcess(*args.serve_args)
    try:
        rows = []
        for transport in ("REST", "gRPC"):
            rows += asyncio.run(_transport(server, transport, args))
            print(_table(rows[-3:]), file=sys.stderr)
    finally:
        drain = server.stop()
    tuned = " ".join(f"{k}={v}" for k, v in sorted(os.environ.items()) if k.startswith("TRAJGEN_"))
    return (f"Measured {_machine()}; `trajgen serve` {tuned or 'defaults'} "
            f"{' '.join(args.serve_args)}, {args.goals} goals per request, "
            f"100 states, deadline {args.deadline_ms:g} ms, {args.seconds:g} s per phase.\n"
            f"Server at the end: `{drain.strip()}`.\n\n" + _table(rows))


def _fmt_codes(codes) -> str:
    if isinstance(codes, dict) and codes and all(isinstance(v, dict) for v in codes.values()):
        return "; ".join(f"{k}: {_fmt_codes(v)}" for k, v in codes.items())
    if isinstance(codes, dict):
        return ", ".join(f"{k} {v}" for k, v in codes.items())
    return str(codes)


def _scenarios(path: Path) -> str:
    """The figures of a reliability test run, one row per scenario."""
    rows = ["| scenario | load offered | lost (accepted, unanswered) | codes seen | latency |",
            "|---|---|---|---|---|"]
    for line in path.read_text().splitlines():
        r = json.loads(line)
        name = r["scenario"]
        lost = "0"
        if "dropped" in r:
            lost = (f"{r['dropped']} (server answered {r['accepted']} OK, clients got "
                    f"{r['answered']})")
        latency = "-"
        if "ok_p50_ms" in r:
            latency = f"OK p50 {load.fmt_ms(r['ok_p50_ms'])} ms, p99 {load.fmt_ms(r['ok_p99_ms'])} ms"
        if "victim_p50_ms_during" in r:
            latency = (f"victim p50 {r['victim_p50_ms_before']:.1f} ms before, "
                       f"{r['victim_p50_ms_during']:.1f} ms during, max "
                       f"{r['victim_max_ms_during']:.0f} ms; server RSS {r['server_rss_mb']} MiB")
        if "phases" in r:
            over = r["phases"][1]
            latency = (f"OK p50 {load.fmt_ms(over['ok_p50_ms'])} / p99 "
                       f"{load.fmt_ms(over['ok_p99_ms'])} ms; rejected p50 "
                       f"{load.fmt_ms(over['rejected_p50_ms'])} / p99 "
                       f"{load.fmt_ms(over['rejected_p99_ms'])} ms; RSS +{r['rss_growth_mb']} MiB; "
                       f"after: {r['phases'][2]['ok_per_s']:.0f} OK/s (before "
                       f"{r['phases'][0]['ok_per_s']:.0f})")
            r["offered"] = (f"{over['offered']} = 2x capacity, {r['goals_per_request']} goals, "
                            f"deadline {r['deadline_ms']:g} ms, in-flight limit "
                            f"{r['in_flight_limit']}")
            r["codes"] = over["codes"]
        if "windows" in r:
            p99 = [w["p99_ms"] for w in r["windows"] if w["p99_ms"] is not None]
            latency = (f"per-window OK p99 {min(p99):.0f}-{max(p99):.0f} ms; RSS growth after "
                       f"the first window {r['rss_growth_mb']} MiB")
        rows.append(f"| {name} | {r.get('offered', '-')} | {lost} | {_fmt_codes(r.get('codes'))} "
                    f"| {latency} |")
    return "\n".join(rows)


def main() -> None:
    parser = argparse.ArgumentParser(description=__doc__.splitlines()[0])
    parser.add_argument("--seconds", type=float, default=3.0, help="per phase (default 3)")
    parser.add_argument("--goals", type=int, default=16, help="goals per request (default 16)")
    parser.add_argument("--deadline-ms", type=float, default=1000.0, help="default 1000")
    parser.add_argument("--factor", type=float, default=2.0, help="x capacity (default 2)")
    parser.add_argument("--workers", type=int, default=32, help="closed-loop callers (32)")
    parser.add_argument("--write-docs", action="store_true", help="update docs/reliability.md")
    parser.add_argument("--section", default="bench_overload",
                        help="docs section to replace (default bench_overload)")
    parser.add_argument("--scenarios-from", type=Path, metavar="FILE",
                        help="render the reliability tests' figures instead of running")
    parser.add_argument("serve_args", nargs="*", help="extra `trajgen serve` flags (after --)")
    args = parser.parse_args()
    if args.scenarios_from:
        first = json.loads(args.scenarios_from.read_text().splitlines()[0])["at"]
        text, section = _scenarios(args.scenarios_from), "scenarios"
        text = (f"Recorded by one run of `tests/reliability` starting {first} on "
                f"{platform.node() or 'this host'} ({os.cpu_count()} cores, Python "
                f"{platform.python_version()}).\n\n" + text)
    else:
        text, section = _overload(args), args.section
    print(text)
    if args.write_docs:
        load.update_section(DOC, section, text)


if __name__ == "__main__":
    main()
