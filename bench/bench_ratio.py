"""Benchmark: the engine's batching ratio over repeated runs, by default and with inline batches.

This is a benchmark, not a test. The batching target of the engine issue (64 callers x 1-goal
requests, batched / max_batch_rows=1, >= 10x) is one median per run of `bench_planner.py`, and on
a shared 2-core virtual machine it moves by more than 10 % from one run to the next. This runs
`bench_planner.measure_engine` (15 alternating rounds, as in bench_planner) in RUNS fresh child
processes one after another, each with two setups: as `trajgen serve` runs by default and with
`inline_max_rows` (bench_planner.INLINE_MAX_ROWS), and reports every run's figures, their median
and range, and how many runs met the target. Run `python bench/bench_ratio.py` (full), `--quick`
(a check run) and `--no-doc` (do not touch docs/benchmarks.md).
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
from bench_planner import INLINE_MAX_ROWS, TARGET_BATCHING  # noqa: E402  (no JAX backend here)
from bench_solver import (  # noqa: E402
    DOC,
    ROOT,
    command_line,
    machine,
    machine_bullet,
    run_json_child,
    source_revision,
)

SECTION = "## Engine: the batching ratio over repeated runs"
FULL = {"runs": 8, "engine_rounds": 15}
QUICK = {"runs": 2, "engine_rounds": 2}
SETUP_NAMES = {"": "default", " inline": f"inline_max_rows={INLINE_MAX_ROWS}"}

CHILD = r"""
import json, sys
sys.path.insert(0, {bench!r})
from trajgen.engine.planner import Planner, set_cpu_async_dispatch
set_cpu_async_dispatch()  # as `trajgen serve` runs
import bench_planner as bp
reps = dict(bp.{reps}, engine_rounds={rounds})
setups = {{suffix: bp.SETUPS[suffix] for suffix in {suffixes!r}}}
e = bp.measure_engine(Planner.load(), bp.noisy_set_p(reps["pool"]), reps, setups)
print(json.dumps({{suffix: {{load: e[load + suffix] for load in ("batched", "single", "lone")}}
                  for suffix in setups}}))
"""


def run_child(reps_name: str, rounds: int) -> dict:
    """One fresh process: suffix -> load -> bench_planner's figures."""
    code = CHILD.format(bench=str(Path(__file__).resolve().parent), reps=reps_name,
                        rounds=rounds, suffixes=tuple(SETUP_NAMES))
    return run_json_child(code)


def main(argv: list[str] | None = None) -> int:
    ap = argparse.ArgumentParser(description=__doc__.splitlines()[0])
    ap.add_argument("--quick", action="store_true", help="fewer repeats (a fast check run)")
    ap.add_argument("--no-doc", action="store_true", help="do not update docs/benchmarks.md")
    args = ap.parse_args(argv)
    reps, reps_name = (QUICK, "QUICK") if args.quick else (FULL, "FULL")

    revision = source_revision()
    load = os.getloadavg()[0]
    t_start = time.perf_counter()
    runs = []
    for run in range(reps["runs"]):
        print(f"run {run + 1}/{reps['runs']} ...", flush=True)
        runs.append(run_child(reps_name, reps["engine_rounds"]))
    elapsed = time.perf_counter() - t_start
    load_end = os.getloadavg()[0]

    def ratio(run: dict, suffix: str) -> float:
        return run[suffix]["batched"]["goals_per_s"] / run[suffix]["single"]["goals_per_s"]

    lines = ["| run | " + " | ".join(f"{name}: batched / max_batch_rows=1 goals/s, ratio, "
                                       "one caller p50" for name in SETUP_NAMES.values()) + " |",
             "|---|" + "---|" * len(SETUP_NAMES)]
    for i, run in enumerate(runs, 1):
        cells = [f"{run[s]['batched']['goals_per_s']:,.0f} / {run[s]['single']['goals_per_s']:,.0f}"
                 f", {ratio(run, s):.1f}x, {run[s]['lone']['p50_ms']:.3f} ms"
                 for s in SETUP_NAMES]
        lines.append(f"| {i} | " + " | ".join(cells) + " |")
    summary = []
    for suffix, name in SETUP_NAMES.items():
        ratios = [ratio(run, suffix) for run in runs]
        line = (f"- {name}: ratio median {np.median(ratios):.1f}x, range {min(ratios):.1f}x to "
                f"{max(ratios):.1f}x")
        if not suffix:  # the target is the default setup's
            met = sum(r >= TARGET_BATCHING for r in ratios)
            line += f"; {met} of {len(runs)} runs >= {TARGET_BATCHING:.0f}x (the target)"
        summary.append(line)
    table, summary_text = "\n".join(lines), "\n".join(summary)
    print()
    print(table)
    print(summary_text)

    info = machine()
    date = _dt.datetime.now(_dt.timezone.utc).strftime("%Y-%m-%d %H:%M UTC")
    section = f"""{SECTION}

Section 5 of the planner benchmark repeated in {len(runs)} fresh processes, one after another: 64
concurrent callers sending 1-goal requests, batched (max_batch_rows=512) and with
max_batch_rows=1, and one caller alone, as `trajgen serve` runs by default and with
inline_max_rows={INLINE_MAX_ROWS}. Written by `bench/bench_ratio.py` (its docstring gives the
method).

- Command: `{command_line()}`
- Date: {date}; the whole run took {elapsed:.0f} s
- Source: {revision}
{machine_bullet(info, load, load_end)}
- Method: each run is `bench_planner.measure_engine` with {reps['engine_rounds']} rounds in which
  the setups and loads take turns; its goals/s are the median round's.

{table}

{summary_text}
"""
    if not args.no_doc:
        bench_solver.write_section(section)
        print(f"\nwrote the section to {DOC.relative_to(ROOT)}")
    return 0


if __name__ == "__main__":
    raise SystemExit(main())
