"""Benchmark: the planner on the paper's set P, dense vs sparse, network vs solver, batching.

This is a benchmark, not a test. Everything runs in one process on the same goals: the paper's
set P (`trajgen.offline.evaluate.set_p()`, 500 goals, kappa0 = 0) with fresh noise added at each
evaluation, as the paper does (N(0, 0.05) m on x and y, N(0, 0.01) rad on theta; the noisy copies
are drawn ahead of time, rounded to float32, and every method gets the same copies, so no RNG
cost is timed and the float64 solver sees exactly the goals the float32 planner sees).

Measured (each with `time.perf_counter` around a call that returns numpy arrays, so it blocks
until the result is ready; one untimed warm-up call first, which compiles the shape; the calls
of 1-4 are timed interleaved, round-robin on the same fresh goal set per round, so that load
from other work on a shared machine falls on all of them alike; each runs a few times in a row
per round, and the first of those, "cold" after other work, is reported beside the rest):
  1. `Planner.run_bucket` (the compiled call, 500 goals padded to the 512 bucket) with params and
     100 states per trajectory, in calls per second ("Hz"); the same through `Planner.generate`
     (validation and splitting in Python); with num_samples=0 (params only); and, to split the
     time, the network alone (`predict_params`) and the 100-state sampling alone, jitted here.
  2. The dense network (every region for every input, the paper's formulation) against the
     sparse one, both as the same full planner composition written here (network -> params ->
     100 states, jitted), and as the network alone.
  3. `trajgen.solve` (float64, cold from its initial guess with its fallbacks) against the raw
     network (refine_steps=0) and against network + k Newton steps, k the smallest in 1..5 whose
     endpoint errors are all <= 1e-5 on these goals. Endpoint errors are measured independently
     of both (`bench_solver.true_endpoint_error`: 256-node Gauss-Legendre in float64).
  4. jacobians=True (100 states) against the plain call.
  5. The Engine: 64 concurrent asyncio callers sending 1-goal requests, batched vs
     max_batch_rows=1, and one caller alone: as `trajgen serve` runs it by default (uvloop where
     installed, threads placed by the OS), with colocate_threads=True, with inline_max_rows=64,
     and on asyncio's own loop.
  6. Peak RSS and cold start-up time (load + warm-up of every bucket) in a fresh subprocess.

Per-call figures are the median of the warm calls ("Hz" = 1 / median); the best call and the
cold median are shown too. JAX's CPU async dispatch is off, as in `trajgen serve`. Run `python bench/bench_planner.py` (full), `--quick` (fewer repeats, a check run) and
`--no-doc` (do not touch docs/benchmarks.md). Prints a table with PASS/MISS against each target
and replaces the section named in SECTION of docs/benchmarks.md.
"""

from __future__ import annotations

import argparse
import asyncio
import dataclasses
import datetime as _dt
import json
import os
import resource
import subprocess
import sys
import time
from pathlib import Path

import numpy as np

# bench/ is on sys.path when this file runs as a script; reuse the solver benchmark's helpers
# (timing, machine description, source revision, doc writing, independent endpoint error).
sys.path.insert(0, str(Path(__file__).resolve().parent))
import bench_solver  # noqa: E402
from bench_solver import (  # noqa: E402
    DOC,
    ROOT,
    command_line,
    machine,
    source_revision,
    true_endpoint_error,
)

from trajgen.engine.batcher import BatcherConfig  # noqa: E402  (no JAX backend starts here)
from trajgen.limits import DEFAULT_COLOCATE_THREADS, DEFAULT_EVENT_LOOP  # noqa: E402

SECTION = "## Planner: the paper's benchmark, dense vs sparse, network vs solver, batching"

SEED = 20240608
# The paper's evaluation noise (standard deviations): metres on x and y, radians on theta.
NOISE_XY_M = 0.05
NOISE_THETA_RAD = 0.01
NUM_SAMPLES = 100
# Refinement must bring every endpoint error (max over x, y in m and theta in rad) below this.
REFINE_TARGET = 1e-5
MAX_REFINE_TRY = 5
# Engine benchmark: concurrent callers, 1-goal requests per caller, per-request deadline.
CALLERS = 64
ENGINE_TIMEOUT_S = 30.0  # generous: the comparison is throughput, not admission control
ENGINE_MAX_DELAY_S = BatcherConfig.max_delay_s  # the default
ENGINE_MAX_BATCH_ROWS = 512
# Engine setups, name suffix -> (event loop, colocate_threads, inline_max_rows): as `trajgen serve`
# runs by default, then with each of those settings changed.
INLINE_MAX_ROWS = 64  # the inline setup: batches up to the benchmark's 64 callers run on the loop
SETUPS = {"": (DEFAULT_EVENT_LOOP, DEFAULT_COLOCATE_THREADS, BatcherConfig.inline_max_rows),
          " colocated": (DEFAULT_EVENT_LOOP, True, BatcherConfig.inline_max_rows),
          " inline": (DEFAULT_EVENT_LOOP, DEFAULT_COLOCATE_THREADS, INLINE_MAX_ROWS),
          " asyncio": ("asyncio", DEFAULT_COLOCATE_THREADS, BatcherConfig.inline_max_rows)}

KERNELS_NATIVE = ("the native CPU kernels (`trajgen.native`: the sparse network and the sampled "
                  "states as XLA custom calls)")

# Targets from the issue, and the paper's figure.
TARGET_HZ = 1000.0
PAPER_HZ = 230.0  # 500 trajectories per call on an RTX 2070 Super
TARGET_DENSE_RATIO = 50.0
TARGET_RAW_VS_SOLVE = 20.0
TARGET_REFINED_VS_SOLVE = 5.0
TARGET_JACOBIAN_COST = 4.0  # at most
TARGET_BATCHING = 10.0

