"""Benchmark: the native kernels of this checkout against those of an earlier revision.

This is a benchmark, not a test. It copies the `trajgen` package twice into a scratch folder, as
it stands and as `--against REV` had it (`git archive`: the kernels with their bindings and the
planner that calls them), builds each copy's `service/trajgen/native/kernels.cc` beside it with
setup.py's compiler flags, and times
`Planner.run_bucket` on set P (500 noisy goals, the 512 bucket; params only, params + 100 states,
and with Jacobians), and the same calls on the first 100 goals of each set (a part-filled bucket,
padded with copies of the last goal; the table names each build's), in child processes that take
turns, PAIRS pairs in alternating order, so both builds see the same machine. Each child runs the
six calls round-robin in blocks; a build's figure is the median over its children of their median
call. The children also return the params of one goal set, so the table says how far the two
builds' results differ.

With `--isa x86-64-v3` both builds leave out their AVX-512 clones (the `TRAJGEN_CLONES` list
without x86-64-v4), which times the AVX2 code on a machine that has AVX-512.
Run `python bench/bench_kernels.py --against REV` (full), `--quick` and `--no-doc`.
"""

from __future__ import annotations

import argparse
import ast
import datetime as _dt
import importlib.machinery
import importlib.util
import os
import platform
import shlex
import shutil
import subprocess
import sys
import sysconfig
import tempfile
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

# The section's heading, per --isa (each has its own section).
SECTIONS = {"native": "## Native kernels: this checkout vs an earlier revision",
            "x86-64-v3": "## Native kernels, AVX2 code: this checkout vs an earlier revision"}
KERNELS = "service/trajgen/native/kernels.cc"
ISAS = ("native", "x86-64-v3")
FULL = {"pairs": 6, "blocks": 8, "calls": {"params": 200, "states": 100, "jacobians": 20}}
QUICK = {"pairs": 1, "blocks": 2, "calls": {"params": 20, "states": 10, "jacobians": 3}}
PART = 100  # goals of the part-filled bucket's calls

CHILD = r"""
import json, sys, time
sys.path.insert(0, {bench!r})
import numpy as np
from trajgen.engine.planner import Planner, Variant, set_cpu_async_dispatch
set_cpu_async_dispatch()  # as `trajgen serve` runs
import trajgen.native
import bench_planner as bp
assert str(trajgen.native.library_path()) == {library!r}, trajgen.native.library_path()
planner = Planner.load()
assert planner.native, trajgen.native.unavailable_reason()
pool = bp.noisy_set_p(50)
variants = {{"params": Variant(num_samples=0), "states": Variant(num_samples=100),
             "jacobians": Variant(num_samples=100, jacobians=True)}}
calls = {{f"{{name}}{{suffix}}": (variant, rows, {calls}[name]) for suffix, rows in (("", 500),
         ("@part", {part})) for name, variant in variants.items()}}
buckets = {{name: planner.run_bucket(pool[0][:rows], variant)[1]  # compiles, and the bucket
           for name, (variant, rows, _) in calls.items()}}
times = {{name: [] for name in calls}}
for block in range({blocks}):
    for name, (variant, rows, count) in calls.items():
        for i in range(count):
            goals = pool[(block + i) % len(pool)][:rows]
            t0 = time.perf_counter()
            planner.run_bucket(goals, variant)
            times[name].append(time.perf_counter() - t0)
params = planner.run_bucket(pool[0], variants["params"])[0]["params"]
print(json.dumps({{"median_ms": {{k: 1e3 * float(np.median(v)) for k, v in times.items()}},
                  "buckets": buckets, "params": params.tolist()}}))
"""


def setup_flags() -> list[str]:
    """setup.py's `_FLAGS`, evaluated from its source (running setup.py would build)."""
    tree = ast.parse((ROOT / "setup.py").read_text())
    for node in tree.body:
        if isinstance(node, ast.Assign) and any(getattr(t, "id", None) == "_FLAGS"
                                                for t in node.targets):
            return eval(compile(ast.Expression(node.value), "setup.py", "eval"),
                        {"platform": platform})
    raise SystemExit("setup.py has no _FLAGS assignment")


