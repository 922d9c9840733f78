"""IRBFN training: centres on the data, per-region least squares for the head, then Adam.

Stages (each resumable from `<workdir>/checkpoint.msgpack`):
  1. data: the LUT's valid (and by default feasible) rows with kappa_f = 0 inside the model's
     domain; a seeded validation split; output normalisation from the training rows.
  2. init: each region's centres on its own training points, widths a multiple of the region
     size (`width_factor`).
  3. lstsq: with centres and widths fixed, the per-region linear heads minimise
     sum_i gamma_r(x_i) |W_r phi_r(x_i) + b_r - y_i|^2 over the points near region r (ridge-
     regularised normal equations, one (K+1)-square system per region). Because the indicators
     sum to one, the blend of well-fitting local heads fits too. No gradient steps.
  4. adam: optional epochs of Adam (paper: lr 1e-3, batch 2000) on the MSE of the blended,
     normalised outputs, updating everything (centres, widths, heads).
The loss is the mean squared error of normalised outputs (kappa1, kappa2, sf scaled by their
standard deviations). Logs go to `<workdir>/train_log.csv` and `<workdir>/loss.png`.
"""

from __future__ import annotations

import csv
import dataclasses
import functools
import hashlib
import json
import time
from dataclasses import dataclass
from pathlib import Path
from typing import Any, NamedTuple

import jax
import jax.numpy as jnp
import numpy as np
import optax
from flax import serialization

from trajgen.errors import InvalidRequest
from trajgen.fileio import atomic_write_bytes, atomic_writer
from trajgen.limits import GOAL_COLUMNS, PARAM_COLUMNS
from trajgen.model import irbfn
from trajgen.model.artifact import save_model
from trajgen.offline.lut import load_lut

# Training points are grouped per region for the least-squares stage; blocks of this many regions
# are solved in one compiled call, their point lists padded to a multiple of POINT_QUANTUM.
REGIONS_PER_BLOCK = 8
POINT_QUANTUM = 2048
# Rows per compiled call when evaluating the loss.
EVAL_CHUNK = 8192


# The bundled model: the paper's architecture and region grid (extended one cell beyond the data),
# 100 centres per region, per-region heads; see docs/accuracy.md for how it was chosen.
BUNDLED_MODEL = irbfn.IRBFNConfig()
BUNDLED_EPOCHS = 0
# Kernel widths of the bundled model, per input (x, y, theta, kappa0), as multiples of the cell
# size (split inputs) or the domain half-width (kappa0), and the ridge of its least squares: chosen
# by set-P error on the regions set P uses (docs/accuracy.md, "Kernel widths and ridge").
BUNDLED_WIDTH_FACTOR = (4.0, 4.0, 4.0, 2.0)
BUNDLED_RIDGE = 1e-12
# Training leaves out loops, spirals longer than this many times the straight distance: where the
# shortest solution jumps between branches, fitting across the jump spoils the neighbouring fits.
BUNDLED_MAX_LENGTH_RATIO = 2.0

# A tiny training problem, to check that training runs where it is deployed (bench/gpu.sh on an
# accelerator; the training tests): a LUT grid of 13 x 13 x 9 x 3 = 4,563 goals at kappa_f = 0
# (`offline.grid.grid_from_specs`) and a model of 5 x 5 x 4 regions with 12 centres each on it.
SMOKE_GRID_SPECS = {"x": "1.5:4.5:0.25", "y": "-1.5:1.5:0.25", "theta": "-0.4:0.4:0.1",
                    "kappa0": "-0.2:0.2:0.2", "kappa_f": "0"}
SMOKE_MODEL = irbfn.IRBFNConfig(
    domain_low=(1.5, -1.5, -0.4, -0.2), domain_high=(4.5, 1.5, 0.4, 0.2),
    region_size=(1.0, 1.0, 0.4), region_low=(0.5, -2.5, -0.8), region_high=(5.5, 2.5, 0.8),
    zeta=(15.0, 15.0, 40.0), centres_per_region=12)


