"""Benchmark for an accelerator: the engine issue's GPU check and a short training check.

This is a benchmark, not a test, written for the device machine (`bench/gpu.sh` runs it there in
one command; docs/benchmarks.md, "GPU", says how). Everything runs in one process on JAX's default
device, which on a GPU machine is the GPU (the native kernels are CPU kernels: the planner runs its
pure-JAX functions there). On a CPU it measures the CPU and says so: that is how the script is
checked where no accelerator is lent, and its figures are then no GPU figures.

Measured, in this order:
  1. Start-up: `Planner.load()` and the warm-up of every bucket for the plain variant (params +
     100 states), with the compile count.
  2. The paper's benchmark: set P (500 goals, fresh noise per call, `engine.benchmark`), params +
     100 states through `Planner.run_bucket` (the 512 bucket), as calls per second ("Hz"; the
     target on a GPU is >= 10,000 Hz, the paper's RTX 2070 Super gave 230 Hz); the same with
     params only and with jacobians=True; and 4,000 goals (set P 8 times, the 4096 bucket) in
     goals per second.
  3. Device memory (`Device.memory_stats()`, where the backend reports it): in use after the
     model loaded, and the peak over everything above (the target: below the paper's 273.58 MiB).
  4. Training: a tiny LUT solved exactly (`offline.lut`, 4,563 goals, `train.SMOKE_GRID_SPECS`),
     then `offline.train` with a tiny model (`train.SMOKE_MODEL`; least squares, then Adam
     epochs), its time and its errors.

Run `python bench/bench_gpu.py --out DIR` (full) or `--quick` (fewer calls). Writes DIR/gpu.json
(every figure) and DIR/gpu.md (the table, also printed).
"""

from __future__ import annotations

import argparse
import datetime as _dt
import json
import platform
import sys
import tempfile
import time
from pathlib import Path

import numpy as np

SECTION = "## GPU: the paper's benchmark on an accelerator"
TARGET_HZ = 10_000
PAPER_HZ = 230
PAPER_MEMORY_MIB = 273.58
NUM_SAMPLES = 100
# Set P this many times over: the 4096 bucket, the throughput of a large batch.
LARGE_BATCH_COPIES = 8
FULL = {"repeats": 200, "jacobian_repeats": 50, "epochs": 5}
QUICK = {"repeats": 20, "jacobian_repeats": 5, "epochs": 1}

def _mib(value: int | None) -> float | None:
    return None if value is None else value / 2**20


def device_memory(device) -> dict[str, float | None]:
    """bytes in use and their peak so far (MiB) on device, or None where it reports none (CPU)."""
    stats = device.memory_stats() or {}
    return {"in_use_mib": _mib(stats.get("bytes_in_use")),
            "peak_mib": _mib(stats.get("peak_bytes_in_use"))}


def measure_planner(reps: dict) -> dict:
    """Sections 1-3: start-up, the set P calls, device memory."""
    import jax

    from trajgen.engine.benchmark import planner_throughput
    from trajgen.engine.planner import Planner, Variant
    from trajgen.offline.evaluate import set_p

    device = jax.devices()[0]
    r: dict = {"device": str(device), "platform": device.platform,
               "device_kind": getattr(device, "device_kind", ""), "jax": jax.__version__}
    t0 = time.perf_counter()
    planner = Planner.load()
    r["load_s"] = time.perf_counter() - t0
    r["memory_loaded"] = device_memory(device)
    plain = Variant(num_samples=NUM_SAMPLES)
    t0 = time.perf_counter()
    planner.warmup([plain])
    r["warmup_s"] = time.perf_counter() - t0
    r["compiles"] = planner.compiles
    r["native"] = planner.native
    goals = set_p()
    runs = {"plain": (goals, plain, reps["repeats"]),
            "params_only": (goals, Variant(num_samples=0), reps["repeats"]),
            "jacobians": (goals, Variant(num_samples=NUM_SAMPLES, jacobians=True),
                          reps["jacobian_repeats"]),
            "large_batch": (np.tile(goals, (LARGE_BATCH_COPIES, 1)), plain, reps["repeats"])}
    for name, (batch, variant, repeats) in runs.items():
        r[name] = planner_throughput(planner, batch, variant, repeats=repeats)
    r["memory_peak"] = device_memory(device)
    return r


def measure_training(reps: dict) -> dict:
    """Section 4: a tiny LUT solved exactly, then trained on."""
    import jax

    from trajgen.offline import lut, train
    from trajgen.offline.grid import grid_from_specs

    grid = grid_from_specs(train.SMOKE_GRID_SPECS)
    with tempfile.TemporaryDirectory() as tmp:
        path = Path(tmp) / "tiny.npz"
        t0 = time.perf_counter()
        lut.build_lut(grid, path, chunk_size=4096, workers=1, progress=False)
        lut_s = time.perf_counter() - t0
        config = train.TrainConfig(model=train.SMOKE_MODEL, epochs=reps["epochs"],
                                   batch_size=200, micro_batch=100)
        result = train.train(path, None, config, workdir=Path(tmp) / "work", progress=False)
    last = result.log[-1]
    return {"backend": jax.default_backend(), "lut_goals": grid.size, "lut_s": lut_s,
            "train_s": result.seconds, "epochs": reps["epochs"],
            "stages": [row["stage"] for row in result.log],
            "final_train_mse": last.get("train_mse"), "final_val_mse": last.get("val_mse")}