def copy_package(revision: str | None, into: Path) -> Path:
    """The trajgen package as it stands (None) or at a git revision, copied to `into`/trajgen
    without built libraries; returns the copy."""
    package = into / "trajgen"
    if revision is None:
        shutil.copytree(ROOT / "service" / "trajgen", package,
                        ignore=shutil.ignore_patterns("__pycache__", "_kernels*"))
        return package
    archive = subprocess.run(["git", "archive", revision, "service/trajgen"], cwd=ROOT,
                             capture_output=True)
    if archive.returncode != 0:
        raise SystemExit(f"git archive {revision} failed: {archive.stderr.decode().strip()}")
    subprocess.run(["tar", "-x", "-C", str(into)], input=archive.stdout, check=True)
    (into / "service" / "trajgen").rename(package)
    return package


def without_avx512(source: str) -> str:
    """The source with x86-64-v4 left out of its target clones."""
    clones = '"arch=x86-64-v4", '
    if clones not in source:
        raise SystemExit(f"{KERNELS} has no {clones!r} in its target clones to leave out")
    return source.replace(clones, "")


def build_package(revision: str | None, into: Path, isa: str) -> Path:
    """The trajgen package at `revision` (None: as it stands) under `into`, with its kernels
    built (for isa x86-64-v3 without their AVX-512 clones); returns the library's path."""
    package = copy_package(revision, into)
    source = (package / "native" / "kernels.cc").read_text()
    (into / "kernels.cc").write_text(without_avx512(source) if isa == "x86-64-v3" else source)
    spec = importlib.util.find_spec("jaxlib")
    include = Path(spec.origin).parent / "include"
    library = package / "native" / f"_kernels{importlib.machinery.EXTENSION_SUFFIXES[0]}"
    compiler = shlex.split(sysconfig.get_config_var("CXX") or "c++")
    command = [*compiler, *shlex.split(sysconfig.get_config_var("CFLAGS") or ""), "-fPIC",
               "-shared", *setup_flags(), f"-I{include}", str(into / "kernels.cc"), "-o",
               str(library)]
    try:
        subprocess.run(command, check=True, capture_output=True, text=True)
    except subprocess.CalledProcessError as exc:
        raise SystemExit(f"building {into.name}'s kernels failed:\n{exc.stderr[-2000:]}") from exc
    return library


def run_child(folder: Path, library: Path, reps: dict) -> dict:
    env = {**os.environ, "PYTHONPATH": str(folder)}
    code = CHILD.format(bench=str(Path(__file__).resolve().parent), library=str(library),
                        blocks=reps["blocks"], calls=reps["calls"], part=PART)
    return run_json_child(code, env)