@dataclass(frozen=True)
class TrainConfig:
    """Everything `train` needs; the defaults reproduce the bundled model.

    Attributes:
      model: the architecture (output normalisation is set from the data).
      feasible_only: keep only LUT rows whose trajectory the default vehicle can follow.
      validation_fraction: share of rows held out.
      seed: for the split, centre sampling and batch order.
      width_factor: `(D,)` kernel widths at init as multiples of the region size (see
        `irbfn.init_params`); wide kernels fit much better, with a small ridge.
      ridge: Tikhonov term of the normal equations, relative to their mean diagonal.
      max_length_ratio: drop rows whose spiral is longer than this many times the straight
        distance (loops; where the solution map jumps between branches), None = keep all.
      epochs: Adam epochs after the least-squares stage (0 = least squares only).
      learning_rate, batch_size: Adam's (the paper's 1e-3 and 2000).
      micro_batch: rows per gradient micro-batch inside a step (cache-friendly on CPU).
    """

    model: irbfn.IRBFNConfig = irbfn.IRBFNConfig()
    feasible_only: bool = True
    validation_fraction: float = 0.02
    seed: int = 0
    width_factor: tuple[float, ...] = BUNDLED_WIDTH_FACTOR
    ridge: float = BUNDLED_RIDGE
    max_length_ratio: float | None = BUNDLED_MAX_LENGTH_RATIO
    epochs: int = 0
    learning_rate: float = 1e-3
    batch_size: int = 2000
    micro_batch: int = 500

    def to_dict(self) -> dict[str, Any]:
        out = dataclasses.asdict(self)
        out["model"] = self.model.to_dict()
        return out

    def check(self) -> None:
        if not 0 < self.validation_fraction < 1:
            raise InvalidRequest("validation_fraction must be in (0, 1)", field="validation_fraction")
        if self.epochs < 0:
            raise InvalidRequest("epochs must be >= 0", field="epochs")
        if self.batch_size < 1 or self.micro_batch < 1 or self.batch_size % self.micro_batch:
            raise InvalidRequest("batch_size must be a positive multiple of micro_batch",
                                 field="batch_size")
        try:
            irbfn.width_factors(self.model, self.width_factor)
        except (TypeError, ValueError) as exc:
            raise InvalidRequest(str(exc), field="width_factor") from None
        if not (self.learning_rate > 0 and self.ridge >= 0):
            raise InvalidRequest("learning_rate must be > 0 and ridge >= 0", field="learning_rate")


def default_train_config(*, epochs: int | None = None, seed: int = 0,
                         centres_per_region: int | None = None) -> TrainConfig:
    """The configuration `trajgen train` uses by default, which produced the bundled model."""
    model = BUNDLED_MODEL if centres_per_region is None else dataclasses.replace(
        BUNDLED_MODEL, centres_per_region=centres_per_region)
    return TrainConfig(model=model, seed=seed,
                       epochs=BUNDLED_EPOCHS if epochs is None else epochs)


class Dataset(NamedTuple):
    """Training and validation rows: inputs `(n, D)` and targets `(n, O)` in raw units."""

    x_train: np.ndarray
    y_train: np.ndarray
    x_val: np.ndarray
    y_val: np.ndarray
    lut_meta: dict


def load_dataset(lut_path: Path, config: TrainConfig) -> Dataset:
    """Select the model's input and output columns from the usable LUT rows and split them.

    Raises:
      InvalidRequest: the model asks for columns the LUT does not have, or too few rows remain.
    """
    table = load_lut(lut_path)
    model = config.model
    try:
        in_cols = [GOAL_COLUMNS.index(name) for name in model.input_names]
        out_cols = [PARAM_COLUMNS.index(name) for name in model.output_names]
    except ValueError as exc:
        raise InvalidRequest(f"model columns not in the LUT: {exc}", field="model") from None
    keep = table.valid.copy()
    if config.feasible_only:
        keep &= table.feasible
    # outputs the model does not predict must be the fixed values the planner assumes
    for col, name in enumerate(GOAL_COLUMNS):
        if col not in in_cols and name != "kappa0":
            keep &= table.goals[:, col] == 0.0
    if config.max_length_ratio is not None:
        distance = np.hypot(table.goals[:, 0], table.goals[:, 1])
        keep &= table.params[:, 4] <= config.max_length_ratio * distance
    x = table.goals[keep][:, in_cols]
    y = table.params[keep][:, out_cols]
    inside = np.asarray(irbfn.in_domain(model, x))
    x, y = x[inside], y[inside]
    if len(x) < 10:
        raise InvalidRequest(f"only {len(x)} usable LUT rows inside the model's domain", field="lut")
    rng = np.random.default_rng(config.seed)
    order = rng.permutation(len(x))
    n_val = max(1, int(round(config.validation_fraction * len(x))))
    val, train = order[:n_val], order[n_val:]
    return Dataset(x[train], y[train], x[val], y[val], table.meta)