# Timed calls: rounds of the interleaved loop ("fast": every fast call runs once per round), how
# often the slow ones run in them (solve, dense, jac), how many times in a row each call runs in
# a round ("burst": the first is cold, the rest warm), 1-goal requests per engine caller, and
# how many noisy copies of set P there are (one per round).
# Engine: rounds, each a batched round of `requests` per caller (100 x 64 callers lasts ~0.3 s;
# 20 gave ~0.1 s, where one scheduler hiccup moved the ratio by 20 %) and a max_batch_rows=1
# round of `single_requests` per caller (about as long).
FULL = {"fast": 200, "solve": 20, "dense": 4, "jac": 40, "burst": 3, "requests": 100,
        "single_requests": 10, "lone_requests": 200, "engine_rounds": 15, "pool": 200}
QUICK = {"fast": 30, "solve": 5, "dense": 2, "jac": 10, "burst": 2, "requests": 5,
         "single_requests": 2, "lone_requests": 20, "engine_rounds": 2, "pool": 30}


# ---------------------------------------------------------------------------------------------
# goals and functions under test
# ---------------------------------------------------------------------------------------------

def noisy_set_p(count: int, seed: int = SEED) -> list[np.ndarray]:
    """`count` noisy copies of set P, each `(500, 5)` float32 (float32 so all methods agree)."""
    from trajgen.offline.evaluate import set_p

    rng = np.random.default_rng(seed)
    base = set_p()
    sigma = np.array([NOISE_XY_M, NOISE_XY_M, NOISE_THETA_RAD, 0.0, 0.0])
    return [(base + rng.normal(size=base.shape) * sigma).astype(np.float32) for _ in range(count)]


def dense_predict_params(config, weights, goals):
    """`predict_params` with the dense network: the same composition, every region evaluated."""
    import jax.numpy as jnp

    from trajgen.limits import PARAM_COLUMNS
    from trajgen.model.irbfn import apply_dense
    from trajgen.model.predict import model_inputs

    outputs = apply_dense(weights, config, model_inputs(config, goals)).astype(goals.dtype)
    columns = {"kappa0": goals[:, 3], "kappa3": goals[:, 4]}
    for i, name in enumerate(config.output_names):
        columns[name] = outputs[:, i]
    return jnp.stack([columns[name] for name in PARAM_COLUMNS], axis=-1)


def build_network_plan_fn(config, predict_fn, num_samples: int):
    """jit of `(weights, goals (n, 5)) -> (params (n, 5), states (n, S, 5) or None)`, pure JAX
    (`spiral.sample_states`), whichever network `predict_fn` is."""
    import jax

    from trajgen.core import spiral

    def plan(weights, goals):
        params = predict_fn(config, weights, goals)
        if not num_samples:
            return params, None
        return params, jax.vmap(lambda p: spiral.sample_states(p, num_samples))(params)

    return jax.jit(plan)


def build_states_fn(serving_weights, num_samples: int):
    """jit of `params (n, 5) -> states (n, S, 5)`: the sampling alone, as the planner does it
    with these serving weights (the native kernel beside native weights)."""
    import jax

    from trajgen.engine.planner import states_fn

    sample = states_fn(serving_weights)
    return jax.jit(lambda params: sample(params, num_samples))


def blocking(fn, *args):
    """Call a jitted function and bring every output back as numpy (which blocks)."""
    out = fn(*args)
    outs = out if isinstance(out, tuple) else (out,)
    return [None if a is None else np.asarray(a) for a in outs]


def timed_interleaved(calls: dict, pool: list[np.ndarray], rounds: int,
                      burst: int = 1) -> dict[str, dict]:
    """Time several calls round-robin, so that they all see the same load on a shared machine.

    In round i (0 .. rounds - 1) every call whose stride divides i runs `burst` times in a row on
    the fresh goal set pool[i % len(pool)], each timed on its own. With burst > 1 the first call
    of each burst is "cold" (it follows other calls, which took the caches and may have left
    JAX's pool threads spinning) and the others "warm" (a call following itself, as batches of
    one variant follow each other in a loaded server); the figures are the warm calls', the
    cold median is kept beside them. Warm the calls up (compile) before this.

    Args:
      calls: name -> (fn(goals), stride); a slow call gets a stride above 1 and runs less often.
      pool: noisy goal sets, `(500, 5)` float32 each.
      rounds: number of rounds.
      burst: calls in a row per call and round (1: every call is cold and counts).
    Returns:
      name -> dict median_s, best_s, hz (1 / median), best_hz, repeats (timed calls counted),
      cold_median_s (the first calls of the bursts).
    """
    times: dict[str, list[float]] = {name: [] for name in calls}
    for i in range(rounds):
        goals = pool[i % len(pool)]
        for name, (fn, stride) in calls.items():
            if i % stride == 0:
                for _ in range(burst):
                    t0 = time.perf_counter()
                    fn(goals)
                    times[name].append(time.perf_counter() - t0)
    out = {}
    for name, ts in times.items():
        cold, warm = ts[::burst], [t for j, t in enumerate(ts) if burst == 1 or j % burst]
        median, best = float(np.median(warm)), min(warm)
        out[name] = {"median_s": median, "best_s": best, "hz": 1.0 / median,
                     "best_hz": 1.0 / best, "repeats": len(warm),
                     "cold_median_s": float(np.median(cold))}
    return out


def max_rss_mib() -> float:
    return resource.getrusage(resource.RUSAGE_SELF).ru_maxrss / 1024.0  # KiB on Linux


def endpoint_error_of(goal_sets: list[np.ndarray], params: list[np.ndarray]) -> np.ndarray:
    """Independent max |endpoint - goal| of every goal (float64 quadrature), concatenated."""
    return np.concatenate([true_endpoint_error(g.astype(np.float64), p.astype(np.float64))
                           for g, p in zip(goal_sets, params)])


# ---------------------------------------------------------------------------------------------
# measurements
# ---------------------------------------------------------------------------------------------

