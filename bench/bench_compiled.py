"""Benchmark: the batcher compiled by mypyc against its Python source, in the engine.

This is a benchmark, not a test. It runs `bench_planner.measure_engine` (64 concurrent callers
sending 1-goal requests, batched and with max_batch_rows=1, then one caller alone; as
`trajgen serve` runs by default) in child processes that take turns, one with the compiled
batcher and one with TRAJGEN_PURE_PYTHON=1 (its source), PAIRS pairs in alternating order, so both
see the same machine. Besides goals/s and latency it reports the event loop thread's CPU time per
request (`time.thread_time` around the batched rounds), which is what the compilation shortens.
Run `python bench/bench_compiled.py` (full), `--quick` (a check run) and `--no-doc` (do not touch
docs/benchmarks.md).
"""

from __future__ import annotations

import argparse
import datetime as _dt
import os
import sys
import time
from pathlib import Path

import numpy as np

sys.path.insert(0, str(Path(__file__).resolve().parent))
import bench_solver  # noqa: E402
from bench_solver import (  # noqa: E402
    DOC,
    ROOT,
    command_line,
    machine,
    machine_bullet,
    run_json_child,
    source_revision,
)

SECTION = "## Batcher: compiled by mypyc vs its Python source"
# trajgen.engine.PURE_PYTHON_ENV, not imported: importing trajgen starts JAX, which this parent
# process does not need (each child checks which batcher it ran, `run_child`).
PURE_PYTHON_ENV = "TRAJGEN_PURE_PYTHON"
FULL = {"pairs": 4, "engine_rounds": 15}
QUICK = {"pairs": 1, "engine_rounds": 2}

CHILD = r"""
import json, sys
sys.path.insert(0, {bench!r})
from trajgen.engine.planner import Planner, set_cpu_async_dispatch
set_cpu_async_dispatch()  # as `trajgen serve` runs
import bench_planner as bp
import trajgen.engine
reps = dict(bp.{reps}, engine_rounds={rounds})
e = bp.measure_engine(Planner.load(), bp.noisy_set_p(reps["pool"]), reps,
                      setups={{"": bp.SETUPS[""]}})
print(json.dumps({{"compiled": trajgen.engine.COMPILED["batcher"], "event_loop": e["event_loop"],
                  **{{k: e[k] for k in ("batched", "single", "lone")}}}}))
"""


def run_child(pure: bool, reps_name: str, rounds: int) -> dict:
    env = {k: v for k, v in os.environ.items() if k != PURE_PYTHON_ENV}
    if pure:
        env[PURE_PYTHON_ENV] = "1"
    code = CHILD.format(bench=str(Path(__file__).resolve().parent), reps=reps_name, rounds=rounds)
    result = run_json_child(code, env)
    if result["compiled"] == pure:
        raise SystemExit(f"the child ran the {'compiled' if pure else 'source'} batcher, "
                         f"not the {'source' if pure else 'compiled'} one: is it built?")
    return result


def summary(runs: list[dict]) -> dict:
    """Medians over a variant's child runs."""
    def med(load: str, key: str) -> float:
        return float(np.median([r[load][key] for r in runs]))
    return {"batched": med("batched", "goals_per_s"), "single": med("single", "goals_per_s"),
            "ratio": float(np.median([r["batched"]["goals_per_s"] / r["single"]["goals_per_s"]
                                      for r in runs])),
            "loop_batched_us": med("batched", "loop_us_per_request"),
            "loop_single_us": med("single", "loop_us_per_request"),
            "p50_ms": med("batched", "p50_ms"), "p99_ms": med("batched", "p99_ms"),
            "lone_p50_ms": med("lone", "p50_ms"), "lone_p99_ms": med("lone", "p99_ms")}