def with_output_normalisation(model: irbfn.IRBFNConfig, y: np.ndarray) -> irbfn.IRBFNConfig:
    """The config with output_mean / output_scale set to the targets' mean and std. y: `(n, O)`."""
    scale = np.where(y.std(0) > 0, y.std(0), 1.0)
    return dataclasses.replace(model, output_mean=tuple(map(float, y.mean(0))),
                               output_scale=tuple(map(float, scale)))


# --------------------------------------------------------------------------------------------
# Least squares for the per-region heads


def region_point_lists(model: irbfn.IRBFNConfig, x: np.ndarray) -> tuple[np.ndarray, np.ndarray,
                                                                          np.ndarray]:
    """Which training points feed which region, with what indicator weight.

    Args:
      x: `(n, D)` raw training inputs.
    Returns:
      point `(n P,)` indices sorted by region, their gamma `(n P,)`, and starts `(R + 1,)` so that
      region r's points are point[starts[r]:starts[r+1]].
    """
    regions, gammas = [], []
    for start in range(0, len(x), EVAL_CHUNK * 8):
        r, g = irbfn.neighbour_regions(model, jnp.asarray(x[start:start + EVAL_CHUNK * 8]))
        regions.append(np.asarray(r))
        gammas.append(np.asarray(g))
    region = np.concatenate(regions).ravel()
    gamma = np.concatenate(gammas).ravel()
    order = np.argsort(region, kind="stable")
    point = order // model.num_neighbours
    counts = np.bincount(region, minlength=model.num_regions)
    starts = np.concatenate([[0], np.cumsum(counts)])
    return point, gamma[order], starts


@functools.partial(jax.jit, static_argnames="model")
def _normal_equations(params: irbfn.Params, model: irbfn.IRBFNConfig, regions: jax.Array,
                      xn: jax.Array, yn: jax.Array, weight: jax.Array):
    """Per-region weighted normal equations of the head.

    Args:
      regions: `(B,)`; xn: `(B, M, D)` normalised inputs; yn: `(B, M, O)` normalised targets;
      weight: `(B, M)` indicator weights (0 for padding).
    Returns:
      gram `(B, K+1, K+1)` and rhs `(B, K+1, O)`.
    """
    phi = irbfn.kernel_features(params, model, regions[:, None], xn)  # (B, M, K)
    phi = jnp.concatenate([phi, jnp.ones_like(phi[..., :1])], axis=-1)
    weighted = phi * weight[..., None]
    return (jnp.einsum("bmk,bml->bkl", weighted, phi), jnp.einsum("bmk,bmo->bko", weighted, yn))



