"""bench/gpu.sh, the accelerator check, run here on the CPU: it is the one script a session with
a GPU runs there (docs/benchmarks.md, "GPU"), so it must not rot where no GPU is lent."""

from __future__ import annotations

import json
import math
import os
import subprocess
import sys
from pathlib import Path

from trajgen.limits import BUCKET_SIZES

ROOT = Path(__file__).resolve().parents[1]


def test_gpu_script_runs_and_writes_its_figures(tmp_path: Path) -> None:
    env = {**os.environ, "OUT": str(tmp_path), "PYTHON": sys.executable}
    run = subprocess.run(["bash", str(ROOT / "bench" / "gpu.sh"), "--quick"], env=env,
                         capture_output=True, text=True, timeout=600, cwd=tmp_path)
    assert run.returncode == 0, run.stdout[-2000:] + run.stderr[-2000:]
    figures = json.loads((tmp_path / "gpu.json").read_text())
    planner, training = figures["planner"], figures["training"]
    assert planner["platform"] == "cpu" and figures["quick"]
    assert planner["compiles"] == len(BUCKET_SIZES)  # the plain variant's, at warm-up
    assert planner["plain"]["bucket"] == 512 and planner["large_batch"]["bucket"] == 4096
    assert planner["large_batch"]["goals"] == 4000
    for name in ("plain", "params_only", "jacobians", "large_batch"):
        assert 0 < planner[name]["best_ms"] <= planner[name]["median_ms"]
    peak = planner["memory_peak"]["peak_mib"]  # None where the backend reports none (the CPU)
    assert peak is None or peak >= (planner["memory_loaded"]["in_use_mib"] or 0) > 0
    assert training["lut_goals"] == 13 * 13 * 9 * 3 and training["stages"][-1] == "adam"
    assert math.isfinite(training["final_val_mse"]) and training["final_val_mse"] > 0
    table = (tmp_path / "gpu.md").read_text()
    assert "Not a GPU" in table and "(not a GPU)" in table and "MISS" not in table
    assert "jax" in (tmp_path / "devices.txt").read_text()