def main(argv: list[str] | None = None) -> int:
    ap = argparse.ArgumentParser(description=__doc__.splitlines()[0])
    ap.add_argument("--quick", action="store_true", help="fewer repeats (a fast check run)")
    ap.add_argument("--no-doc", action="store_true", help="do not update docs/benchmarks.md")
    args = ap.parse_args(argv)
    reps, reps_name = (QUICK, "QUICK") if args.quick else (FULL, "FULL")

    revision = source_revision()
    load = os.getloadavg()[0]
    t_start = time.perf_counter()
    runs: dict[bool, list[dict]] = {False: [], True: []}  # pure -> child results
    for pair in range(reps["pairs"]):
        for pure in ((False, True) if pair % 2 == 0 else (True, False)):
            print(f"pair {pair + 1}/{reps['pairs']}: {'source' if pure else 'compiled'} ...",
                  flush=True)
            runs[pure].append(run_child(pure, reps_name, reps["engine_rounds"]))
    elapsed = time.perf_counter() - t_start
    load_end = os.getloadavg()[0]
    compiled, source = summary(runs[False]), summary(runs[True])
    pair_gain = [c["batched"]["goals_per_s"] / s["batched"]["goals_per_s"]
                 for c, s in zip(runs[False], runs[True])]

    rows = [("batched, 64 callers x 1-goal requests (goals/s)", "batched", "{:,.0f}"),
            ("max_batch_rows=1, same load (goals/s)", "single", "{:,.0f}"),
            ("batching ratio (batched / max_batch_rows=1)", "ratio", "{:.1f}x"),
            ("event-loop CPU per request, batched (us)", "loop_batched_us", "{:.1f}"),
            ("event-loop CPU per request, max_batch_rows=1 (us)", "loop_single_us", "{:.1f}"),
            ("batched latency p50 / p99 (ms)", ("p50_ms", "p99_ms"), "{:.2f}"),
            ("one caller alone, latency p50 / p99 (ms)", ("lone_p50_ms", "lone_p99_ms"), "{:.3f}")]
    lines = ["| measure | compiled (mypyc) | Python source | compiled / source |",
             "|---|---:|---:|---:|"]
    for label, key, fmt in rows:
        if isinstance(key, tuple):
            cells = [" / ".join(fmt.format(v[k]) for k in key) for v in (compiled, source)]
            ratio = ""
        else:
            cells = [fmt.format(v[key]) for v in (compiled, source)]
            ratio = f"{compiled[key] / source[key]:.2f}"
        lines.append(f"| {label} | {cells[0]} | {cells[1]} | {ratio} |")
    table = "\n".join(lines)
    print()
    print(table)

    info = machine()
    date = _dt.datetime.now(_dt.timezone.utc).strftime("%Y-%m-%d %H:%M UTC")
    section = f"""{SECTION}

The micro-batcher (`trajgen/engine/batcher.py`) compiled by mypyc, as setup.py builds it, against
its Python source (`TRAJGEN_PURE_PYTHON=1`) in the engine, as `trajgen serve` runs it by default
({runs[False][0]['event_loop']} event loop, threads placed by the OS). Written by
`bench/bench_compiled.py` (its docstring gives the method).

- Command: `{command_line()}`
- Date: {date}; the whole run took {elapsed:.0f} s
- Source: {revision}
{machine_bullet(info, load, load_end)}
- Method: `bench_planner.measure_engine` with {reps['engine_rounds']} rounds, default setup only,
  in {2 * reps['pairs']} child processes that took turns ({reps['pairs']} pairs, the order
  alternating); each figure is the median over a variant's children of their median round
  (latencies: of their pooled percentiles). Event-loop CPU per request: `time.thread_time` of the
  loop's thread over the timed rounds, divided by their requests.
- Batched throughput, compiled / source, pair by pair: {', '.join(f'{g:.2f}' for g in pair_gain)}

{table}

The compiled batcher takes the event loop's bookkeeping of a request (admission, queueing, the
deadline heap, forming and settling batches) out of the interpreter; the future, the task and the
caller's own coroutine frames stay. With max_batch_rows=1 the device thread, not the loop, bounds
the throughput, so that path gains less and the batching ratio rises.
"""
    if not args.no_doc:
        bench_solver.write_section(section)
        print(f"\nwrote the section to {DOC.relative_to(ROOT)}")
    return 0


if __name__ == "__main__":
    raise SystemExit(main())