def fit_heads(params: irbfn.Params, model: irbfn.IRBFNConfig, x: np.ndarray, y: np.ndarray, *,
              ridge: float, progress: bool = True) -> irbfn.Params:
    """Solve every region's head by weighted least squares (centres and widths stay fixed).

    Args:
      params: with centres and widths set; model: per_region head.
      x: `(n, D)` raw inputs; y: `(n, O)` raw targets.
    Returns:
      params with new "weights" `(R, K, O)` and "bias" `(R, O)`.
    """
    from tqdm import tqdm

    if model.head != "per_region":
        raise InvalidRequest("the least-squares stage needs head = 'per_region'", field="head")
    point, gamma, starts = region_point_lists(model, x)
    xn = (x - np.asarray(model.input_mean)) / np.asarray(model.input_scale)
    yn = (y - np.asarray(model.output_mean)) / np.asarray(model.output_scale)
    params64 = jax.tree.map(lambda a: np.asarray(a, np.float64), params)
    r_total, k, o = model.num_regions, model.centres_per_region, model.num_outputs
    weights = np.zeros((r_total, k, o), np.float32)
    bias = np.zeros((r_total, o), np.float32)
    counts = np.diff(starts)
    blocks = range(0, r_total, REGIONS_PER_BLOCK)
    for first in tqdm(blocks, desc="lstsq", unit="block", disable=not progress):
        block = np.arange(first, min(first + REGIONS_PER_BLOCK, r_total))
        m = max(POINT_QUANTUM, -(-int(counts[block].max()) // POINT_QUANTUM) * POINT_QUANTUM)
        ids = np.zeros((REGIONS_PER_BLOCK, m), np.int64)
        w = np.zeros((REGIONS_PER_BLOCK, m), np.float64)
        regions = np.zeros(REGIONS_PER_BLOCK, np.int32)
        for i, r in enumerate(block):
            lo, hi = starts[r], starts[r + 1]
            ids[i, : hi - lo], w[i, : hi - lo] = point[lo:hi], gamma[lo:hi]
            regions[i] = r
        with jax.enable_x64(True):  # the Gram matrices of overlapping kernels are ill-conditioned
            gram, rhs = _normal_equations(params64, model, jnp.asarray(regions),
                                          jnp.asarray(xn[ids]), jnp.asarray(yn[ids]),
                                          jnp.asarray(w))
        gram, rhs = np.array(gram, np.float64)[: len(block)], np.array(rhs, np.float64)[: len(block)]
        scale = np.trace(gram, axis1=1, axis2=2) / (k + 1)
        gram += (ridge * np.maximum(scale, 1e-12))[:, None, None] * np.eye(k + 1)
        solution = np.linalg.solve(gram, rhs)  # (b, K+1, O)
        weights[block], bias[block] = solution[:, :k], solution[:, k]
    return {**params, "weights": jnp.asarray(weights), "bias": jnp.asarray(bias)}


# --------------------------------------------------------------------------------------------
# Loss and Adam


def _predict_normalised(params: irbfn.Params, model: irbfn.IRBFNConfig, x: jax.Array) -> jax.Array:
    return irbfn.normalise_outputs(model, irbfn.apply_sparse(params, model, x))


@functools.partial(jax.jit, static_argnames="model")
def _sum_squared_error(params, model, x, y, mask):
    err = _predict_normalised(params, model, x) - irbfn.normalise_outputs(model, y)
    return jnp.sum(jnp.sum(err**2, axis=-1) * mask)



def mse(params: irbfn.Params, model: irbfn.IRBFNConfig, x: np.ndarray, y: np.ndarray) -> float:
    """Mean over rows and outputs of the squared normalised error. x: `(n, D)`, y: `(n, O)`."""
    total = 0.0
    for start in range(0, len(x), EVAL_CHUNK):
        xs, ys = x[start:start + EVAL_CHUNK], y[start:start + EVAL_CHUNK]
        pad = EVAL_CHUNK - len(xs)
        mask = np.concatenate([np.ones(len(xs)), np.zeros(pad)]).astype(np.float32)
        xs = np.concatenate([xs, np.repeat(xs[-1:], pad, 0)]).astype(np.float32)
        ys = np.concatenate([ys, np.repeat(ys[-1:], pad, 0)]).astype(np.float32)
        total += float(_sum_squared_error(params, model, xs, ys, mask))
    return total / (len(x) * model.num_outputs)


def make_train_step(model: irbfn.IRBFNConfig, optimizer: optax.GradientTransformation,
                    micro_batch: int):
    """A jitted `(params, opt_state, x (B, D), y (B, O)) -> (params, opt_state, loss)`.

    The batch is split into micro-batches of `micro_batch` rows whose gradients are averaged
    (same result as one big batch, but the working set stays in cache on a CPU).
    """

    def loss_fn(params, x, y):
        err = _predict_normalised(params, model, x) - irbfn.normalise_outputs(model, y)
        return jnp.mean(err**2)

    @jax.jit
    def step(params, opt_state, x, y):
        xs = x.reshape(-1, micro_batch, x.shape[-1])
        ys = y.reshape(-1, micro_batch, y.shape[-1])

        def accumulate(carry, batch):
            loss, grads = jax.value_and_grad(loss_fn)(params, *batch)
            return jax.tree.map(jnp.add, carry, (loss, grads)), None

        zero = (jnp.zeros(()), jax.tree.map(jnp.zeros_like, params))
        (loss, grads), _ = jax.lax.scan(accumulate, zero, (xs, ys))
        count = xs.shape[0]
        grads = jax.tree.map(lambda g: g / count, grads)
        updates, opt_state = optimizer.update(grads, opt_state, params)
        return optax.apply_updates(params, updates), opt_state, loss / count

    return step


# --------------------------------------------------------------------------------------------
# Checkpoints and logs


def _checkpoint_path(workdir: Path) -> Path:
    return workdir / "checkpoint.msgpack"


def _config_digest(config: TrainConfig, lut_sha256: str) -> str:
    """Identifies a run; `epochs` is left out so that a run can be extended by more epochs."""
    settings = {k: v for k, v in config.to_dict().items() if k != "epochs"}
    text = json.dumps({"train": settings, "lut": lut_sha256}, sort_keys=True)
    return hashlib.sha256(text.encode()).hexdigest()


def save_checkpoint(workdir: Path, state: dict[str, Any]) -> None:
    """Write {stage, epoch, digest, params, opt_state, log} as flax msgpack (no pickle)."""
    atomic_write_bytes(_checkpoint_path(workdir), serialization.msgpack_serialize(
        serialization.to_state_dict(state)))


def load_checkpoint(workdir: Path, digest: str) -> dict[str, Any] | None:
    """The checkpoint's state dict, or None when there is none or it belongs to another run."""
    path = _checkpoint_path(workdir)
    if not path.exists():
        return None
    try:
        state = serialization.msgpack_restore(path.read_bytes())
    except Exception:  # a truncated or foreign file: start over rather than trust it
        return None
    return state if state.get("digest") == digest else None


def write_log(workdir: Path, rows: list[dict[str, Any]]) -> None:
    """`train_log.csv` (one row per stage / epoch) and `loss.png`."""
    with atomic_writer(workdir / "train_log.csv", "w", newline="") as handle:
        writer = csv.DictWriter(handle, fieldnames=["stage", "epoch", "train_mse", "val_mse",
                                                    "seconds"])
        writer.writeheader()
        writer.writerows(rows)
    try:
        import matplotlib

        matplotlib.use("Agg")
        import matplotlib.pyplot as plt
    except ImportError:
        return
    fig, ax = plt.subplots(figsize=(6, 4))
    epochs = [r["epoch"] for r in rows]
    ax.semilogy(epochs, [r["train_mse"] for r in rows], "o-", label="train")
    ax.semilogy(epochs, [r["val_mse"] for r in rows], "s--", label="validation")
    ax.set_xlabel("epoch (0 = least squares, no gradient steps)")
    ax.set_ylabel("MSE of normalised outputs")
    ax.legend()
    ax.grid(True, which="both", alpha=0.3)
    fig.tight_layout()
    with atomic_writer(workdir / "loss.png") as handle:
        fig.savefig(handle, format="png", dpi=100)
    plt.close(fig)


# --------------------------------------------------------------------------------------------
# The whole run


class TrainResult(NamedTuple):
    model: irbfn.IRBFNConfig
    params: irbfn.Params
    log: list[dict[str, Any]]
    seconds: float


def train(lut_path: Path, output: Path | None, config: TrainConfig = TrainConfig(), *,
          workdir: Path | None = None, progress: bool = True,
          metadata: dict[str, Any] | None = None) -> TrainResult:
    """Train an IRBFN on a LUT and (when `output` is given) save it as a model directory.

    Args:
      lut_path: a merged LUT from `trajgen lut`.
      output: model directory to write (weights.safetensors + model.json), or None.
      config: hyper-parameters.
      workdir: checkpoints and logs (default `<output>.work`); an interrupted run resumes there.
      progress: progress bars on stderr.
      metadata: extra entries for model.json (evaluation figures, for example).
    """
    from tqdm import tqdm

    config.check()
    t0 = time.perf_counter()
    data = load_dataset(lut_path, config)
    model = with_output_normalisation(config.model, data.y_train)
    if workdir is None:
        workdir = (output.with_name(output.name + ".work") if output is not None
                   else Path(lut_path).with_suffix(".train"))
    workdir.mkdir(parents=True, exist_ok=True)
    digest = _config_digest(config, data.lut_meta["sha256"])
    state = load_checkpoint(workdir, digest)
    key = jax.random.key(config.seed)
    optimizer = optax.adam(config.learning_rate)
    if state is None:
        params = irbfn.init_params(model, key, inputs=data.x_train,
                                   width_factor=config.width_factor)
        params = fit_heads(params, model, data.x_train, data.y_train, ridge=config.ridge,
                           progress=progress)
        log = [{"stage": "lstsq", "epoch": 0,
                "train_mse": mse(params, model, data.x_train, data.y_train),
                "val_mse": mse(params, model, data.x_val, data.y_val),
                "seconds": round(time.perf_counter() - t0, 1)}]
        opt_state = optimizer.init(params)
        epoch = 0
        save_checkpoint(workdir, {"digest": digest, "epoch": epoch, "params": params,
                                  "opt_state": opt_state, "log": {str(i): r for i, r in enumerate(log)}})
    else:
        template = irbfn.init_params(model, key)  # the structure the checkpoint restores into
        params = jax.tree.map(jnp.asarray, serialization.from_state_dict(template, state["params"]))
        opt_state = jax.tree.map(jnp.asarray, serialization.from_state_dict(
            optimizer.init(template), state["opt_state"]))
        epoch = int(state["epoch"])
        log = [dict(state["log"][str(i)]) for i in range(len(state["log"]))]
        for row in log:
            row["epoch"] = int(row["epoch"])
        if progress:
            print(f"train: resuming from {workdir} after epoch {epoch}")
    write_log(workdir, log)

    step = make_train_step(model, optimizer, config.micro_batch)
    steps_per_epoch = len(data.x_train) // config.batch_size
    x32, y32 = data.x_train.astype(np.float32), data.y_train.astype(np.float32)
    while epoch < config.epochs:
        rng = np.random.default_rng([config.seed, epoch])
        order = rng.permutation(len(x32))[: steps_per_epoch * config.batch_size]
        order = order.reshape(steps_per_epoch, config.batch_size)
        running = 0.0
        bar = tqdm(order, desc=f"epoch {epoch + 1}/{config.epochs}", unit="step",
                   disable=not progress)
        for i, rows in enumerate(bar):
            params, opt_state, loss = step(params, opt_state, x32[rows], y32[rows])
            running += float(loss)
            if i % 50 == 0:
                bar.set_postfix(loss=f"{running / (i + 1):.3e}")
        epoch += 1
        log.append({"stage": "adam", "epoch": epoch, "train_mse": running / max(1, steps_per_epoch),
                    "val_mse": mse(params, model, data.x_val, data.y_val),
                    "seconds": round(time.perf_counter() - t0, 1)})
        save_checkpoint(workdir, {"digest": digest, "epoch": epoch, "params": params,
                                  "opt_state": opt_state, "log": {str(i): r for i, r in enumerate(log)}})
        write_log(workdir, log)
    seconds = time.perf_counter() - t0
    if output is not None:
        meta = {
            "trained_domain": {"low": list(model.domain_low), "high": list(model.domain_high),
                               "inputs": list(model.input_names), "kappa_f": 0.0},
            "lut": {"path": str(lut_path), "sha256": data.lut_meta["sha256"],
                    "grid": data.lut_meta["grid"], "counts": data.lut_meta["counts"]},
            "training": {"config": config.to_dict(), "seconds": round(seconds, 1),
                         "rows": {"train": len(data.x_train), "validation": len(data.x_val)},
                         "log": log, "backend": jax.default_backend(),
                         "parameters": irbfn.param_count(params)},
            **(metadata or {}),
        }
        save_model(output, model, params, meta)
    return TrainResult(model, params, log, seconds)

