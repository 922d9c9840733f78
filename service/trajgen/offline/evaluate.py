"""Evaluation against the paper: Table II (set P), a wide random set W, the bound, Fig. 3.

Every error is measured by integrating the model's raw parameters with the fine quadrature
(float64, `solver.VERIFY_PANELS` panels), so it is the network's error, not an integrator's.
"""

from __future__ import annotations

import json
import math
import time
from pathlib import Path
from typing import Any, NamedTuple

import jax
import jax.numpy as jnp
import numpy as np

from trajgen.core import solver, spiral
from trajgen.fileio import atomic_write_bytes, atomic_writer
from trajgen.limits import DEFAULT_VEHICLE
from trajgen.model import irbfn
from trajgen.model.predict import predict_params

# The network in one compiled call per shape (op by op it took most of an evaluation's time).
_predict = jax.jit(predict_params, static_argnums=0)

# The paper's Table II (mean |endpoint error| on set P) and its "theoretical" column.
PAPER_SET_P = {"x": 0.0264, "y": 0.0365, "theta": 0.0110}
PAPER_BOUND = {"x": 0.0410, "y": 0.0410, "theta": 0.0008}
AXES = ("x", "y", "theta")


def set_p() -> np.ndarray:
    """The paper's 500 goals: x linspace(2, 6, 10), y linspace(-4, 4, 10), theta linspace(-0.3,
    0.3, 5), kappa0 = kappa_f = 0. Returns `(500, 5)`."""
    x, y, t = np.meshgrid(np.linspace(2, 6, 10), np.linspace(-4, 4, 10), np.linspace(-0.3, 0.3, 5),
                          indexing="ij")
    goals = np.zeros((500, 5))
    goals[:, 0], goals[:, 1], goals[:, 2] = x.ravel(), y.ravel(), t.ravel()
    return goals


def set_w(config: irbfn.IRBFNConfig, n: int = 5000, seed: int = 0) -> np.ndarray:
    """`n` random goals over the model's trained domain that the exact solver solves feasibly.

    Drawn uniformly (continuous values, so none lies on the training grid), kappa_f = 0.
    Returns `(n, 5)`.
    """
    rng = np.random.default_rng(seed)
    low, high = np.asarray(config.domain_low), np.asarray(config.domain_high)
    cols = [["x", "y", "theta", "kappa0"].index(name) for name in config.input_names]
    found: list[np.ndarray] = []
    count = 0
    while count < n:
        goals = np.zeros((2 * n, 5))
        goals[:, cols] = rng.uniform(low, high, size=(2 * n, len(cols)))
        ok = solver.solve(goals).feasible
        found.append(goals[ok])
        count += int(ok.sum())
    return np.concatenate(found)[:n]


def endpoint_errors(config: irbfn.IRBFNConfig, params: irbfn.Params, goals: np.ndarray) -> np.ndarray:
    """|endpoint of the predicted spiral - goal| for each goal. goals `(n, 5)` -> `(n, 3)`."""
    predicted = np.asarray(_predict(config, params, jnp.asarray(goals, jnp.float32)), np.float64)
    with jax.enable_x64(True):
        poses = jax.jit(jax.vmap(lambda p: spiral.endpoint(p, panels=solver.VERIFY_PANELS)))(
            jnp.asarray(predicted))
    return np.abs(np.asarray(poses) - goals[:, :3])


def summarise(errors: np.ndarray) -> dict[str, dict[str, float]]:
    """errors `(n, 3)` -> {"mean": {x, y, theta}, "max": {...}, "p99": {...}}."""
    return {stat: {axis: float(fn(errors[:, i])) for i, axis in enumerate(AXES)}
            for stat, fn in (("mean", np.mean), ("max", np.max),
                             ("p99", lambda e: np.quantile(e, 0.99)))}


