"""Benchmark: the exact solver `trajgen.solve` against a vectorised numpy Newton, in the same run.

This is a benchmark, not a test. Both solvers get the same random goals
(x in [1, 10], y in [-6, 6], theta in [-pi/2, pi/2], kappa0 in [-1, 1], kappa_f = 0, fixed seed)
and solve for z = (kappa1, kappa2, sf) such that the cubic spiral's endpoint equals the goal pose.

The numpy baseline (`numpy_solve`, written here and independent of the project's code):
  * vectorised over all goals at once (one process, no Python loop over goals);
  * x, y and the analytic 3x3 Jacobian by composite Simpson with 64 intervals (65 nodes), all of
    them from one cos/sin evaluation per point: the moments int u^p cos(theta) du and
    int u^p sin(theta) du (p = 0..4) give the endpoint and every derivative (DESIGN.md section 1);
  * plain Newton, steps solved with batched `np.linalg.solve`, backtracking by step halving (up to
    6 halvings, accept on any decrease of |r|^2 with sf > 0); the residual and Jacobian of the
    accepted candidate are reused, so a full step costs one trig evaluation;
  * only the goals still iterating are evaluated (compacted every iteration);
  * up to 50 iterations, converged when max |residual| <= 1e-6 (measured on its own Simpson model).
The analytic Jacobian is checked against central finite differences here (an assert) before timing.

Timing: `time.perf_counter`, one untimed warm-up call of each solver on the same goals (the JAX
solver compiles its padded shapes on first use), then the best (minimum) of a few repeats.
Run `python bench/bench_solver.py` (sizes 500 and 100,000), `--quick` (500 and 10,000) or
`--sizes 500 2000`. Prints a table and replaces the section
"## Exact solver: trajgen.solve vs a vectorised numpy Newton" of docs/benchmarks.md.
"""

from __future__ import annotations

import argparse
import datetime as _dt
import os
import platform
import shlex
import sys
import time
from pathlib import Path

import numpy as np

ROOT = Path(__file__).resolve().parents[1]
DOC = ROOT / "docs" / "benchmarks.md"
SECTION = "## Exact solver: trajgen.solve vs a vectorised numpy Newton"

SEED = 20240607
TOLERANCE = 1e-6
MAX_ITERATIONS = 50
MAX_HALVINGS = 6
SIMPSON_INTERVALS = 64
# A "converged" answer whose true endpoint error exceeds this (metres / radians) is spurious.
SPURIOUS = 1e-3

# ---------------------------------------------------------------------------------------------
# numpy baseline
# ---------------------------------------------------------------------------------------------

_U = np.linspace(0.0, 1.0, SIMPSON_INTERVALS + 1)
_W = np.ones(SIMPSON_INTERVALS + 1)
_W[1:-1:2], _W[2:-1:2] = 4.0, 2.0
_W /= 3.0 * SIMPSON_INTERVALS
_UPOW_T = _U[None, :] ** np.arange(1, 5)[:, None]  # (4, nodes): u^1..u^4
_MOMENT_W = _W[:, None] * _U[:, None] ** np.arange(5)[None, :]  # (nodes, 5): w u^p, p = 0..4
# theta(u) = sf * sum_j k_j h_j(u); h1, h2 as coefficients of u^2, u^3, u^4 (DESIGN.md section 1).
_H1 = np.array([9 / 2, -15 / 2, 27 / 8])
_H2 = np.array([-9 / 4, 6.0, -27 / 8])


def _heading_coeffs(k0, k1, k2, k3):
    """(n, 4) coefficients of theta(u) / sf in u^1..u^4 (from a, b sf, c sf^2, d sf^3)."""
    return np.stack([
        k0,
        -(11 * k0 - 18 * k1 + 9 * k2 - 2 * k3) / 4,
        3 * (2 * k0 - 5 * k1 + 4 * k2 - k3) / 2,
        -9 * (k0 - 3 * k1 + 3 * k2 - k3) / 8,
    ], axis=1)