def _ms(entry: dict) -> str:
    return (f"{entry['median_ms']:.3f} ms ({entry['hz']:,.0f} Hz; best {entry['best_ms']:.3f} ms, "
            f"p90 {entry['p90_ms']:.3f} ms; {entry['repeats']} calls)")


def _fmt_mib(value: float | None) -> str:
    return "not reported" if value is None else f"{value:.1f} MiB"


def table(r: dict, t: dict) -> list[str]:
    on_gpu = r["platform"] == "gpu"
    hz = r["plain"]["hz"]
    peak = r["memory_peak"]["peak_mib"]
    verdict = (lambda ok: ("PASS" if ok else "MISS")) if on_gpu else (lambda ok: "(not a GPU)")
    rows = [
        ("start-up: `Planner.load()` + warm-up of every bucket (params + 100 states)",
         f"{r['load_s'] + r['warmup_s']:.2f} s (load {r['load_s']:.2f} s, warm-up "
         f"{r['warmup_s']:.2f} s, {r['compiles']} compiles; the variants below compile in their "
         f"untimed first call)", "", ""),
        ("set P, 500 goals, params + 100 states, `run_bucket` (512 bucket)", _ms(r["plain"]),
         f">= {TARGET_HZ:,} Hz", verdict(hz >= TARGET_HZ)),
        ("   vs the paper (230 Hz, RTX 2070 Super)", f"{hz / PAPER_HZ:,.1f}x the paper's rate", "",
         ""),
        ("   params only (num_samples=0)", _ms(r["params_only"]), "", ""),
        ("   jacobians=True, 100 states", f"{_ms(r['jacobians'])}; "
         f"{r['jacobians']['median_ms'] / r['plain']['median_ms']:.1f}x the plain call", "", ""),
        (f"   {r['large_batch']['goals']:,} goals (set P x {LARGE_BATCH_COPIES}, "
         f"{r['large_batch']['bucket']} bucket)",
         _ms(r["large_batch"]) + f" = {r['large_batch']['goals_per_s']:,.0f} goals/s", "", ""),
        ("device memory: in use with the model loaded", _fmt_mib(r["memory_loaded"]["in_use_mib"]),
         "", ""),
        ("   peak over all of the above", _fmt_mib(peak), f"< {PAPER_MEMORY_MIB} MiB",
         verdict(peak is not None and peak < PAPER_MEMORY_MIB)),
        (f"training: tiny LUT ({t['lut_goals']:,} goals solved exactly), then "
         f"{' + '.join(dict.fromkeys(t['stages']))} ({t['epochs']} epochs), tiny model",
         f"LUT {t['lut_s']:.1f} s, training {t['train_s']:.1f} s on {t['backend']}; final train "
         f"MSE {t['final_train_mse']:.2e}, validation MSE {t['final_val_mse']:.2e}", "", ""),
    ]
    lines = ["| measure | result | target | verdict |", "|---|---|---|---|"]
    lines += [f"| {a} | {b} | {c} | {d} |" for a, b, c, d in rows]
    return lines


def main() -> int:
    ap = argparse.ArgumentParser(description=__doc__.splitlines()[0])
    ap.add_argument("--out", type=Path, required=True, help="directory for gpu.json and gpu.md")
    ap.add_argument("--quick", action="store_true", help="fewer calls (a check run)")
    args = ap.parse_args()
    reps = QUICK if args.quick else FULL
    args.out.mkdir(parents=True, exist_ok=True)
    started = _dt.datetime.now(_dt.timezone.utc)
    t0 = time.perf_counter()
    print("planner ...", flush=True)
    r = measure_planner(reps)
    print("training ...", flush=True)
    t = measure_training(reps)
    seconds = time.perf_counter() - t0
    head = [SECTION, "",
            f"- Command: `bash bench/gpu.sh` (`python bench/bench_gpu.py"
            f"{' --quick' if args.quick else ''}`)",
            f"- Date: {started:%Y-%m-%d %H:%M} UTC; the whole run took {seconds:.0f} s",
            f"- Device: {r['device']} ({r['device_kind'] or r['platform']}), jax {r['jax']}, "
            f"Python {platform.python_version()}, {platform.machine()}"]
    if r["platform"] != "gpu":
        head.append("- Not a GPU: these are the CPU's figures, from a check of the script.")
    text = "\n".join(head + [""] + table(r, t)) + "\n"
    (args.out / "gpu.md").write_text(text)
    (args.out / "gpu.json").write_text(json.dumps(
        {"started": started.isoformat(), "seconds": seconds, "planner": r, "training": t,
         "quick": args.quick}, indent=2, default=float))
    print(text)
    return 0


if __name__ == "__main__":
    sys.exit(main())
