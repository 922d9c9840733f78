"""Benchmark: one goal-optimisation step for 64 candidate goals, beside a plain generate call.

This is a benchmark, not a test. One process, the bundled model, 64 candidate goals drawn once
(x in [3, 9], y in [-2, 2], theta in [-0.4, 0.4], kappa0 = kappa_f = 0, seed 20261213), and the
fixed scenario of `SCENARIO` below: a 20-point reference polyline, 8 circular obstacles, the
curvature and steering-rate penalties and a preferred goal, with a linear speed profile.

Measured, each with `time.perf_counter` around a call that returns numpy arrays (so it waits for
the device), after one untimed call that compiles the shape, interleaved round-robin so that load
from other work falls on all of them alike:
  - one optimisation step (`optimize.build_step_fn`: the cost of 64 trajectories, its gradient
    through the planner by reverse mode, one Adam update), the function `optimize_goals` calls
    once per step, for refine_steps 0 and 2;
  - the baseline: `Planner.generate` of the same 64 goals (same num_samples, no profile), and the
    same with the speed profile (controls and limit checks);
  - a whole `optimize_goals` call of 20 steps (median of fewer calls), to show the loop's Python
    overhead over 20 x the step.
Figures are medians, the best call in brackets. `python bench/bench_optimize.py` (full),
`--quick` (fewer repeats), `--no-doc` (do not touch docs/benchmarks.md). It replaces only its
own section of docs/benchmarks.md.
"""

from __future__ import annotations

import argparse
import datetime as _dt
import os
import statistics
import sys
import time
from pathlib import Path

import numpy as np

sys.path.insert(0, str(Path(__file__).resolve().parent))
import bench_solver  # noqa: E402
from bench_solver import command_line, machine, machine_bullet, source_revision  # noqa: E402

SECTION = "## Goal optimisation: one gradient step for 64 candidate goals"
GOALS = 64
NUM_SAMPLES = 32
SEED = 20261213
FULL = {"rounds": 60, "loops": 5}
QUICK = {"rounds": 10, "loops": 2}


def make_goals() -> np.ndarray:
    rng = np.random.default_rng(SEED)
    goals = np.zeros((GOALS, 5), np.float32)
    goals[:, 0] = rng.uniform(3, 9, GOALS)
    goals[:, 1] = rng.uniform(-2, 2, GOALS)
    goals[:, 2] = rng.uniform(-0.4, 0.4, GOALS)
    return goals


def scenario():
    from trajgen.engine import optimize as opt

    xs = np.linspace(0.0, 12.0, 20)
    lane = np.column_stack([xs, 0.3 * np.sin(xs / 3.0)])
    rng = np.random.default_rng(SEED + 1)
    circles = np.column_stack([rng.uniform(2, 9, 8), rng.uniform(-2, 2, 8),
                               rng.uniform(0.2, 0.5, 8)])
    return opt.CostSpec(
        tracking=opt.Tracking(lane, 1.0),
        obstacles=opt.Obstacles(circles, 0.2, 2.0),
        smoothness=opt.Smoothness(curvature_weight=0.2, steering_rate_weight=0.05),
        preferred_goal=opt.PreferredGoal(7.0, 0.0, 0.0, 0.1))


def step_call(planner, goals, cost, speed_profile, refine_steps):
    """A zero-argument call running one optimisation step on the 64 goals (after compiling)."""
    import jax
    import jax.numpy as jnp

    from trajgen.engine import optimize as opt
    from trajgen.engine.controls import columns_for, kind_of, widen
    from trajgen.engine.planner import Variant

    variant = Variant(NUM_SAMPLES, False, refine_steps, speed_profile=kind_of(speed_profile))
    step_fn, adam = opt.build_step_fn(planner.config, variant)
    rows = jnp.asarray(widen(goals, columns_for(speed_profile)))
    scen = jax.tree.map(jnp.asarray, opt.scenario_from(cost, has_profile=True))
    state = adam.init(rows[:, :5])
    lr = jnp.float32(0.05)

    def call():
        out = step_fn(planner.weights, rows, state, scen, lr)
        return np.asarray(out[2])

    return call


def timed(calls: dict, rounds: int) -> dict:
    for call in calls.values():
        call()  # compile
    times = {name: [] for name in calls}
    for _ in range(rounds):
        for name, call in calls.items():
            t0 = time.perf_counter()
            call()
            times[name].append(time.perf_counter() - t0)
    return {name: (statistics.median(t), min(t), len(t)) for name, t in times.items()}