def residual_and_jacobian(goals: np.ndarray, z: np.ndarray, *, jacobian: bool = True):
    """Endpoint residual (x, y, theta) - goal and its Jacobian w.r.t. z = (k1, k2, sf).

    Args:
      goals: (n, 5); z: (n, 3).
    Returns:
      r (n, 3) and J (n, 3, 3) (None when jacobian is False).
    """
    k0, k3 = goals[:, 3], goals[:, 4]
    k1, k2, sf = z[:, 0], z[:, 1], z[:, 2]
    beta = _heading_coeffs(k0, k1, k2, k3)  # (n, 4)
    theta = (beta @ _UPOW_T) * sf[:, None]  # (n, nodes)
    cm = np.cos(theta) @ _MOMENT_W  # (n, 5): int u^p cos(theta) du
    sm = np.sin(theta) @ _MOMENT_W
    ksum = (k0 + 3 * k1 + 3 * k2 + k3) / 8
    r = np.stack([sf * cm[:, 0] - goals[:, 0], sf * sm[:, 0] - goals[:, 1],
                  sf * ksum - goals[:, 2]], axis=1)
    if not jacobian:
        return r, None
    sf2 = sf * sf
    jac = np.empty((z.shape[0], 3, 3))
    jac[:, 0, 0] = -sf2 * (sm[:, 2:] @ _H1)
    jac[:, 0, 1] = -sf2 * (sm[:, 2:] @ _H2)
    jac[:, 1, 0] = sf2 * (cm[:, 2:] @ _H1)
    jac[:, 1, 1] = sf2 * (cm[:, 2:] @ _H2)
    # d/dsf of sf * int cos(sf P(u)) du = int cos - sf int P sin, P = theta / sf.
    jac[:, 0, 2] = cm[:, 0] - sf * np.einsum("ij,ij->i", sm[:, 1:], beta)
    jac[:, 1, 2] = sm[:, 0] + sf * np.einsum("ij,ij->i", cm[:, 1:], beta)
    jac[:, 2, 0] = jac[:, 2, 1] = 3 * sf / 8
    jac[:, 2, 2] = ksum
    return r, jac


def numpy_initial_guess(goals: np.ndarray) -> np.ndarray:
    """DESIGN.md's guess: sf0 and the quadratic curvature meeting k0, kf and theta. (n, 3)."""
    x, y, theta, k0, kf = goals.T
    sf = np.hypot(x, y) * (theta**2 / 5 + 1) + 2 * np.abs(theta) / 5
    b = 6 * theta / sf**2 - (4 * k0 + 2 * kf) / sf
    c = 3 * (k0 + kf) / sf**2 - 6 * theta / sf**3
    s1, s2 = sf / 3, 2 * sf / 3
    return np.stack([k0 + b * s1 + c * s1**2, k0 + b * s2 + c * s2**2, sf], axis=1)


def _det3(a: np.ndarray) -> np.ndarray:
    return (a[:, 0, 0] * (a[:, 1, 1] * a[:, 2, 2] - a[:, 1, 2] * a[:, 2, 1])
            - a[:, 0, 1] * (a[:, 1, 0] * a[:, 2, 2] - a[:, 1, 2] * a[:, 2, 0])
            + a[:, 0, 2] * (a[:, 1, 0] * a[:, 2, 1] - a[:, 1, 1] * a[:, 2, 0]))