class Bound(NamedTuple):
    """The paper's Theorem evaluated on this model and LUT (alpha = 1, Lipschitz)."""

    lipschitz: dict[str, float]  # per output, max |df| / |dx| between grid neighbours
    spacing: float  # s: the largest LUT grid step over the model's inputs (normalised units)
    samples: int  # N: training samples
    params_bound: dict[str, float]  # per output, right-hand side of the Theorem
    endpoint_bound: dict[str, float]  # propagated through the endpoint Jacobian, mean over set P


def theoretical_bound(config: irbfn.IRBFNConfig, params: irbfn.Params, lut_goals: np.ndarray,
                      lut_params: np.ndarray, keep: np.ndarray, grid_shape: tuple[int, ...],
                      samples: int, goals: np.ndarray) -> Bound:
    """The Theorem's bound ||Phi - f||_inf < (L 2^{3/2} s + 2^{1/2} s ||Phi||_inf + ||f||_inf) / N.

    L is estimated per output as the largest |delta f| / |delta x| between neighbouring LUT rows
    along each grid axis (both usable), in the model's normalised input units; s is the grid step
    in those units; N the number of training samples; the sup norms are taken over the LUT rows.
    The parameter bound is then propagated to the endpoint through |d endpoint / d params| at the
    set-P goals (first order), as the paper did.
    """
    names = config.output_names
    out_cols = [("kappa0", "kappa1", "kappa2", "kappa3", "arc_length").index(n) for n in names]
    in_cols = [("x", "y", "theta", "kappa0", "kappa_f").index(n) for n in config.input_names]
    g = lut_goals.reshape(*grid_shape, 5)
    f = lut_params[:, out_cols].reshape(*grid_shape, len(names))
    ok = keep.reshape(grid_shape)
    scale = np.asarray(config.input_scale)
    lipschitz = np.zeros(len(names))
    steps = []
    for axis, col in enumerate(in_cols):
        if grid_shape[col] < 2:
            continue
        step = float(np.take(g[..., col], 1, axis=col).ravel()[0] - np.take(g[..., col], 0, axis=col).ravel()[0])
        steps.append(abs(step) / scale[axis])
        df = np.abs(np.diff(f, axis=col))
        both = np.take(ok, range(1, grid_shape[col]), axis=col) & np.take(ok, range(grid_shape[col] - 1), axis=col)
        slope = df[both] / (abs(step) / scale[axis])
        lipschitz = np.maximum(lipschitz, slope.max(axis=0))
    s = max(steps)
    f_sup = np.abs(lut_params[keep][:, out_cols]).max(axis=0)
    phi = np.asarray(_predict(config, params, jnp.asarray(lut_goals[keep][:: 97], jnp.float32)))
    phi_sup = np.abs(phi[:, out_cols]).max(axis=0)
    rhs = (lipschitz * 2**1.5 * s + 2**0.5 * s * phi_sup + f_sup) / samples
    predicted = np.asarray(_predict(config, params, jnp.asarray(goals, jnp.float32)), np.float64)
    with jax.enable_x64(True):
        endpoint_jacobians = jax.jit(jax.vmap(jax.jacfwd(spiral.endpoint)))
        jac = np.asarray(endpoint_jacobians(jnp.asarray(predicted)))  # (n, 3, 5)
    propagated = np.abs(jac[:, :, out_cols]) @ rhs  # (n, 3)
    return Bound(dict(zip(names, map(float, lipschitz))), float(s), int(samples),
                 dict(zip(names, map(float, rhs))), dict(zip(AXES, map(float, propagated.mean(0)))))