def main(argv: list[str] | None = None) -> int:
    ap = argparse.ArgumentParser(description=__doc__.splitlines()[0])
    ap.add_argument("--against", required=True, metavar="REV",
                    help="the git revision whose kernels.cc is the baseline")
    ap.add_argument("--isa", choices=ISAS, default="native",
                    help="x86-64-v3: build both without their AVX-512 clones")
    ap.add_argument("--quick", action="store_true", help="fewer repeats (a fast check run)")
    ap.add_argument("--no-doc", action="store_true", help="do not update docs/benchmarks.md")
    args = ap.parse_args(argv)
    reps = QUICK if args.quick else FULL
    base_rev = subprocess.run(["git", "rev-parse", "--short", args.against], cwd=ROOT,
                              capture_output=True, text=True).stdout.strip() or args.against

    revision = source_revision()
    load = os.getloadavg()[0]
    t_start = time.perf_counter()
    builds = {"base": args.against, "now": None}
    runs: dict[str, list[dict]] = {name: [] for name in builds}
    with tempfile.TemporaryDirectory(prefix="trajgen-kernels-") as scratch:
        libraries = {}
        for name, rev in builds.items():
            print(f"building the {name} kernels ...", flush=True)
            (Path(scratch) / name).mkdir()
            libraries[name] = build_package(rev, Path(scratch) / name, args.isa)
        for pair in range(reps["pairs"]):
            for name in (("base", "now") if pair % 2 == 0 else ("now", "base")):
                print(f"pair {pair + 1}/{reps['pairs']}: {name} ...", flush=True)
                runs[name].append(run_child(libraries[name].parents[2], libraries[name], reps))
    elapsed = time.perf_counter() - t_start
    load_end = os.getloadavg()[0]

    def median(name: str, call: str) -> float:
        return float(np.median([r["median_ms"][call] for r in runs[name]]))

    labels = {"params": "params only (num_samples=0)", "states": "params + 100 states",
              "jacobians": "params + 100 states, jacobians=True"}
    lines = [f"| `run_bucket` | {base_rev} (ms) | this checkout (ms) | speed-up |",
             "|---|---:|---:|---:|"]
    def bucket(name: str, call: str) -> int:
        return runs[name][0].get("buckets", {}).get(call, 512)  # a build before buckets were said

    for suffix, goals in (("", 500), ("@part", PART)):
        for call, label in labels.items():
            base, now = median("base", call + suffix), median("now", call + suffix)
            sizes = {bucket(name, call + suffix) for name in runs}
            where = (f"bucket {sizes.pop()}" if len(sizes) == 1 else
                     f"bucket {bucket('base', call + suffix)} / {bucket('now', call + suffix)}")
            lines.append(f"| {goals} goals ({where}), {label} | {base:.3f} | {now:.3f} | "
                         f"{base / now:.2f}x |")
    table = "\n".join(lines)
    per_pair = [b["median_ms"]["params"] / n["median_ms"]["params"]
                for b, n in zip(runs["base"], runs["now"])]
    params = {name: np.array(runs[name][0]["params"]) for name in runs}
    scale = float(np.abs(params["base"]).max())
    differ = float(np.abs(params["now"] - params["base"]).max())
    print()
    print(table)

    info = machine()
    date = _dt.datetime.now(_dt.timezone.utc).strftime("%Y-%m-%d %H:%M UTC")
    isa = ("the instruction set the CPU offers (target clones chosen at load)"
           if args.isa == "native" else "x86-64-v3 (AVX2): both builds without their AVX-512 clones")
    section = f"""{SECTIONS[args.isa]}

The planner's calls on set P, and on its first {PART} goals (a part-filled bucket), with
the `trajgen` package of this checkout against the package
at {base_rev}, each with its native kernels (`{KERNELS}`) built by the same flags;
the model and JAX are the same in both. Written by `bench/bench_kernels.py` (its docstring
gives the method).

- Command: `{command_line()}`
- Date: {date}; the whole run took {elapsed:.0f} s
- Source: {revision}
{machine_bullet(info, load, load_end)}
- Kernels: {isa}; flags: setup.py's `{' '.join(setup_flags())}`
- Method: {2 * reps['pairs']} child processes that took turns ({reps['pairs']} pairs, the order
  alternating), each running the six calls round-robin, {reps['blocks']} blocks of
  {reps['calls']['params']}, {reps['calls']['states']} and {reps['calls']['jacobians']} calls
  (at 500 goals, then at {PART});
  each figure is the median over a build's children of their median call.
- Params only, {base_rev} / this checkout, pair by pair: {', '.join(f'{g:.2f}' for g in per_pair)}
- The two builds' params of one goal set differ by at most {differ:.1e} (largest
  |param| {scale:.1f}).

{table}
"""
    if not args.no_doc:
        bench_solver.write_section(section)
        print(f"\nwrote the section to {DOC.relative_to(ROOT)}")
    return 0


if __name__ == "__main__":
    raise SystemExit(main())