def numpy_solve(goals: np.ndarray, *, tolerance: float = TOLERANCE,
                max_iterations: int = MAX_ITERATIONS, max_halvings: int = MAX_HALVINGS):
    """Plain vectorised Newton with step halving from DESIGN.md's initial guess.

    Returns:
      dict with z (n, 3), residual (n,) max abs, iterations (n,), converged (n,) bool
      (max |r| <= tolerance and sf > 0).
    """
    n = goals.shape[0]
    z = numpy_initial_guess(goals)
    r, jac = residual_and_jacobian(goals, z)
    res = np.abs(r).max(axis=1)
    iterations = np.zeros(n, dtype=np.int32)
    active = np.flatnonzero((res > tolerance) & np.isfinite(res))
    ja = jac[active]
    for _ in range(max_iterations):
        if active.size == 0:
            break
        za, ra = z[active], r[active]
        det = _det3(ja)
        singular = ~(np.abs(det) > 1e-14 * np.abs(ja).max(axis=(1, 2)) ** 3)
        if singular.any():
            ja[singular] = np.eye(3)
        step = np.linalg.solve(ja, -ra[:, :, None])[:, :, 0]
        merit0 = np.einsum("ij,ij->i", ra, ra)
        accepted = np.zeros(active.size, dtype=bool)
        new_z, new_r, new_j = za.copy(), ra.copy(), ja.copy()
        todo = np.flatnonzero(~singular)
        alpha = 1.0
        for _h in range(max_halvings + 1):
            if todo.size == 0:
                break
            cand = za[todo] + alpha * step[todo]
            ok_len = cand[:, 2] > 0
            cand[~ok_len, 2] = 1.0  # keep the evaluation finite; rejected below
            rc, jc = residual_and_jacobian(goals[active[todo]], cand)
            ok = ok_len & (np.einsum("ij,ij->i", rc, rc) < merit0[todo]) & np.isfinite(rc).all(1)
            acc = todo[ok]
            new_z[acc], new_r[acc], new_j[acc] = cand[ok], rc[ok], jc[ok]
            accepted[acc] = True
            todo = todo[~ok]
            alpha *= 0.5
        z[active], r[active] = new_z, new_r
        iterations[active] += 1
        res_a = np.abs(new_r).max(axis=1)
        res[active] = res_a
        keep = accepted & (res_a > tolerance)  # stalled or singular goals stop here
        active, ja = active[keep], new_j[keep]
    converged = (res <= tolerance) & (z[:, 2] > 0)
    return {"z": z, "residual": res, "iterations": iterations, "converged": converged}


def check_jacobian(goals: np.ndarray) -> float:
    """Assert the analytic Jacobian matches central finite differences; return the max rel. error."""
    z = numpy_initial_guess(goals)
    _, jac = residual_and_jacobian(goals, z)
    worst = 0.0
    for j in range(3):
        h = 1e-6 * np.maximum(1.0, np.abs(z[:, j]))
        zp, zm = z.copy(), z.copy()
        zp[:, j] += h
        zm[:, j] -= h
        fd = (residual_and_jacobian(goals, zp, jacobian=False)[0]
              - residual_and_jacobian(goals, zm, jacobian=False)[0]) / (2 * h[:, None])
        err = np.abs(fd - jac[:, :, j]) / np.maximum(1.0, np.abs(jac).max(axis=(1, 2)))[:, None]
        worst = max(worst, float(err.max()))
    assert worst < 1e-6, f"analytic Jacobian disagrees with finite differences: {worst:.2e}"
    return worst


# ---------------------------------------------------------------------------------------------
# independent accurate endpoint (for reporting the true endpoint error of both answers)
# ---------------------------------------------------------------------------------------------

def _reference_nodes(panels: int = 16, order: int = 16):
    t, w = np.polynomial.legendre.leggauss(order)
    edges = np.linspace(0.0, 1.0, panels + 1)
    width = np.diff(edges)[:, None]
    return (edges[:-1, None] + width * (t + 1) / 2).ravel(), (width * w / 2).ravel()


_REF_U, _REF_W = _reference_nodes()


def true_endpoint_error(goals: np.ndarray, params: np.ndarray, chunk: int = 10_000) -> np.ndarray:
    """max |endpoint - goal| with a 256-node composite Gauss-Legendre quadrature (~1e-13 m)."""
    out = np.empty(goals.shape[0])
    upow = _REF_U[None, :] ** np.arange(1, 5)[:, None]
    for i in range(0, goals.shape[0], chunk):
        g, p = goals[i:i + chunk], params[i:i + chunk]
        sf = p[:, 4]
        theta = (_heading_coeffs(p[:, 0], p[:, 1], p[:, 2], p[:, 3]) @ upow) * sf[:, None]
        x = sf * (np.cos(theta) @ _REF_W)
        y = sf * (np.sin(theta) @ _REF_W)
        th = sf * (p[:, 0] + 3 * p[:, 1] + 3 * p[:, 2] + p[:, 3]) / 8
        out[i:i + chunk] = np.abs(np.stack([x, y, th], 1) - g[:, :3]).max(axis=1)
    return out