def check_accuracy(planner, pool: list[np.ndarray], reps: dict) -> dict:
    """Untimed: the solver's residuals, the raw network's errors and the refine_steps needed."""
    import trajgen
    from trajgen.engine.planner import Variant

    r: dict = {}
    solve_sets = pool[: reps["solve"]]
    solved = [trajgen.solve(g.astype(np.float64)) for g in solve_sets]
    r["solve_converged"] = float(np.mean([s.converged.mean() for s in solved]))
    r["solve_iterations"] = float(np.mean([s.iterations.mean() for s in solved]))
    r["solve_residual_max"] = max(float(s.residual.max()) for s in solved)
    r["solve_error_max"] = float(endpoint_error_of(solve_sets, [s.params for s in solved]).max())
    check_sets = pool[: max(reps["solve"], 10)]
    r["check_sets"] = len(check_sets)
    raw = [planner.run_bucket(g, Variant(num_samples=0))[0]["params"] for g in check_sets]
    raw_err = endpoint_error_of(check_sets, raw)
    r["raw_error_mean"], r["raw_error_max"] = float(raw_err.mean()), float(raw_err.max())
    r["refine"], r["refine_k"] = {}, None
    for k in range(1, MAX_REFINE_TRY + 1):
        variant = Variant(num_samples=0, refine_steps=k)
        err = endpoint_error_of(check_sets, [planner.run_bucket(g, variant)[0]["params"]
                                             for g in check_sets])
        over = int((err > REFINE_TARGET).sum())
        r["refine"][k] = {"error_max": float(err.max()), "error_mean": float(err.mean()),
                          "over": over}
        print(f"  refine_steps={k}: max endpoint error {err.max():.2e} ({over} of {err.size} "
              f"above {REFINE_TARGET:g})", flush=True)
        if over == 0:
            r["refine_k"] = k
            break
    # Time the last one tried when none reached the target (reported as a MISS).
    r["refine_timed_k"] = r["refine_k"] or MAX_REFINE_TRY
    return r


