"""How fast the planner runs here: the paper's speed benchmark, on this machine.

The in-process measurement behind `trajgen bench`, for a deployed machine (a GPU node, a robot's
computer) without the repository's `bench/` scripts. One jitted call per timing, on goals (the
CLI passes the paper's set P) with fresh noise per call (N(0, 0.05) m on x and y, N(0, 0.01) rad
on theta, drawn ahead of time), after one untimed call that compiles the shape.
"""

from __future__ import annotations

import platform
import time
from typing import Any

import jax
import numpy as np

from trajgen.engine.planner import Planner, Variant

# The paper's evaluation noise (standard deviations) on set P.
NOISE_XY_M = 0.05
NOISE_THETA_RAD = 0.01
DEFAULT_REPEATS = 100


def noisy_copies(goals: np.ndarray, copies: int, seed: int = 0) -> np.ndarray:
    """`copies` float32 copies of goals `(n, 5)` with the paper's noise: `(copies, n, 5)`."""
    rng = np.random.default_rng(seed)
    noise = np.zeros((copies, *goals.shape))
    noise[..., 0:2] = rng.normal(0.0, NOISE_XY_M, (copies, goals.shape[0], 2))
    noise[..., 2] = rng.normal(0.0, NOISE_THETA_RAD, (copies, goals.shape[0]))
    return (goals[None] + noise).astype(np.float32)


def planner_throughput(planner: Planner, goals: np.ndarray, variant: Variant = Variant(), *,
                       repeats: int = DEFAULT_REPEATS, seed: int = 0) -> dict[str, Any]:
    """Time `Planner.run_bucket` on goals `(n, 5)` (n <= the largest bucket), fresh noise per call.

    Returns:
      dict: goals, bucket, repeats, median_ms, best_ms, p90_ms, hz (calls per second at the
      median), goals_per_s, compile_s (first call), device, machine.
    """
    if repeats < 1:
        raise ValueError(f"repeats must be >= 1, got {repeats}")
    base = np.asarray(goals, np.float64)
    batches = noisy_copies(base, repeats + 1, seed)
    t0 = time.perf_counter()
    _, bucket = planner.run_bucket(batches[0], variant)  # compiles this shape
    compile_s = time.perf_counter() - t0
    times = []
    for batch in batches[1:]:
        t0 = time.perf_counter()
        planner.run_bucket(batch, variant)  # returns numpy arrays: waits for the device
        times.append(time.perf_counter() - t0)
    ms = np.asarray(times) * 1e3
    median = float(np.median(ms))
    return {"goals": int(base.shape[0]), "bucket": int(bucket), "repeats": repeats,
            "median_ms": median, "best_ms": float(ms.min()), "p90_ms": float(np.percentile(ms, 90)),
            "hz": 1e3 / median, "goals_per_s": base.shape[0] * 1e3 / median,
            "compile_s": compile_s, "device": str(jax.devices()[0]),
            "machine": f"{platform.machine()}, {platform.processor() or platform.system()}"}