# ---------------------------------------------------------------------------------------------
# benchmark driver
# ---------------------------------------------------------------------------------------------

def make_goals(n: int, seed: int = SEED) -> np.ndarray:
    rng = np.random.default_rng(seed)
    goals = np.zeros((n, 5))
    goals[:, 0] = rng.uniform(1.0, 10.0, n)
    goals[:, 1] = rng.uniform(-6.0, 6.0, n)
    goals[:, 2] = rng.uniform(-np.pi / 2, np.pi / 2, n)
    goals[:, 3] = rng.uniform(-1.0, 1.0, n)
    return goals


def best_time(fn, repeats: int):
    times, out = [], None
    for _ in range(repeats):
        t0 = time.perf_counter()
        out = fn()
        times.append(time.perf_counter() - t0)
    return min(times), times, out


def cpu_model() -> str:
    """The CPU's model name with its family, model and widest vector extension, for example
    "AMD EPYC (family 23, model 1; AVX2)": VMs often report only the brand, and machines that
    share a name can differ by 3x (an AVX-512 core against an AVX2 one)."""
    try:
        fields: dict[str, str] = {}
        for line in Path("/proc/cpuinfo").read_text().splitlines():
            key, _, value = line.partition(":")
            fields.setdefault(key.strip(), value.strip())
            if not line.strip():  # the first processor's block is enough
                break
    except OSError:
        return platform.processor() or "unknown"
    flags = set(fields.get("flags", "").split())
    vector = next((name for flag, name in (("avx512f", "AVX-512"), ("avx2", "AVX2"),
                                            ("avx", "AVX"), ("sse2", "SSE2")) if flag in flags),
                  "no SIMD flags listed")
    return (f"{fields.get('model name', 'unknown')} (family {fields.get('cpu family', '?')}, "
            f"model {fields.get('model', '?')}; {vector})")


def run_size(n: int, repeats: int) -> dict:
    from trajgen import solve
    from trajgen.core import solver as jsolver

    goals = make_goals(n)
    four_d = jsolver.MAX_LENGTH_RATIO * np.hypot(goals[:, 0], goals[:, 1])

    solve(goals)  # warm-up: compiles every padded shape this goal set reaches
    t_jax, times_jax, res_j = best_time(lambda: solve(goals), repeats)
    numpy_solve(goals)  # warm-up (caches, page faults)
    t_np, times_np, res_n = best_time(lambda: numpy_solve(goals), repeats)

    # Untimed diagnostic: trajgen.solve from its first initial guess only (no fallback starts),
    # the same start as the numpy baseline.
    saved = jsolver.FALLBACK_STAGES, jsolver.SHORTER_FALLBACKS
    try:
        jsolver.FALLBACK_STAGES, jsolver.SHORTER_FALLBACKS = (), ()
        res_j1 = solve(goals)
    finally:
        jsolver.FALLBACK_STAGES, jsolver.SHORTER_FALLBACKS = saved

    conv_j = res_j.converged
    conv_n_raw = res_n["converged"]
    conv_n = conv_n_raw & (res_n["z"][:, 2] <= four_d)  # trajgen's definition: 0 < sf <= 4 d
    params_n = np.column_stack([goals[:, 3], res_n["z"][:, 0], res_n["z"][:, 1],
                                goals[:, 4], res_n["z"][:, 2]])
    # True endpoint error of every answer (independent accurate quadrature): an answer that is
    # "converged" on a solver's own quadrature but misses the goal by more than SPURIOUS is an
    # artefact of that quadrature (the spiral turns too fast for its nodes), not a solution.
    err_j = true_endpoint_error(goals, res_j.params)
    err_n = true_endpoint_error(goals, params_n)
    spur_j, spur_n = conv_j & (err_j > SPURIOUS), conv_n & (err_n > SPURIOUS)
    good_j, good_n = conv_j & ~spur_j, conv_n & ~spur_n
    both = good_j & good_n
    dparams = np.abs(res_j.params[both] - params_n[both]).max(axis=1) if both.any() else np.zeros(1)
    status_counts = {int(s): int(c) for s, c in zip(*np.unique(res_j.status, return_counts=True))}
    return {
        "n": n, "repeats": repeats,
        "t_jax": t_jax, "t_np": t_np, "times_jax": times_jax, "times_np": times_np,
        "conv_jax": conv_j.mean(), "conv_jax_first": res_j1.converged.mean(),
        "conv_np": conv_n.mean(), "conv_np_raw": conv_n_raw.mean(),
        "np_loops": int((conv_n_raw & ~conv_n).sum()),
        "only_jax": int((conv_j & ~conv_n).sum()), "only_np": int((conv_n & ~conv_j).sum()),
        "iters_jax": float(res_j.iterations[conv_j].mean()) if conv_j.any() else float("nan"),
        "iters_jax_first": float(res_j1.iterations[res_j1.converged].mean()),
        "iters_np": float(res_n["iterations"][conv_n].mean()) if conv_n.any() else float("nan"),
        "spur_jax": int(spur_j.sum()), "spur_np": int(spur_n.sum()),
        "miss_jax": int((conv_j & (err_j > TOLERANCE)).sum()),
        "miss_np": int((conv_n & (err_n > TOLERANCE)).sum()),
        "spur_jax_feasible": int((spur_j & res_j.feasible).sum()),
        "spur_jax_maxerr": float(err_j[spur_j].max()) if spur_j.any() else 0.0,
        "err_jax": float(err_j[good_j].max()) if good_j.any() else float("nan"),
        "err_np": float(err_n[good_n].max()) if good_n.any() else float("nan"),
        "dparams": float(dparams.max()),
        "n_diff": int((dparams > 1e-3).sum()),
        "status_jax": status_counts,
    }