def main(argv: list[str] | None = None) -> int:
    ap = argparse.ArgumentParser(description=__doc__.splitlines()[0])
    ap.add_argument("--quick", action="store_true", help="fewer repeats (a fast check run)")
    ap.add_argument("--no-doc", action="store_true", help="do not update docs/benchmarks.md")
    args = ap.parse_args(argv)
    reps = QUICK if args.quick else FULL
    revision = source_revision()
    load = os.getloadavg()[0]
    t_start = time.perf_counter()

    from trajgen.engine import optimize as opt
    from trajgen.engine.controls import SpeedProfile
    from trajgen.engine.planner import Planner

    planner = Planner.load()
    goals = make_goals()
    cost = scenario()
    profile = SpeedProfile("linear", v0=1.0, vf=2.0)
    calls = {
        "step": step_call(planner, goals, cost, profile, 0),
        "step_refine2": step_call(planner, goals, cost, profile, 2),
        "generate": lambda: planner.generate(goals, num_samples=NUM_SAMPLES),
        "generate_profile": lambda: planner.generate(goals, num_samples=NUM_SAMPLES,
                                                     speed_profile=profile),
    }
    print("timing steps and generate calls ...", flush=True)
    r = timed(calls, reps["rounds"])

    def loop():
        return opt.optimize_goals(planner, goals, cost, num_samples=NUM_SAMPLES,
                                  speed_profile=profile, steps=20, time_budget_s=30.0)

    loop()  # compile the planner-cached step and the final plan
    loops = []
    for _ in range(reps["loops"]):
        t0 = time.perf_counter()
        result = loop()
        loops.append(time.perf_counter() - t0)
    drop = 1 - result.final_cost.sum() / result.cost_history[0].sum()
    load_end = os.getloadavg()[0]
    elapsed = time.perf_counter() - t_start

    def cell(name):
        med, best, count = r[name]
        return f"{med * 1e3:.2f} ms (best {best * 1e3:.2f}; {count} calls)"

    base = r["generate"][0]
    rows = [
        ("one optimisation step (cost + gradient + Adam), refine_steps=0", cell("step"),
         f"{r['step'][0] / base:.1f}x"),
        ("one optimisation step, refine_steps=2", cell("step_refine2"),
         f"{r['step_refine2'][0] / base:.1f}x"),
        ("baseline: `Planner.generate`, 64 goals, no profile", cell("generate"), "1.0x"),
        ("`Planner.generate` with the speed profile (controls, limit checks)",
         cell("generate_profile"), f"{r['generate_profile'][0] / base:.1f}x"),
        ("whole `optimize_goals`, 20 steps (+ final plan)",
         f"{statistics.median(loops) * 1e3:.1f} ms (best {min(loops) * 1e3:.1f}; {len(loops)} "
         f"calls); total cost fell {drop:.0%}", f"{statistics.median(loops) / base:.0f}x"),
    ]
    table = ["| measurement | median time | vs generate |", "|---|---|---|"]
    table += [f"| {a} | {b} | {c} |" for a, b, c in rows]
    print("\n".join(table))

    info = machine()
    date = _dt.datetime.now(_dt.timezone.utc).strftime("%Y-%m-%d %H:%M UTC")
    section = f"""{SECTION}

Time of one step of `POST /v1/goals:optimize` (`trajgen.engine.optimize`) for {GOALS} candidate
goals, {NUM_SAMPLES} states each, a linear speed profile (1 -> 2 m/s) and every cost term on (a
20-point polyline, 8 obstacles, curvature and steering-rate penalties, a preferred goal), beside a
plain `Planner.generate` of the same {GOALS} goals as the baseline, in the same run. Written by
`bench/bench_optimize.py` (its docstring gives the method).

- Command: `{command_line()}`
- Date: {date}; the whole run took {elapsed:.0f} s
- Source: {revision}
{machine_bullet(info, load, load_end)}
- jax {info['jax']} (backend: {info['jax_backend']}), numpy {info['numpy']}
- Timing: `time.perf_counter` around calls returning numpy arrays, one untimed compiling call
  first, {reps['rounds']} interleaved rounds; medians (best in brackets).

{chr(10).join(table)}
"""
    if not args.no_doc:
        bench_solver.write_section(section)
        print(f"updated {bench_solver.DOC}")
    return 0


if __name__ == "__main__":
    raise SystemExit(main())