def plot_fig3(config: irbfn.IRBFNConfig, params: irbfn.Params, path: Path) -> None:
    """The paper's Fig. 3: trajectories to goals at x = 5 m for several y and theta."""
    import matplotlib

    matplotlib.use("Agg")
    import matplotlib.pyplot as plt

    ys, thetas = np.linspace(-4, 4, 9), (-0.3, 0.0, 0.3)
    goals = np.array([[5.0, y, t, 0.0, 0.0] for y in ys for t in thetas])
    predicted = _predict(config, params, jnp.asarray(goals, jnp.float32))
    states = np.asarray(jax.jit(jax.vmap(lambda p: spiral.sample_states(p, 100)))(predicted))
    fig, ax = plt.subplots(figsize=(6, 6))
    colours = {-0.3: "tab:blue", 0.0: "tab:green", 0.3: "tab:red"}
    for goal, st in zip(goals, states):
        ax.plot(st[:, 1], st[:, 2], color=colours[goal[2]], lw=1)
        ax.arrow(goal[0], goal[1], 0.4 * math.cos(goal[2]), 0.4 * math.sin(goal[2]), head_width=0.1,
                 color="k", lw=0.5)
    for t, c in colours.items():
        ax.plot([], [], color=c, label=f"theta = {t:+.1f} rad")
    ax.set_aspect("equal")
    ax.set_xlabel("x (m)")
    ax.set_ylabel("y (m)")
    ax.set_title("IRBFN trajectories, goals at x = 5 m (kappa0 = 0)")
    ax.legend(loc="upper left")
    ax.grid(alpha=0.3)
    _save_figure(fig, path)


def plot_heatmap(config: irbfn.IRBFNConfig, params: irbfn.Params, path: Path) -> dict[str, Any]:
    """Endpoint position error over (x, y) at theta = 0, kappa0 = 0; returns the grid summary."""
    import matplotlib

    matplotlib.use("Agg")
    import matplotlib.pyplot as plt

    xs, ys = np.linspace(config.domain_low[0], config.domain_high[0], 46), np.linspace(
        config.domain_low[1], config.domain_high[1], 61)
    gx, gy = np.meshgrid(xs, ys, indexing="ij")
    goals = np.zeros((gx.size, 5))
    goals[:, 0], goals[:, 1] = gx.ravel(), gy.ravel()
    err = endpoint_errors(config, params, goals)
    position = np.hypot(err[:, 0], err[:, 1]).reshape(gx.shape)
    fig, ax = plt.subplots(figsize=(7, 5))
    mesh = ax.pcolormesh(xs, ys, position.T, shading="auto", cmap="viridis")
    fig.colorbar(mesh, ax=ax, label="|endpoint position error| (m)")
    ax.set_xlabel("goal x (m)")
    ax.set_ylabel("goal y (m)")
    ax.set_title("Endpoint error of the raw network, theta = 0, kappa0 = 0")
    _save_figure(fig, path)
    return {"mean_m": float(position.mean()), "max_m": float(position.max())}


def _save_figure(fig: Any, path: Path) -> None:
    import matplotlib.pyplot as plt

    fig.tight_layout()
    with atomic_writer(path) as handle:
        fig.savefig(handle, format="png", dpi=110)
    plt.close(fig)


def evaluate(config: irbfn.IRBFNConfig, params: irbfn.Params, metadata: dict[str, Any],
             output: Path, *, lut_path: Path | None = None, set_w_size: int = 5000,
             seed: int = 0) -> dict[str, Any]:
    """Run every evaluation and write report.json, report.md, fig3.png and error_heatmap.png.

    Args:
      lut_path: the training LUT, for the theoretical bound (skipped when None or missing).
    Returns:
      The report dict.
    """
    t0 = time.perf_counter()
    output.mkdir(parents=True, exist_ok=True)
    p_goals = set_p()
    p_err = endpoint_errors(config, params, p_goals)
    w_goals = set_w(config, set_w_size, seed)
    w_err = endpoint_errors(config, params, w_goals)
    report: dict[str, Any] = {
        "model": {"parameters": irbfn.param_count(params), "config": config.to_dict(),
                  "training": {k: metadata.get("training", {}).get(k) for k in ("seconds", "rows")}},
        "set_p": {"goals": len(p_goals), **summarise(p_err), "paper_mean": PAPER_SET_P},
        "set_w": {"goals": len(w_goals), "seed": seed, "vehicle": DEFAULT_VEHICLE._asdict(),
                  **summarise(w_err)},
    }
    if lut_path is not None and Path(lut_path).exists():
        from trajgen.offline.lut import load_lut

        table = load_lut(lut_path)
        grid = table.meta["grid"]
        shape = tuple(grid[name]["count"] for name in ("x", "y", "theta", "kappa0", "kappa_f"))
        keep = table.valid & table.feasible
        bound = theoretical_bound(config, params, table.goals, table.params, keep, shape,
                                  int(metadata.get("training", {}).get("rows", {}).get("train",
                                                                                       keep.sum())),
                                  p_goals)
        report["bound"] = {**bound._asdict(), "paper": PAPER_BOUND}
    report["heatmap"] = plot_heatmap(config, params, output / "error_heatmap.png")
    plot_fig3(config, params, output / "fig3.png")
    report["seconds"] = round(time.perf_counter() - t0, 1)
    atomic_write_bytes(output / "report.json", json.dumps(report, indent=2).encode())
    atomic_write_bytes(output / "report.md", render_markdown(report).encode())
    return report