def format_table(rows: list[dict]) -> str:
    head = ("| goals | trajgen.solve goals/s | numpy goals/s | ratio (JAX / numpy) "
            "| trajgen time (s) | numpy time (s) | converged trajgen | trajgen, first guess only "
            "| converged numpy |")
    lines = [head, "|" + "|".join(["---:"] * (head.count("|") - 1)) + "|"]
    for r in rows:
        lines.append(
            f"| {r['n']:,} | {r['n'] / r['t_jax']:,.0f} | {r['n'] / r['t_np']:,.0f} "
            f"| {r['t_np'] / r['t_jax']:.2f} | {r['t_jax']:.3f} | {r['t_np']:.3f} "
            f"| {100 * r['conv_jax']:.2f} % | {100 * r['conv_jax_first']:.2f} % "
            f"| {100 * r['conv_np']:.2f} % |")
    return "\n".join(lines)


def format_details(rows: list[dict]) -> str:
    head = ("| goals | mean iterations trajgen (first guess only) | mean iterations numpy "
            "| only trajgen converged | only numpy converged | numpy converged with sf > 4 d "
            f"| spurious trajgen (true error > {SPURIOUS:g}; worst; of them feasible) "
            "| spurious numpy "
            f"| converged with true error > {TOLERANCE:g}: trajgen; numpy "
            "| max true error trajgen, non-spurious | max true error numpy, non-spurious "
            "| max abs param difference (both non-spurious; > 1e-3) | trajgen status counts |")
    lines = [head, "|" + "|".join(["---:"] * (head.count("|") - 1)) + "|"]
    for r in rows:
        lines.append(
            f"| {r['n']:,} | {r['iters_jax']:.2f} ({r['iters_jax_first']:.2f}) | {r['iters_np']:.2f} "
            f"| {r['only_jax']:,} | {r['only_np']:,} | {r['np_loops']:,} "
            f"| {r['spur_jax']:,}; {r['spur_jax_maxerr']:.2g} m; {r['spur_jax_feasible']:,} "
            f"| {r['spur_np']:,} | {r['miss_jax']:,}; {r['miss_np']:,} "
            f"| {r['err_jax']:.1e} | {r['err_np']:.1e} | {r['dparams']:.1e}; {r['n_diff']:,} "
            f"| {r['status_jax']} |")
    return "\n".join(lines)