def measure_in_process(planner, pool: list[np.ndarray], reps: dict) -> dict:
    """Sections 1-4: planner calls, dense vs sparse, solver, Jacobians, timed interleaved."""
    import jax.numpy as jnp

    import trajgen
    from trajgen.engine.planner import Planner, Variant
    from trajgen.model.predict import predict_params

    r = check_accuracy(planner, pool, reps)
    k = r["refine_timed_k"]
    weights, config = planner.weights, planner.config
    serving = planner.serving_weights  # what the planner's compiled functions take
    # The same planner with the pure-JAX functions: the implementation the kernels replace.
    reference = Planner(config, planner.weights, planner.metadata, buckets=planner.buckets,
                        kernels="jax")
    plain = Variant(num_samples=NUM_SAMPLES)
    r["bucket"] = planner.run_bucket(pool[0], plain)[1]
    r["kernels"] = "native" if planner.native else "jax"
    r["n"] = pool[0].shape[0]
    params0 = jnp.asarray(planner.run_bucket(pool[0], Variant(num_samples=0))[0]["params"])
    net_fn = build_network_plan_fn(config, predict_params, 0)
    states_fn = build_states_fn(serving, NUM_SAMPLES)
    sparse_fn = build_network_plan_fn(config, predict_params, NUM_SAMPLES)
    dense_fn = build_network_plan_fn(config, dense_predict_params, NUM_SAMPLES)
    dense_net_fn = build_network_plan_fn(config, dense_predict_params, 0)

    def every(count: int) -> int:
        return max(1, reps["fast"] // count)

    calls = {
        "run_bucket": (lambda g: planner.run_bucket(g, plain), 1),
        "generate": (lambda g: planner.generate(g, num_samples=NUM_SAMPLES), 1),
        "params_only": (lambda g: planner.run_bucket(g, Variant(num_samples=0)), 1),
        "one_goal": (lambda g: planner.run_bucket(g[:1], plain), 1),  # section 5's executions
        "jax_run_bucket": (lambda g: reference.run_bucket(g, plain), 1),
        # numpy in, as run_bucket passes it (jnp.asarray first would add ~0.15 ms)
        "network_only": (lambda g: blocking(net_fn, serving, g), 1),
        "states_only": (lambda g: blocking(states_fn, params0), 1),
        "refined": (lambda g: planner.run_bucket(g, Variant(num_samples=0, refine_steps=k)), 1),
        "refined_states": (lambda g: planner.run_bucket(g, Variant(NUM_SAMPLES, refine_steps=k)),
                           1),
        "sparse_plan": (lambda g: blocking(sparse_fn, weights, jnp.asarray(g)), 1),
        "jacobians": (lambda g: planner.run_bucket(g, Variant(NUM_SAMPLES, jacobians=True)),
                      every(reps["jac"])),
        "jax_jacobians": (lambda g: reference.run_bucket(g, Variant(NUM_SAMPLES, jacobians=True)),
                          every(reps["jac"])),
        "solve": (lambda g: trajgen.solve(g.astype(np.float64)), every(reps["solve"])),
        "dense_plan": (lambda g: blocking(dense_fn, weights, jnp.asarray(g)), every(reps["dense"])),
        "dense_network": (lambda g: blocking(dense_net_fn, weights, jnp.asarray(g)),
                          every(reps["dense"])),
    }
    dense = ("dense_plan", "dense_network")
    for name, (fn, _) in calls.items():  # warm-up: compile every shape before any timing
        if name not in dense:
            fn(pool[0])
    r["rss_sparse_mib"] = max_rss_mib()
    for name in dense:
        calls[name][0](pool[0])
    sp = blocking(sparse_fn, weights, jnp.asarray(pool[0]))[0]
    de = blocking(dense_fn, weights, jnp.asarray(pool[0]))[0]
    r["dense_sparse_diff"] = float(np.abs(sp - de).max())
    r.update(timed_interleaved(calls, pool, reps["fast"], reps["burst"]))
    r["burst"] = reps["burst"]
    r["rss_all_mib"] = max_rss_mib()
    return r


def measure_engine(planner, pool: list[np.ndarray], reps: dict, setups: dict = SETUPS) -> dict:
    """Section 5: CALLERS concurrent 1-goal callers, batched vs max_batch_rows=1, and one caller
    alone, in four setups (`setups`, default SETUPS): as `trajgen serve` runs by default, with
    the engine's threads colocated on one CPU (`colocate_threads`), with batches of up to
    INLINE_MAX_ROWS rows run on the event loop (`inline_max_rows`), and on asyncio's own loop.

    The twelve engines (three loads, four setups) take turns: `engine_rounds` rounds, each
    running, for each setup, a batched round (`requests` per caller), a max_batch_rows=1 round
    (`single_requests` per caller, sized to last about as long) and one caller's
    `lone_requests`, so all see the same machine. A setup's engines run on a new event loop of
    its kind for its turn (and the pin is the loop thread's, so setups cannot run at once), and
    are warmed by 2 untimed requests per caller. goals/s is the median round's; latencies are
    pooled over the rounds.
    """
    from trajgen.engine import loops
    from trajgen.engine.engine import Engine
    from trajgen.engine.planner import Variant
    from trajgen.errors import TrajgenError

    variant = Variant(num_samples=NUM_SAMPLES)
    goals = np.concatenate(pool)  # every caller takes its own rows
    batched = BatcherConfig(max_batch_rows=ENGINE_MAX_BATCH_ROWS, max_delay_s=ENGINE_MAX_DELAY_S)
    single = BatcherConfig(max_batch_rows=1, max_delay_s=ENGINE_MAX_DELAY_S)
    # load -> (batcher config, callers, requests per caller); "lone" is one caller's latency
    loads = {"batched": (batched, CALLERS, reps["requests"]),
             "single": (single, CALLERS, reps["single_requests"]),
             "lone": (batched, 1, reps["lone_requests"])}
    figures = {name + suffix: {"rates": [], "latencies": [], "errors": 0, "batch_rows": [],
                               "compute_ms": [], "batches": 0, "wall_s": 0.0, "loop_cpu_s": 0.0}
               for suffix in setups for name in loads}

    async def caller(engine: Engine, c: int, count: int, into: dict | None) -> None:
        for i in range(count):
            row = goals[(c * count + i) % len(goals)][None]
            t0 = time.perf_counter()
            try:
                _, timing = await engine.generate(row, variant, timeout_s=ENGINE_TIMEOUT_S)
            except TrajgenError:
                if into is not None:
                    into["errors"] += 1
                continue
            if into is not None:
                into["latencies"].append(time.perf_counter() - t0)
                into["batch_rows"].append(timing.batch_rows)
                into["compute_ms"].append(timing.compute_ms)

    async def turn(suffix: str, colocate: bool, inline_max_rows: int) -> None:
        engines = {name: Engine(planner,
                                dataclasses.replace(config, inline_max_rows=inline_max_rows),
                                warmup_variants=(variant,), colocate_threads=colocate)
                   for name, (config, _, _) in loads.items()}
        for engine in engines.values():
            await engine.start()
        try:
            for name, engine in engines.items():
                f = figures[name + suffix]
                _, callers, count = loads[name]
                await asyncio.gather(*(caller(engine, c, 2, None) for c in range(callers)))
                batches_before = engine.batcher.stats().batches
                done_before = len(f["latencies"])
                t0, cpu0 = time.perf_counter(), time.thread_time()
                await asyncio.gather(*(caller(engine, c, count, f) for c in range(callers)))
                wall = time.perf_counter() - t0
                f["loop_cpu_s"] += time.thread_time() - cpu0  # the event loop's thread only
                f["rates"].append((len(f["latencies"]) - done_before) / wall)
                f["batches"] += engine.batcher.stats().batches - batches_before
                f["wall_s"] += wall
        finally:
            for engine in engines.values():
                await engine.stop()

    for _ in range(reps["engine_rounds"]):
        for suffix, (event_loop, colocate, inline_max_rows) in setups.items():
            loops.run(turn(suffix, colocate, inline_max_rows), event_loop)

    out = {}
    for name, f in figures.items():
        lat = np.array(f["latencies"])
        out[name] = {
            "goals_per_s": float(np.median(f["rates"])), "rates": f["rates"],
            "wall_s": f["wall_s"], "requests": len(lat), "errors": f["errors"],
            "p50_ms": float(np.percentile(lat, 50) * 1e3),
            "p99_ms": float(np.percentile(lat, 99) * 1e3),
            "mean_batch_rows": float(np.mean(f["batch_rows"])), "batches": f["batches"],
            # A 1-goal request's compute_ms is its batch's device time: averaged over the
            # requests it is the row-weighted mean batch time, close to the plain mean here
            # (batches are all about the same size).
            "batch_ms": float(np.mean(f["compute_ms"])),
            "device_busy": f["batches"] * float(np.mean(f["compute_ms"])) / 1e3 / f["wall_s"],
            "loop_us_per_request": f["loop_cpu_s"] / len(lat) * 1e6}
    out["event_loop"] = loops.resolve(DEFAULT_EVENT_LOOP)
    for suffix in setups:
        out["round_ratios" + suffix] = [b / s for b, s in zip(out["batched" + suffix]["rates"],
                                                               out["single" + suffix]["rates"])]
    return out


COLD_START = r"""
import json, resource, time
t0 = time.perf_counter()
from trajgen.engine.planner import Planner, Variant, set_cpu_async_dispatch
import numpy as np
set_cpu_async_dispatch()
t1 = time.perf_counter()
planner = Planner.load()
t2 = time.perf_counter()
planner.warmup([Variant()])
t3 = time.perf_counter()
rss_ready = resource.getrusage(resource.RUSAGE_SELF).ru_maxrss / 1024.0
from trajgen.offline.evaluate import set_p
goals = set_p().astype(np.float32)
compiles = planner.compiles
for _ in range(20):
    planner.run_bucket(goals, Variant())
print(json.dumps({"import_s": t1 - t0, "load_s": t2 - t1, "warmup_s": t3 - t2,
                  "ready_s": t3 - t1, "buckets": list(planner.buckets),
                  "compiles": compiles, "recompiles": planner.compiles - compiles,
                  "rss_ready_mib": rss_ready,
                  "rss_serving_mib": resource.getrusage(resource.RUSAGE_SELF).ru_maxrss / 1024.0}))
"""


def measure_cold_start() -> dict:
    """Section 6: a fresh interpreter, Planner.load() then warm-up of every bucket."""
    out = subprocess.run([sys.executable, "-c", COLD_START], cwd=ROOT, check=True,
                         capture_output=True, text=True, timeout=300)
    return json.loads(out.stdout.strip().splitlines()[-1])


# ---------------------------------------------------------------------------------------------
# report
# ---------------------------------------------------------------------------------------------

def verdict(ok: bool) -> str:
    return "PASS" if ok else "MISS"


def ms(seconds: float) -> str:
    return f"{seconds * 1e3:.2f} ms"


def timing_cell(t: dict) -> str:
    return (f"{ms(t['median_s'])} ({t['hz']:,.0f} Hz; best {t['best_hz']:,.0f} Hz; "
            f"{t['repeats']} calls; cold {ms(t['cold_median_s'])})")


def speedup(r: dict, slow: str, fast: str) -> tuple[float, str]:
    """The warm median ratio r[slow] / r[fast], and a cell with the cold ratio beside it."""
    warm = r[slow]["median_s"] / r[fast]["median_s"]
    cold = r[slow]["cold_median_s"] / r[fast]["cold_median_s"]
    return warm, f"{warm:.1f}x (cold {cold:.1f}x)"


def build_rows(r: dict, e: dict, cold: dict) -> list[tuple[str, str, str, str]]:
    """(measurement, figure, target, verdict) rows of the table."""
    n = r["n"]
    k = r["refine_k"]
    dense_ratio, dense_cell = speedup(r, "dense_plan", "sparse_plan")
    raw_ratio, raw_cell = speedup(r, "solve", "params_only")
    refined_ratio, refined_cell = speedup(r, "solve", "refined")
    jacobian_cost, jacobian_cell = speedup(r, "jacobians", "run_bucket")
    rows = [
        (f"1. set P, {n} goals, params + {NUM_SAMPLES} states, `run_bucket` ({r['bucket']} bucket)",
         timing_cell(r["run_bucket"]), f">= {TARGET_HZ:,.0f} Hz",
         verdict(r["run_bucket"]["hz"] >= TARGET_HZ)),
        ("   same through `Planner.generate`", timing_cell(r["generate"]) + "; Python overhead "
         f"(median difference) {ms(r['generate']['median_s'] - r['run_bucket']['median_s'])}",
         "", ""),
        ("   params only (num_samples=0), `run_bucket`", timing_cell(r["params_only"]), "", ""),
        (f"   network alone (`predict_params` on the planner's {r['kernels']} weights, jitted "
         "here)", timing_cell(r["network_only"]), "", ""),
        (f"   {NUM_SAMPLES}-state sampling alone (the planner's {r['kernels']} sampler, jitted "
         "here)", timing_cell(r["states_only"]), "", ""),
        ("   the same call with kernels=\"jax\" (the pure-JAX functions)",
         timing_cell(r["jax_run_bucket"]) + f"; the {r['kernels']} call is "
         f"{r['jax_run_bucket']['median_s'] / r['run_bucket']['median_s']:.1f}x faster", "", ""),
        ("   vs the paper (230 Hz, RTX 2070 Super)",
         f"{r['run_bucket']['hz'] / PAPER_HZ:.2f}x the paper's rate", "", ""),
        (f"2. dense network (all regions) + {NUM_SAMPLES} states, jitted here",
         timing_cell(r["dense_plan"]), "", ""),
        (f"   sparse network + {NUM_SAMPLES} states, same composition",
         timing_cell(r["sparse_plan"]), "", ""),
        ("   speed ratio sparse / dense (full planner function)", dense_cell,
         f">= {TARGET_DENSE_RATIO:.0f}x", verdict(dense_ratio >= TARGET_DENSE_RATIO)),
        ("   network alone: dense / sparse",
         f"{r['dense_network']['median_s'] / r['network_only']['median_s']:.1f}x "
         f"(dense {ms(r['dense_network']['median_s'])}); max abs(dense - sparse) of the params "
         f"{r['dense_sparse_diff']:.1e}", "", ""),
        ("3. `trajgen.solve`, cold, float64", timing_cell(r["solve"])
         + f"; converged {100 * r['solve_converged']:.1f} %, mean iterations "
         f"{r['solve_iterations']:.1f}, max residual "
         f"{r['solve_residual_max']:.1e}, max true endpoint error {r['solve_error_max']:.1e}",
         "", ""),
        ("   raw network (params only) vs solve",
         f"{raw_cell}; network endpoint error mean {r['raw_error_mean']:.1e}, max "
         f"{r['raw_error_max']:.1e}", f">= {TARGET_RAW_VS_SOLVE:.0f}x",
         verdict(raw_ratio >= TARGET_RAW_VS_SOLVE)),
        ("   network alone vs solve", speedup(r, "solve", "network_only")[1], "", ""),
        (f"   raw network + {NUM_SAMPLES} states vs solve (params only)",
         speedup(r, "solve", "run_bucket")[1], "", ""),
        (f"   network + refine_steps={r['refine_timed_k']} (params only)"
         + ("" if k else f", no k <= {MAX_REFINE_TRY} reached {REFINE_TARGET:g}"),
         timing_cell(r["refined"]) + f"; max endpoint error "
         f"{r['refine'][r['refine_timed_k']]['error_max']:.1e}",
         f"all errors <= {REFINE_TARGET:g}", verdict(k is not None)),
        ("   network + refinement vs solve", refined_cell, f">= {TARGET_REFINED_VS_SOLVE:.0f}x",
         verdict(k is not None and refined_ratio >= TARGET_REFINED_VS_SOLVE)),
        (f"   network + refinement + {NUM_SAMPLES} states", timing_cell(r["refined_states"]),
         "", ""),
        (f"4. jacobians=True, {NUM_SAMPLES} states", timing_cell(r["jacobians"]), "", ""),
        ("   jacobians=True with kernels=\"jax\"", timing_cell(r["jax_jacobians"]), "", ""),
        ("   cost relative to the plain call", jacobian_cell, f"<= {TARGET_JACOBIAN_COST:.0f}x",
         verdict(jacobian_cost <= TARGET_JACOBIAN_COST)),
    ]
    b, s = e["batched"], e["single"]
    event_loop = e["event_loop"]
    for key, label in (("batched", f"max_batch_rows={ENGINE_MAX_BATCH_ROWS}, {event_loop} loop"),
                       ("single", "max_batch_rows=1"),
                       ("batched colocated", f"max_batch_rows={ENGINE_MAX_BATCH_ROWS}, "
                                            "colocate_threads=True"),
                       ("single colocated", "max_batch_rows=1, colocate_threads=True"),
                       ("batched inline", f"max_batch_rows={ENGINE_MAX_BATCH_ROWS}, "
                                         f"inline_max_rows={INLINE_MAX_ROWS}"),
                       ("single inline", f"max_batch_rows=1, inline_max_rows={INLINE_MAX_ROWS}"),
                       ("batched asyncio", f"max_batch_rows={ENGINE_MAX_BATCH_ROWS}, asyncio's "
                                           "own event loop"),
                       ("single asyncio", "max_batch_rows=1, asyncio's own event loop")):
        x = e[key]
        rows.append((f"5. Engine, {CALLERS} callers x 1-goal requests, {label}"
                     if key == "batched" else f"   Engine, same load, {label}",
                     f"{x['goals_per_s']:,.0f} goals/s; p50 {x['p50_ms']:.2f} ms, p99 "
                     f"{x['p99_ms']:.2f} ms; {x['requests']:,} requests, {x['errors']} errors; "
                     f"{x['batches']:,} batches, mean {x['mean_batch_rows']:.1f} rows and "
                     f"{x['batch_ms']:.2f} ms device time each; device busy "
                     f"{100 * x['device_busy']:.0f} % of the wall time", "", ""))
    lone, lone_c, lone_a = e["lone"], e["lone colocated"], e["lone asyncio"]
    lone_i = e["lone inline"]
    rows.append(("   Engine, one caller x 1-goal requests (latency at light load), "
                 f"max_batch_rows={ENGINE_MAX_BATCH_ROWS}",
                 f"p50 {lone['p50_ms']:.3f} ms, p99 {lone['p99_ms']:.3f} ms; colocate_threads=True: "
                 f"p50 {lone_c['p50_ms']:.3f} ms, p99 {lone_c['p99_ms']:.3f} ms; "
                 f"inline_max_rows={INLINE_MAX_ROWS}: p50 {lone_i['p50_ms']:.3f} ms, p99 "
                 f"{lone_i['p99_ms']:.3f} ms; asyncio's loop: "
                 f"p50 {lone_a['p50_ms']:.3f} ms, p99 {lone_a['p99_ms']:.3f} ms; "
                 f"{lone['requests']:,} requests each", "", ""))
    rows.append(("   one 1-goal call alone (`run_bucket`, 1-row bucket, outside the engine)",
                 timing_cell(r["one_goal"]), "", ""))
    ratios = e["round_ratios"]
    rows.append(("   throughput ratio batched / max_batch_rows=1 (as served by default)",
                 f"{b['goals_per_s'] / s['goals_per_s']:.1f}x (rounds {min(ratios):.1f}x to "
                 f"{max(ratios):.1f}x)", f">= {TARGET_BATCHING:.0f}x",
                 verdict(b["goals_per_s"] / s["goals_per_s"] >= TARGET_BATCHING)))
    def setup_rows(suffix: str, name: str, versus: str, default_first: bool = False) -> list:
        """A setup's batching ratio, and its rates over the default's (or, default_first, the
        default's over its)."""
        bx, sx, rounds = e["batched" + suffix], e["single" + suffix], e["round_ratios" + suffix]
        (bn, sn), (bd, sd) = ((b, s), (bx, sx)) if default_first else ((bx, sx), (b, s))
        return [(f"   the same ratio, {name}",
                 f"{bx['goals_per_s'] / sx['goals_per_s']:.1f}x (rounds {min(rounds):.1f}x to "
                 f"{max(rounds):.1f}x)", "", ""),
                (f"   {versus}", f"batched {bn['goals_per_s'] / bd['goals_per_s']:.2f}x, "
                 f"max_batch_rows=1 {sn['goals_per_s'] / sd['goals_per_s']:.2f}x", "", "")]

    rows += setup_rows(" colocated", "colocated", "colocated / default placement")
    rows += setup_rows(" inline", "inline", "inline / default")
    rows += setup_rows(" asyncio", "asyncio's own event loop",
                       f"{event_loop} / asyncio's own event loop", default_first=True)
    rows += [
        ("6. cold start (fresh process): `Planner.load()` + warm-up of every bucket "
         f"{tuple(cold['buckets'])}",
         f"{cold['ready_s']:.2f} s (load {cold['load_s']:.2f} s, warm-up {cold['warmup_s']:.2f} s; "
         f"`import` before it {cold['import_s']:.2f} s; {cold['compiles']} compiles, "
         f"{cold['recompiles']} after)", "", ""),
        ("   peak RSS of that process",
         f"{cold['rss_ready_mib']:.0f} MiB ready, {cold['rss_serving_mib']:.0f} MiB after 20 "
         "set-P calls", "", ""),
        ("   peak RSS of this benchmark",
         f"{r['rss_sparse_mib']:.0f} MiB before the dense runs, {r['rss_all_mib']:.0f} MiB after",
         "", ""),
    ]
    return rows


def reading(r: dict, e: dict) -> str:
    """Where the time goes, in words, from the figures of this run."""
    call, net, states = (r[k]["median_s"] for k in ("run_bucket", "network_only", "states_only"))
    b = e["batched"]
    lines = [
        f"- Of the median {ms(call)} 500-goal call, the network alone takes {ms(net)} "
        f"({100 * net / call:.0f} %) and sampling {NUM_SAMPLES} states alone {ms(states)} "
        f"({100 * states / call:.0f} %); "
        + (f"the rest (endpoint error, flags, padding to {r['bucket']}, copies to numpy) is "
           f"about {ms(call - net - states)}. " if call > net + states else
           "the two timed alone add up to more than the call, as each pays its own dispatch "
           "and copies. ")
        + "With "
        f"num_samples=0 the call still samples 2 states for the endpoint error: "
        f"{ms(r['params_only']['median_s'])}.",
        f"- Set P is an easy set for the solver (kappa0 = 0, |theta| <= 0.3 plus noise, no goal "
        f"near the domain's edges): {100 * r['solve_converged']:.1f} % converge, in "
        f"{r['solve_iterations']:.1f} Newton iterations on average, {ms(r['solve']['median_s'])} "
        "for 500 goals. The solver benchmark above times it on wide random goals instead.",
        f"- Batched, the device is busy {100 * b['device_busy']:.0f} % of the wall time "
        f"({b['batch_ms']:.2f} ms per {b['mean_batch_rows']:.0f}-row batch)"
        + ("; the per-request Python path on the event loop (validation, queueing, forming and "
           "settling the batch, futures, metrics), not the device, bounds the batched throughput."
           if b["device_busy"] < 0.5 else "."),
        f"- With max_batch_rows=1 each 1-goal request is an execution of its own: "
        f"{e['single']['batch_ms']:.2f} ms of device time in the engine, against "
        f"{ms(r['one_goal']['median_s'])} for the same call alone (the event loop and the "
        "device thread share the GIL and the 2 cores). The ratio is the cost of such an "
        "execution over the batched path's cost per request: the cheaper a one-row execution, "
        "the less batching gains.",
        f"- With the loop and device threads on one CPU (colocate_threads=True) a 1-goal "
        f"execution takes {e['single colocated']['batch_ms']:.2f} ms in the engine: most of the "
        "difference is the handoff between CPUs (an idle CPU woken for each request runs cold). "
        "Both engines gain from colocation, the unbatched one most, so its batching ratio is "
        "lower.",
        f"- With inline_max_rows={INLINE_MAX_ROWS} a batch of up to that many rows runs on the "
        "event loop when the device thread holds none, so no handoff between threads is left: "
        f"{e['batched inline']['goals_per_s'] / b['goals_per_s']:.2f}x the default's batched "
        f"rate and {e['single inline']['goals_per_s'] / e['single']['goals_per_s']:.2f}x its "
        "max_batch_rows=1 rate, and its batching ratio is lower still. (Served, it did not pay: "
        "docs/service.md.)",
        f"- On {e['event_loop']} against asyncio's own loop the batched path ran "
        f"{b['goals_per_s'] / e['batched asyncio']['goals_per_s']:.2f}x and the max_batch_rows=1 "
        f"path {e['single']['goals_per_s'] / e['single asyncio']['goals_per_s']:.2f}x as fast. "
        "Both paths do the same work per request on the event loop (validation, queueing, a "
        "future, a task woken); the unbatched one adds an execution and two handoffs between "
        "threads per request. Making the shared work cheaper raises both rates, and the ratio "
        "only as far as the batched path gains more.",
    ]
    return "\n".join(lines)


def format_table(rows: list[tuple[str, str, str, str]]) -> str:
    lines = ["| measurement | figure | target | result |", "|---|---|---|---|"]
    lines += [f"| {m} | {f} | {t} | {v} |" for m, f, t, v in rows]
    return "\n".join(lines)


def main(argv: list[str] | None = None) -> int:
    ap = argparse.ArgumentParser(description=__doc__.splitlines()[0])
    ap.add_argument("--quick", action="store_true", help="fewer repeats (a fast check run)")
    ap.add_argument("--no-doc", action="store_true", help="do not update docs/benchmarks.md")
    args = ap.parse_args(argv)
    reps = QUICK if args.quick else FULL

    revision = source_revision()  # before the runs: the code that is imported and timed
    load = os.getloadavg()[0]
    t_start = time.perf_counter()
    from trajgen.engine.planner import Planner, set_cpu_async_dispatch

    set_cpu_async_dispatch()  # as `trajgen serve` runs (before JAX starts its backend)
    print("cold start in a subprocess ...", flush=True)
    cold = measure_cold_start()
    pool = noisy_set_p(reps["pool"])
    planner = Planner.load()
    print("in-process measurements ...", flush=True)
    r = measure_in_process(planner, pool, reps)
    print("engine ...", flush=True)
    e = measure_engine(planner, pool, reps)
    load_end = os.getloadavg()[0]
    elapsed = time.perf_counter() - t_start

    info = machine()
    info["source"] = revision
    table = format_table(build_rows(r, e, cold))
    print()
    print(table)
    print()
    print(reading(r, e))
    misses = [row[0].strip() for row in build_rows(r, e, cold) if row[3] == "MISS"]
    print(f"\n{len(misses)} MISS" + (": " + "; ".join(misses) if misses else ""))

    date = _dt.datetime.now(_dt.timezone.utc).strftime("%Y-%m-%d %H:%M UTC")
    import jax

    jax_async = jax.config.read("jax_cpu_enable_async_dispatch")
    busy = load > (info["cpu_count"] or 1) or load_end > (info["cpu_count"] or 1)
    section = f"""{SECTION}

The paper's speed benchmark redone on this machine, with the comparisons it left out: the dense
network it evaluates against the sparse one `trajgen` serves, the network against the exact
solver (raw, and refined until every endpoint error is <= {REFINE_TARGET:g}), the Jacobians'
cost, micro-batching in the engine, and start-up. Written by `bench/bench_planner.py` (its
docstring gives the method).

- Command: `{command_line()}`
- Date: {date}; the whole run took {elapsed:.0f} s
- Source: {info['source']}
- Machine: {info['platform']}, Python {info['python']}, os.cpu_count() = {info['cpu_count']},
  CPU "{info['cpu_model']}"; 1-minute load average {load:.1f} when the run started and
  {load_end:.1f} when it ended (the machine is shared with other work{
      "; the load was above the core count, so treat the figures as +-30 %" if busy else
      "; with a load above the core count, treat figures as +-30 %"})
- jax {info['jax']} (backend: {info['jax_backend']}), numpy {info['numpy']},
  OPENBLAS_NUM_THREADS {info['openblas']}
- Goals: set P (x linspace(2, 6, 10), y linspace(-4, 4, 10), theta linspace(-0.3, 0.3, 5),
  kappa0 = kappa_f = 0; 500 goals), a fresh noisy copy per call (N(0, {NOISE_XY_M}) m on x and y,
  N(0, {NOISE_THETA_RAD}) rad on theta, seed {SEED}, drawn ahead of time, rounded to float32; the
  solver gets the same float32 values in float64), {len(pool)} copies cycled.
- Timing: `time.perf_counter` around each call, which returns numpy arrays (so it waits for the
  result); one untimed warm-up call of each first (compilation). The calls of sections 1-4 are
  timed interleaved: {reps['fast']} rounds, each running every fast call {r['burst']} times in a
  row on that round's noisy copy (the solver, the Jacobians and the dense form in every few
  rounds), so all of them see the same load. The first call of each such burst is "cold": it
  follows other work, which took the caches and may have left JAX's pool threads spinning (the
  figure in brackets, "cold"); the others are "warm", a call following itself, as the batches
  of one variant follow each other in a loaded server. Figures and verdicts are the median warm
  call ("Hz" = calls per second = 1 / median; each call plans all 500 goals; the best call is in
  brackets); ratios are of medians, the cold medians' ratio beside them.
- JAX's asynchronous CPU dispatch is {"on" if jax_async else "off"} in this process and the cold-start one
  (`set_cpu_async_dispatch()`, as `trajgen serve` runs by default): a call runs on the calling
  thread.
- Kernels: the planner runs {KERNELS_NATIVE if planner.native else "the pure-JAX functions"};
  `kernels="jax"` rows run the same planner on the pure-JAX functions (`irbfn.apply_sparse`,
  `spiral.sample_states`), interleaved with the rest.
- Dense vs sparse: both the same composition jitted in the benchmark (network -> params ->
  {NUM_SAMPLES} states); dense evaluates all {planner.config.num_regions} regions for every input,
  sparse the {planner.config.num_neighbours} nearest.
- Solver comparison: `trajgen.solve` is float64 with tolerance 1e-6 on its own quadrature, cold
  from its initial guess (plus its fallback starts when needed). Endpoint errors are max over x, y
  (m) and theta (rad), measured independently with a 256-node Gauss-Legendre quadrature in
  float64 on the params each method returns. Refinement: the smallest refine_steps in
  1..{MAX_REFINE_TRY} whose errors are all <= {REFINE_TARGET:g} on the first
  {max(reps['solve'], 10)} noisy copies (refine_steps=k: {', '.join(
      f"{kk}: max {v['error_max']:.1e}" for kk, v in r['refine'].items())}).
- Engine: {CALLERS} asyncio tasks, each sending sequential 1-goal requests
  (Variant(num_samples={NUM_SAMPLES})), all at once, after an untimed round of 2 each. The
  engines take turns: {reps['engine_rounds']} rounds, each with four setups in turn: as
  `trajgen serve` runs by default ({e['event_loop']} event loop, threads placed by the OS), with
  colocate_threads=True (the loop and device threads pinned to one CPU), with
  inline_max_rows={INLINE_MAX_ROWS} (batches of up to that many rows run on the event loop when
  the device is idle), and on asyncio's own event loop; each setup's engines are started on a new loop of its kind for its turn;
  {reps['requests']} requests per caller batched, then {reps['single_requests']} per caller with
  max_batch_rows=1, then one caller alone sending {reps['lone_requests']} (the latency of a
  lightly loaded engine); goals/s is the median round's (over the round's wall time); latency
  per request as the caller sees it, over all rounds.
  BatcherConfig(max_batch_rows={ENGINE_MAX_BATCH_ROWS} or 1, max_delay_s={ENGINE_MAX_DELAY_S}),
  timeout {ENGINE_TIMEOUT_S:g} s; buckets {planner.buckets}.
- Cold start: a fresh `python -c` process; `Planner.load()` through `warmup([Variant()])` (every
  bucket compiled), RSS from `resource.getrusage` (ru_maxrss).

{table}

{reading(r, e)}
"""
    if not args.no_doc:
        bench_solver.write_section(section)
        print(f"\nwrote the section to {DOC.relative_to(ROOT)}")
    return 0


if __name__ == "__main__":
    raise SystemExit(main())