def render_markdown(report: dict[str, Any]) -> str:
    """The report as Markdown tables (Table II side by side with the paper)."""
    p, w = report["set_p"], report["set_w"]
    lines = [
        "# IRBFN evaluation",
        "",
        f"Model: {report['model']['parameters']:,} parameters. Errors are |endpoint - goal| of the "
        "raw network's parameters, integrated with a fine float64 quadrature.",
        "",
        f"## Set P (the paper's {p['goals']} goals, kappa0 = 0)",
        "",
        "| | mean | max | p99 | paper mean (Table II) | paper / ours |",
        "|---|---:|---:|---:|---:|---:|",
    ]
    for axis in AXES:
        unit = "rad" if axis == "theta" else "m"
        ratio = PAPER_SET_P[axis] / p["mean"][axis] if p["mean"][axis] > 0 else math.inf
        lines.append(f"| {axis} ({unit}) | {p['mean'][axis]:.4f} | {p['max'][axis]:.4f} | "
                     f"{p['p99'][axis]:.4f} | {PAPER_SET_P[axis]:.4f} | {ratio:.1f}x |")
    lines += ["", f"## Set W ({w['goals']} random feasible goals over the trained domain, seed "
              f"{w['seed']})", "", "| | mean | max | p99 | paper's set-P mean |", "|---|---:|---:|---:|---:|"]
    for axis in AXES:
        unit = "rad" if axis == "theta" else "m"
        lines.append(f"| {axis} ({unit}) | {w['mean'][axis]:.4f} | {w['max'][axis]:.4f} | "
                     f"{w['p99'][axis]:.4f} | {PAPER_SET_P[axis]:.4f} |")
    if "bound" in report:
        b = report["bound"]
        lines += ["", "## The paper's bound (Theorem, alpha = 1), propagated to the endpoint", "",
                  f"L (per output, normalised inputs) = {', '.join(f'{k} {v:.3g}' for k, v in b['lipschitz'].items())}; "
                  f"s = {b['spacing']:.4g}; N = {b['samples']:,}.", "",
                  "| | bound (mean over set P) | measured mean, set P | paper bound |",
                  "|---|---:|---:|---:|"]
        for axis in AXES:
            lines.append(f"| {axis} | {b['endpoint_bound'][axis]:.3g} | {p['mean'][axis]:.4f} | "
                         f"{PAPER_BOUND[axis]:.4f} |")
        lines += ["", "With N in the denominator the Theorem's right-hand side shrinks with the "
                  "number of training samples; taken literally for millions of samples it is far "
                  "below any measured error, so it does not bound this (or the paper's) network in "
                  "practice. It is reported as computed, not as a guarantee."]
    lines += ["", f"Heat map (theta = 0, kappa0 = 0): mean {report['heatmap']['mean_m']:.4f} m, max "
              f"{report['heatmap']['max_m']:.4f} m. Figures: `fig3.png`, `error_heatmap.png`.", ""]
    return "\n".join(lines)