def machine() -> dict:
    import jax

    return {
        "platform": platform.platform(),
        "python": platform.python_version(),
        "cpu_count": os.cpu_count(),
        "cpu_model": cpu_model(),
        "jax": jax.__version__,
        "jax_backend": jax.default_backend(),
        "numpy": np.__version__,
        "openblas": os.environ.get("OPENBLAS_NUM_THREADS", "unset"),
    }


def source_revision() -> str:
    """The git commit of the checkout, and which files under service/ differ from it."""
    import subprocess

    try:
        head = subprocess.run(["git", "rev-parse", "--short", "HEAD"], cwd=ROOT, check=True,
                              capture_output=True, text=True).stdout.strip()
        dirty = subprocess.run(["git", "status", "--porcelain", "--", "service"], cwd=ROOT,
                               check=True, capture_output=True, text=True).stdout.split("\n")
    except (OSError, subprocess.CalledProcessError):
        return "unknown (not a git checkout)"
    dirty = [line[3:] for line in dirty if line.strip()]
    return f"commit {head}" + (f", with uncommitted changes to {', '.join(dirty)}" if dirty else "")


def write_section(text: str) -> None:
    """Replace (or append) the section of docs/benchmarks.md whose heading is text's first line."""
    heading = text.splitlines()[0].strip()
    DOC.parent.mkdir(parents=True, exist_ok=True)
    old = DOC.read_text() if DOC.exists() else "# Benchmarks\n"
    lines = old.splitlines()
    try:
        start = next(i for i, line in enumerate(lines) if line.strip() == heading)
    except StopIteration:
        new = old.rstrip("\n") + "\n\n" + text.rstrip("\n") + "\n"
    else:
        end = next((i for i in range(start + 1, len(lines)) if lines[i].startswith("## ")), len(lines))
        tail = lines[end:]
        new = "\n".join(lines[:start]) + ("\n" if start else "") + text.rstrip("\n") + "\n"
        if tail:
            new += "\n" + "\n".join(tail) + "\n"
    DOC.write_text(new)


def machine_bullet(info: dict, load: float, load_end: float) -> str:
    """The "- Machine:" line of a section: `machine()`'s platform and CPU, the 1-minute load
    average when the run started and ended, and a warning when it exceeded the core count."""
    busy = max(load, load_end) > (info["cpu_count"] or 1)
    return (f"- Machine: {info['platform']}, Python {info['python']}, os.cpu_count() = "
            f"{info['cpu_count']},\n  CPU \"{info['cpu_model']}\"; 1-minute load average "
            f"{load:.1f} when the run started and\n  {load_end:.1f} when it ended (the machine is "
            "shared with other work"
            + ("; the load was above the core count, so treat the figures as +-30 %" if busy
               else "") + ")")


def run_json_child(code: str, env: dict[str, str] | None = None) -> dict:
    """Run `python -c code` in a fresh process (env: its environment, default this one's) and
    return the JSON object its last line of output holds."""
    import json
    import subprocess

    out = subprocess.run([sys.executable, "-c", code], env=env, capture_output=True, text=True,
                         check=True, timeout=900)
    return json.loads(out.stdout.strip().splitlines()[-1])


def command_line() -> str:
    exe = Path(sys.executable)
    try:
        exe_s = str(exe.relative_to(Path.cwd()))
    except ValueError:
        exe_s = "python"
    return shlex.join([exe_s, *sys.argv])


def main(argv: list[str] | None = None) -> int:
    ap = argparse.ArgumentParser(description=__doc__.splitlines()[0])
    ap.add_argument("--quick", action="store_true", help="sizes 500 and 10,000 (a fast check run)")
    ap.add_argument("--sizes", type=int, nargs="+", help="goal counts to time (overrides --quick)")
    ap.add_argument("--repeats", type=int, default=None,
                    help="timed repeats per solver and size (default 5 below 20k goals, else 3)")
    ap.add_argument("--no-doc", action="store_true", help="do not update docs/benchmarks.md")
    args = ap.parse_args(argv)
    sizes = args.sizes or ([500, 10_000] if args.quick else [500, 100_000])

    revision = source_revision()  # before the runs: the code that is imported and timed
    load = os.getloadavg()[0] if hasattr(os, "getloadavg") else float("nan")
    jac_err = check_jacobian(make_goals(64, seed=SEED + 1))
    print(f"Jacobian check vs central differences (64 goals): max rel. error {jac_err:.1e}")

    rows = []
    for n in sizes:
        repeats = args.repeats or (5 if n < 20_000 else 3)
        row = run_size(n, repeats)
        rows.append(row)
        print(f"n={n:,}: trajgen {row['t_jax']:.3f} s, numpy {row['t_np']:.3f} s "
              f"(best of {repeats})", flush=True)

    info = machine()
    info["source"] = revision
    table, details = format_table(rows), format_details(rows)
    print()
    print(table)
    print()
    print(details)

    date = _dt.datetime.now(_dt.timezone.utc).strftime("%Y-%m-%d %H:%M UTC")
    section = f"""{SECTION}

Times `trajgen.solve` (batched damped Newton in JAX, float64, with fallback initial guesses)
against a straightforward vectorised numpy Newton written in `bench/bench_solver.py` (composite
Simpson with {SIMPSON_INTERVALS} intervals for x, y and the analytic 3x3 Jacobian, batched
`np.linalg.solve`, step halving up to {MAX_HALVINGS} times, up to {MAX_ITERATIONS} iterations,
converged at max |residual| <= {TOLERANCE:g}, DESIGN.md's initial guess only, no fallbacks), on the
same goals in the same run.

- Command: `{command_line()}`
- Date: {date}
- Source: {info['source']}
- Machine: {info['platform']}, Python {info['python']}, os.cpu_count() = {info['cpu_count']},
  CPU "{info['cpu_model']}"; 1-minute load average {load:.1f} when the run started (the machine
  is shared with other work; with a load above the core count, treat figures as +-30 %)
- jax {info['jax']} (backend: {info['jax_backend']}), numpy {info['numpy']},
  OPENBLAS_NUM_THREADS {info['openblas']}
- Goals: x in [1, 10], y in [-6, 6], theta in [-pi/2, pi/2], kappa0 in [-1, 1] uniform, kappa_f = 0,
  seed {SEED}.
- Timing: `time.perf_counter` around the whole call, one untimed warm-up call of each solver on
  the same goals first (JIT compilation of every padded shape), then the best (minimum) of the
  repeats ({', '.join(f"{r['n']:,}: {r['repeats']}" for r in rows)}). Ratio = numpy time / trajgen
  time, i.e. trajgen's speed-up (above 1: trajgen faster).
- Converged: max |endpoint residual| <= 1e-6 with 0 < sf <= 4 d for both (trajgen's own
  definition; the numpy residual is measured on its Simpson model). "first guess only" is an
  untimed run of `trajgen.solve` restricted to DESIGN.md's initial guess (the numpy baseline's
  start), to separate the fallback starts from the Newton iteration itself. Some of these goals
  have no cubic-spiral solution at all (DESIGN.md section 1: about 10 % at |kappa0| = 1).

{table}

Details. "True error" is the endpoint error of a solver's answer evaluated with an independent
256-node composite Gauss-Legendre quadrature (~1e-13 m); a "spurious" answer is converged on the
solver's own quadrature but misses the goal by more than {SPURIOUS:g} (a spiral that turns too fast
for the quadrature's nodes). The parameter difference is over goals both solvers solved
non-spuriously; a difference above 1e-3 means they found different solutions (cubic-spiral goals
can have several). "feasible" is trajgen's vehicle flag (|kappa| <= 1.349 1/m). The numpy
baseline is only as accurate as Simpson with {SIMPSON_INTERVALS} intervals (its converged answers
typically miss the true goal by 1e-6 to 1e-3 m, most for long spirals), while trajgen iterates to
1e-9 on a 48-node Gauss-Legendre rule; the speeds are therefore not at equal accuracy.

{details}

trajgen status codes: 0 converged, 1 max iterations, 2 stalled, 3 singular, 4 not finite,
5 bad length (sf <= 0 or sf > 4 d), 6 unresolved (curls too fast for the verification quadrature).
"""
    if not args.no_doc:
        write_section(section)
        print(f"\nwrote the section to {DOC.relative_to(ROOT)}")
    return 0


if __name__ == "__main__":
    raise SystemExit(main())
