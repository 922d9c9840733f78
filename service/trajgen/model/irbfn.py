"""The interpolating RBF network (IRBFN): config, pure init/apply functions and an NNX wrapper."""

from __future__ import annotations

import dataclasses
import functools
import itertools
import math
import operator
from collections.abc import Mapping, Sequence
from typing import Any, NamedTuple

import jax
import jax.numpy as jnp
import numpy as np
from flax import nnx

from trajgen.errors import ModelFileError

Array = jax.Array
Params = dict[str, Any]  # {"centres": (D x (R, K)), "log_widths": (D x (R, K)), "weights", "bias"}

# Kernel functions rho, written on z^2 (the squared width-scaled distance to a centre).
KERNELS = ("inverse_quadratic", "gaussian")
# per_region: a linear head per region, weighted by that region's indicator (the paper's equation);
# shared: the gamma-weighted kernel features summed over regions, then one linear layer (its figure).
HEADS = ("per_region", "shared")

# The paper's trained domain (its Table I): x [1, 10] m, y [-6, 6] m, theta [-pi/2, pi/2] rad,
# kappa0 [-1, 1] 1/m.
DEFAULT_DOMAIN_LOW = (1.0, -6.0, -math.pi / 2, -1.0)
DEFAULT_DOMAIN_HIGH = (10.0, 6.0, math.pi / 2, 1.0)
# The paper's region grid cell sizes and indicator sharpness over (x, y, theta).
DEFAULT_REGION_SIZE = (1.0, 1.6, math.pi / 8)
DEFAULT_ZETA = (15.0, 15.0, 100.0)
# The region grid extends one cell beyond the data in x and theta (y [-8, 8] already does): with the
# paper's grid (region bounds = data bounds) the indicators sum to only 0.5 on a data face and 0.25
# at an edge, so those points get half the output and dominate a plain MSE (DESIGN.md section 5).
# Extended, sum(gamma) = 1 within ~1e-6 everywhere in the data. 11 x 10 x 10 = 1100 regions.
DEFAULT_REGION_LOW = (0.0, -8.0, -math.pi / 2 - math.pi / 8)
DEFAULT_REGION_HIGH = (11.0, 8.0, math.pi / 2 + math.pi / 8)

# (region_high - region_low) / region_size must be within this of an integer number of cells.
CELL_COUNT_TOLERANCE = 1e-9
# in_domain accepts a coordinate this far outside a bound, relative to max(1, |bound|).
DOMAIN_TOLERANCE = 1e-9

_FLOAT_TUPLE_FIELDS = (
    "domain_low", "domain_high", "region_size", "region_low", "region_high", "zeta",
    "input_mean", "input_scale", "output_mean", "output_scale",
)
_STR_TUPLE_FIELDS = ("input_names", "output_names")
_INT_TUPLE_FIELDS = ("split_dims",)
_INT_FIELDS = ("centres_per_region", "neighbours_per_dim")
_STR_FIELDS = ("kernel", "head")


def _config_error(key: str, message: str) -> ValueError:
    """A config validation error whose message starts with the quoted field name."""
    return ValueError(f"{key!r}: {message}")


@dataclasses.dataclass(frozen=True)
class IRBFNConfig:
    """Architecture, region grid and normalisation of one IRBFN (frozen, hashable, JSON-able).

    D = len(input_names), O = len(output_names), d = len(split_dims). Raw inputs are in the units of
    the data (metres, radians, 1/m); the kernels work on normalised inputs (x - input_mean) /
    input_scale and the network predicts (y - output_mean) / output_scale.

    Attributes:
      input_names: `(D,)` names of the input columns.
      output_names: `(O,)` names of the output columns.
      domain_low, domain_high: `(D,)` the trained domain (where the data lies), raw units.
      split_dims: `(d,)` indices of the inputs that are split into regions; regions are numbered
        row-major over the cells of these dims, in this order.
      region_size, region_low, region_high: `(d,)` cell size and bounds of the region grid, raw
        units; round((high - low) / size) cells per dim, and the grid must cover the domain.
      zeta: `(d,)` sharpness of the tanh indicator per split dim, 1 / raw unit.
      centres_per_region: K kernels per region.
      kernel: one of KERNELS.
      head: one of HEADS.
      neighbours_per_dim: cells per split dim that `apply_sparse` evaluates (nearest first).
      input_mean, input_scale: `(D,)`; None means the domain centre and half-width.
      output_mean, output_scale: `(O,)`; None means 0 and 1.
    """

    input_names: tuple[str, ...] = ("x", "y", "theta", "kappa0")
    output_names: tuple[str, ...] = ("kappa1", "kappa2", "arc_length")
    domain_low: tuple[float, ...] = DEFAULT_DOMAIN_LOW
    domain_high: tuple[float, ...] = DEFAULT_DOMAIN_HIGH
    split_dims: tuple[int, ...] = (0, 1, 2)
    region_size: tuple[float, ...] = DEFAULT_REGION_SIZE
    region_low: tuple[float, ...] = DEFAULT_REGION_LOW
    region_high: tuple[float, ...] = DEFAULT_REGION_HIGH
    zeta: tuple[float, ...] = DEFAULT_ZETA
    centres_per_region: int = 100
    kernel: str = "inverse_quadratic"
    head: str = "per_region"
    neighbours_per_dim: int = 2
    input_mean: tuple[float, ...] | None = None
    input_scale: tuple[float, ...] | None = None
    output_mean: tuple[float, ...] | None = None
    output_scale: tuple[float, ...] | None = None

    def __post_init__(self) -> None:
        """Coerces sequences to tuples, fills the derived defaults and validates every field.

        Raises:
          ValueError: a field is invalid; the message starts with the field name.
        """
        set_ = functools.partial(object.__setattr__, self)
        for key in _STR_TUPLE_FIELDS:
            set_(key, _coerce_tuple(key, getattr(self, key), _as_str))
        for key in _INT_TUPLE_FIELDS:
            set_(key, _coerce_tuple(key, getattr(self, key), operator.index))
        for key in _INT_FIELDS:
            set_(key, _coerce_scalar(key, getattr(self, key), operator.index))
        for key in _STR_FIELDS:
            set_(key, _coerce_scalar(key, getattr(self, key), _as_str))
        for key in _FLOAT_TUPLE_FIELDS:
            if getattr(self, key) is not None:
                set_(key, _coerce_tuple(key, getattr(self, key), float))
        low, high = self.domain_low, self.domain_high
        # Derived defaults; with mismatched domain lengths they stay empty and _validate names
        # domain_low / domain_high first.
        fits = len(low) == len(high) == len(self.input_names)
        if self.input_mean is None:
            set_("input_mean", tuple((lo + hi) / 2 for lo, hi in zip(low, high)) if fits else ())
        if self.input_scale is None:
            set_("input_scale", tuple((hi - lo) / 2 for lo, hi in zip(low, high)) if fits else ())
        if self.output_mean is None:
            set_("output_mean", (0.0,) * len(self.output_names))
        if self.output_scale is None:
            set_("output_scale", (1.0,) * len(self.output_names))
        _validate(self)

    @property
    def num_inputs(self) -> int:
        """D, the number of input columns."""
        return len(self.input_names)

    @property
    def num_outputs(self) -> int:
        """O, the number of output columns."""
        return len(self.output_names)

    @property
    def num_cells(self) -> tuple[int, ...]:
        """`(d,)` cells of the region grid per split dim."""
        return tuple(_cell_count(lo, hi, s) for lo, hi, s in
                     zip(self.region_low, self.region_high, self.region_size))

    @property
    def num_regions(self) -> int:
        """R, the number of regions (product of the cells per split dim)."""
        return math.prod(self.num_cells)

    @property
    def neighbours(self) -> tuple[int, ...]:
        """`(d,)` cells per split dim that the sparse form evaluates (at most the cells there are)."""
        return tuple(min(self.neighbours_per_dim, n) for n in self.num_cells)

    @property
    def num_neighbours(self) -> int:
        """P, regions evaluated per input by the sparse form (neighbours_per_dim ** d normally)."""
        return math.prod(self.neighbours)

    def to_dict(self) -> dict[str, Any]:
        """Every field as plain JSON types (tuples become lists); `from_dict` inverts it exactly."""
        return {f.name: list(v) if isinstance(v := getattr(self, f.name), tuple) else v
                for f in dataclasses.fields(self)}

    @classmethod
    def from_dict(cls, data: Mapping[str, Any]) -> IRBFNConfig:
        """Builds a config from `to_dict` output (for example read from model.json).

        Every field must be present with its JSON type; unknown keys are rejected.

        Raises:
          ModelFileError: naming the key that is missing, unknown, of the wrong type or invalid.
        """
        if not isinstance(data, Mapping):
            raise ModelFileError(f"model config must be a JSON object, got {type(data).__name__}")
        names = [f.name for f in dataclasses.fields(cls)]
        unknown = sorted(set(data) - set(names))
        if unknown:
            raise ModelFileError(f"model config has unknown key {unknown[0]!r}")
        kwargs = {}
        for key in names:
            if key not in data:
                raise ModelFileError(f"model config is missing key {key!r}")
            kwargs[key] = _checked_json_value(key, data[key])
        try:
            return cls(**kwargs)
        except (ValueError, TypeError) as exc:
            raise ModelFileError(f"model config key {exc}") from exc


def _as_str(value: Any) -> str:
    if not isinstance(value, str):
        raise TypeError(f"not a string: {value!r}")
    return value


def _coerce_scalar(key: str, value: Any, kind: Any) -> Any:
    """kind(value), or a ValueError naming the field."""
    try:
        return kind(value)
    except (TypeError, ValueError) as exc:
        raise _config_error(key, f"invalid value {value!r} ({exc})") from exc


def _coerce_tuple(key: str, value: Any, kind: Any) -> tuple:
    """A tuple of kind(v) for a sequence value, or a ValueError naming the field."""
    if isinstance(value, (str, bytes)) or not isinstance(value, (Sequence, np.ndarray)):
        raise _config_error(key, f"expected a sequence, got {value!r}")
    return tuple(_coerce_scalar(key, v, kind) for v in value)


def _is_number(v: Any) -> bool:
    return isinstance(v, (int, float)) and not isinstance(v, bool)


def _is_int(v: Any) -> bool:
    return isinstance(v, int) and not isinstance(v, bool)


def _is_str(v: Any) -> bool:
    return isinstance(v, str)


# model.json config key -> (element check, is a list, description). JSON bools are not numbers.
_JSON_KINDS = {
    **{k: (_is_number, True, "a list of numbers") for k in _FLOAT_TUPLE_FIELDS},
    **{k: (_is_str, True, "a list of strings") for k in _STR_TUPLE_FIELDS},
    **{k: (_is_int, True, "a list of integers") for k in _INT_TUPLE_FIELDS},
    **{k: (_is_int, False, "an integer") for k in _INT_FIELDS},
    **{k: (_is_str, False, "a string") for k in _STR_FIELDS},
}


def _checked_json_value(key: str, value: Any) -> Any:
    """Type-checks one model.json config value; lists become tuples."""
    check, is_list, what = _JSON_KINDS[key]
    ok = (isinstance(value, list) and all(check(v) for v in value)) if is_list else check(value)
    if not ok:
        raise ModelFileError(f"model config key {key!r} must be {what}, got {value!r}")
    return tuple(value) if is_list else value


def _cell_count(low: float, high: float, size: float) -> int:
    return int(round((high - low) / size))


def _validate(c: IRBFNConfig) -> None:
    """Checks lengths, ranges and the region grid of a coerced config; raises ValueError(key: ...)."""
    def require(ok: bool, key: str, message: str) -> None:
        if not ok:
            raise _config_error(key, message)

    n_in, n_out, n_split = len(c.input_names), len(c.output_names), len(c.split_dims)
    for key, names in (("input_names", c.input_names), ("output_names", c.output_names)):
        require(len(names) >= 1, key, "must not be empty")
        require(all(names) and len(set(names)) == len(names), key, f"must be unique and non-empty: {names}")
    lengths = {
        "domain_low": n_in, "domain_high": n_in, "input_mean": n_in, "input_scale": n_in,
        "output_mean": n_out, "output_scale": n_out,
        "region_size": n_split, "region_low": n_split, "region_high": n_split, "zeta": n_split,
    }
    for key, n in lengths.items():
        values = getattr(c, key)
        require(len(values) == n, key, f"needs {n} values, got {len(values)}")
        require(all(math.isfinite(v) for v in values), key, f"must be finite: {values}")
    require(all(lo < hi for lo, hi in zip(c.domain_low, c.domain_high)), "domain_high",
            "must be above domain_low in every input")
    for key in ("input_scale", "output_scale", "region_size", "zeta"):
        require(all(v > 0 for v in getattr(c, key)), key, f"must be positive: {getattr(c, key)}")
    require(len(set(c.split_dims)) == n_split and all(0 <= i < n_in for i in c.split_dims),
            "split_dims", f"must be distinct input indices in [0, {n_in}): {c.split_dims}")
    for j, dim in enumerate(c.split_dims):
        low, high, size = c.region_low[j], c.region_high[j], c.region_size[j]
        cells = (high - low) / size
        require(round(cells) >= 1 and abs(cells - round(cells)) <= CELL_COUNT_TOLERANCE,
                "region_size", f"(region_high - region_low) / region_size = {cells!r} for input "
                f"{c.input_names[dim]!r} is not a whole number of cells")
        tol = DOMAIN_TOLERANCE * max(1.0, abs(c.domain_low[dim]), abs(c.domain_high[dim]))
        require(low <= c.domain_low[dim] + tol and high >= c.domain_high[dim] - tol, "region_low",
                f"region grid [{low}, {high}] does not cover the domain of input {c.input_names[dim]!r}")
    require(c.centres_per_region >= 1, "centres_per_region", "must be at least 1")
    require(c.neighbours_per_dim >= 1, "neighbours_per_dim", "must be at least 1")
    require(c.kernel in KERNELS, "kernel", f"must be one of {KERNELS}, got {c.kernel!r}")
    require(c.head in HEADS, "head", f"must be one of {HEADS}, got {c.head!r}")


# ---------------------------------------------------------------------------------------------
# Parameter layout


def param_shapes(config: IRBFNConfig) -> dict[str, tuple[int, ...]]:
    """Flat tensor name -> shape of the parameters of `config` (the safetensors layout).

    Returns:
      `centres.0..D-1` and `log_widths.0..D-1`: `(R, K)`; per_region head: `weights` `(R, K, O)`,
      `bias` `(R, O)`; shared head: `weights` `(K, O)`, `bias` `(O,)`.
    """
    r, k, o = config.num_regions, config.centres_per_region, config.num_outputs
    shapes = {f"centres.{d}": (r, k) for d in range(config.num_inputs)}
    shapes.update({f"log_widths.{d}": (r, k) for d in range(config.num_inputs)})
    if config.head == "per_region":
        shapes.update(weights=(r, k, o), bias=(r, o))
    else:
        shapes.update(weights=(k, o), bias=(o,))
    return shapes


def flatten_params(params: Params) -> dict[str, Array]:
    """The params pytree as flat named tensors (`centres.0`, ..., `weights`, `bias`)."""
    flat = {}
    for group in ("centres", "log_widths"):
        flat.update({f"{group}.{d}": a for d, a in enumerate(params[group])})
    flat.update(weights=params["weights"], bias=params["bias"])
    return flat


def unflatten_params(flat: Mapping[str, Any], num_inputs: int) -> Params:
    """Inverse of `flatten_params` for `num_inputs` (D) input coordinates; values are kept as given."""
    return {
        "centres": tuple(flat[f"centres.{d}"] for d in range(num_inputs)),
        "log_widths": tuple(flat[f"log_widths.{d}"] for d in range(num_inputs)),
        "weights": flat["weights"],
        "bias": flat["bias"],
    }


def param_count(params: Params) -> int:
    """Number of scalars in the params pytree."""
    return sum(int(np.prod(np.shape(a))) for a in jax.tree.leaves(params))


def _check_params(params: Params, config: IRBFNConfig) -> None:
    """Trace-time check that `params` matches `config` (raises ValueError naming the tensor)."""
    if len(params["centres"]) != config.num_inputs or len(params["log_widths"]) != config.num_inputs:
        raise ValueError(f"params need {config.num_inputs} centre and log-width arrays")
    flat = flatten_params(params)
    for name, shape in param_shapes(config).items():
        got = tuple(np.shape(flat[name]))
        if got != shape:
            raise ValueError(f"params tensor {name!r} has shape {got}, config needs {shape}")


# ---------------------------------------------------------------------------------------------
# Geometry of the region grid (numpy constants, cast to the input dtype where used)


def _cell_bounds(config: IRBFNConfig, j: int) -> tuple[np.ndarray, np.ndarray]:
    """Lower and upper bounds `(cells_j,)` of the cells of split dim j, computed from the index
    (low + i * size) so no bound accumulates rounding or reads past the grid."""
    i = np.arange(config.num_cells[j], dtype=np.float64)
    low, size = config.region_low[j], config.region_size[j]
    return low + i * size, low + (i + 1.0) * size


def _region_strides(config: IRBFNConfig) -> np.ndarray:
    """`(d,)` row-major strides: region = sum_j cell_j * stride_j."""
    cells = config.num_cells
    return np.array([math.prod(cells[j + 1:]) for j in range(len(cells))], dtype=np.int32)


def _interval_weight(x: Array, low: Array, high: Array, zeta: float) -> Array:
    """One split dim's factor of the indicator, (tanh(z (u - x)) + 1)/2 * (tanh(z (x - l)) + 1)/2.

    Written with sigmoid(2 t) == (tanh(t) + 1) / 2 (an identity): the tanh form cancels to 0 in
    float32 once tanh(t) rounds to -1 (t < -9), the sigmoid keeps relative precision in the tails,
    which is what makes the dense and sparse forms agree to 1e-7 rather than to float32 rounding.
    """
    return jax.nn.sigmoid(2.0 * zeta * (high - x)) * jax.nn.sigmoid(2.0 * zeta * (x - low))


def _as_rows(config: IRBFNConfig, x: Any) -> tuple[Array, tuple[int, ...]]:
    """x: `(..., D)` -> `(n, D)` floating rows and the leading shape to restore."""
    x = jnp.asarray(x)
    if x.ndim < 1 or x.shape[-1] != config.num_inputs:
        raise ValueError(f"inputs must have shape (..., {config.num_inputs}), got {x.shape}")
    if not jnp.issubdtype(x.dtype, jnp.floating):
        x = x.astype(jnp.float32)
    return x.reshape(-1, config.num_inputs), x.shape[:-1]


def normalise_inputs(config: IRBFNConfig, x: Array) -> Array:
    """(x - input_mean) / input_scale. x: `(..., D)` raw inputs; returns the same shape and dtype."""
    x = jnp.asarray(x)
    return (x - jnp.asarray(config.input_mean, x.dtype)) / jnp.asarray(config.input_scale, x.dtype)


def normalise_outputs(config: IRBFNConfig, y: Array) -> Array:
    """(y - output_mean) / output_scale: the targets the network is trained on. y: `(..., O)`."""
    y = jnp.asarray(y)
    return (y - jnp.asarray(config.output_mean, y.dtype)) / jnp.asarray(config.output_scale, y.dtype)


def denormalise_outputs(config: IRBFNConfig, y_norm: Array) -> Array:
    """Inverse of `normalise_outputs`. y_norm: `(..., O)`."""
    y_norm = jnp.asarray(y_norm)
    dtype = y_norm.dtype
    return y_norm * jnp.asarray(config.output_scale, dtype) + jnp.asarray(config.output_mean, dtype)


def _rho(kernel: str, z2: Array) -> Array:
    """The radial kernel of the squared scaled distance z^2."""
    if kernel == "inverse_quadratic":
        return 1.0 / (1.0 + z2)
    return jnp.exp(-z2)


# ---------------------------------------------------------------------------------------------
# Initialisation


def init_params(
    config: IRBFNConfig,
    key: Array,
    *,
    inputs: Array | None = None,
    weight_std: float = 0.0,
    width_factor: Sequence[float] | None = None,
    dtype: Any = jnp.float32,
) -> Params:
    """Initial parameters: centres on the data, widths a multiple of the region size, a zero head.

    Centres: with `inputs`, each region takes a random sample (without replacement) of the training
    points inside its box (split dims, half-open cells; every coordinate of the point, so
    non-split dims follow the data too); regions with fewer than K points are padded with points
    drawn uniformly from the region box in the split dims and from the domain in the others.
    Without `inputs` every centre is such a uniform point. Centres are stored normalised.

    Log widths: log of width_factor[d] times the cell size in normalised units for split dims,
    times the domain half-width in normalised units for the others (the half-width alone is 0
    with the default scaling: a kernel then spans the whole unsplit range, which it has to cover
    alone). Weights: N(0, weight_std^2) (zeros by default; training solves for them). Bias: zeros.

    Args:
      config: the architecture.
      key: a `jax.random` key.
      inputs: optional `(n, D)` raw training inputs.
      weight_std: standard deviation of the initial head weights.
      width_factor: `(D,)` positive multipliers of those widths (None: all 1).
      dtype: floating dtype of every parameter.

    Returns:
      The params dict (see `param_shapes`).
    """
    r, k, n_in, n_out = config.num_regions, config.centres_per_region, config.num_inputs, config.num_outputs
    k_perm, k_box, k_weights = jax.random.split(key, 3)
    box_low = np.tile(np.asarray(config.domain_low), (r, 1))  # (R, D)
    box_high = np.tile(np.asarray(config.domain_high), (r, 1))
    cells = np.zeros((r, 0), np.int64)  # (R, d) cell indices of each region
    if config.split_dims:
        cells = np.stack(np.unravel_index(np.arange(r), config.num_cells), axis=-1)
    for j, dim in enumerate(config.split_dims):
        lows, highs = _cell_bounds(config, j)
        box_low[:, dim], box_high[:, dim] = lows[cells[:, j]], highs[cells[:, j]]
    u = jax.random.uniform(k_box, (r, k, n_in), dtype)
    raw = jnp.asarray(box_low, dtype)[:, None] + u * jnp.asarray(box_high - box_low, dtype)[:, None]

    if inputs is not None and np.shape(inputs)[0] > 0:
        points = jnp.asarray(inputs, dtype)
        if points.ndim != 2 or points.shape[1] != n_in:
            raise ValueError(f"inputs must have shape (n, {n_in}), got {points.shape}")
        n = points.shape[0]
        points = points[jax.random.permutation(k_perm, n)]  # random order within each region
        region = _region_of(config, points)  # (n,), R for points outside the grid
        order = jnp.argsort(region, stable=True)
        grouped = points[order]
        counts = jnp.bincount(region, length=r + 1)[:r]
        starts = jnp.cumsum(counts) - counts
        slot = jnp.arange(k)
        picked = grouped[jnp.minimum(starts[:, None] + slot, n - 1)]  # (R, K, D)
        raw = jnp.where((slot < counts[:, None])[..., None], picked, raw)

    centres = normalise_inputs(config, raw)
    factors = width_factors(config, width_factor)
    split = set(config.split_dims)
    log_widths = []
    for d in range(n_in):
        if d in split:
            width = config.region_size[config.split_dims.index(d)] / config.input_scale[d]
        else:
            width = (config.domain_high[d] - config.domain_low[d]) / 2 / config.input_scale[d]
        log_widths.append(jnp.full((r, k), math.log(factors[d] * width), dtype))
    head_shape = (r, k, n_out) if config.head == "per_region" else (k, n_out)
    bias_shape = (r, n_out) if config.head == "per_region" else (n_out,)
    return {
        "centres": tuple(centres[..., d] for d in range(n_in)),
        "log_widths": tuple(log_widths),
        "weights": weight_std * jax.random.normal(k_weights, head_shape, dtype),
        "bias": jnp.zeros(bias_shape, dtype),
    }


def width_factors(config: IRBFNConfig, width_factor: Sequence[float] | None) -> tuple[float, ...]:
    """`(D,)` kernel-width multipliers for `init_params` (None: all 1).

    Raises:
      ValueError: not D positive finite numbers.
    """
    if width_factor is None:
        return (1.0,) * config.num_inputs
    factors = tuple(map(float, width_factor))
    if len(factors) != config.num_inputs or not all(f > 0 and math.isfinite(f) for f in factors):
        raise ValueError(f"width_factor needs {config.num_inputs} positive numbers, got "
                         f"{width_factor!r}")
    return factors


def _region_of(config: IRBFNConfig, x: Array) -> Array:
    """x: `(n, D)` raw -> `(n,)` int32 index of the region containing x (half-open cells), or R."""
    region = jnp.zeros(x.shape[0], jnp.int32)
    inside = jnp.ones(x.shape[0], bool)
    for j, (dim, stride) in enumerate(zip(config.split_dims, _region_strides(config))):
        t = jnp.floor((x[:, dim] - config.region_low[j]) / config.region_size[j])
        inside &= (t >= 0) & (t < config.num_cells[j])
        region += jnp.clip(t, 0, config.num_cells[j] - 1).astype(jnp.int32) * int(stride)
    return jnp.where(inside, region, config.num_regions)


# ---------------------------------------------------------------------------------------------
# Dense form: every region for every input (the paper's network)


def indicator(config: IRBFNConfig, x: Array) -> Array:
    """Smooth indicators gamma of every region.

    gamma_r(x) = prod over split dims m of (tanh(zeta_m (u_rm - x_m)) + 1)/2 *
    (tanh(zeta_m (x_m - l_rm)) + 1)/2, in raw input units.

    Args:
      config: the architecture.
      x: `(..., D)` raw inputs.

    Returns:
      `(..., R)` gammas, regions numbered row-major over the split-dim cells.
    """
    x2, lead = _as_rows(config, x)
    gamma = jnp.ones((x2.shape[0], 1), x2.dtype)
    for j, dim in enumerate(config.split_dims):
        lows, highs = (jnp.asarray(b, x2.dtype) for b in _cell_bounds(config, j))
        w = _interval_weight(x2[:, dim, None], lows, highs, config.zeta[j])  # (n, cells_j)
        gamma = (gamma[:, :, None] * w[:, None, :]).reshape(x2.shape[0], -1)
    return gamma.reshape(*lead, config.num_regions)


def apply_dense(params: Params, config: IRBFNConfig, x: Array) -> Array:
    """The network evaluated over every region (cost grows with R; reference and training form).

    per_region head: y = sum_r gamma_r(x) (phi_r(x) @ W_r + b_r); shared head:
    y = (sum_r gamma_r(x) phi_r(x)) @ W + b; then de-normalised.

    Args:
      params: see `param_shapes`.
      config: the architecture.
      x: `(..., D)` raw inputs.

    Returns:
      `(..., O)` outputs in raw units.
    """
    _check_params(params, config)
    x2, lead = _as_rows(config, x)
    gamma = indicator(config, x2)  # (n, R)
    xn = normalise_inputs(config, x2)
    z2 = 0.0
    for d in range(config.num_inputs):
        inv_width = jnp.exp(-params["log_widths"][d])  # (R, K)
        z2 = z2 + jnp.square((xn[:, d, None, None] - params["centres"][d]) * inv_width)
    phi = _rho(config.kernel, z2)  # (n, R, K)
    if config.head == "per_region":
        y = jnp.einsum("nrk,rko->no", gamma[..., None] * phi, params["weights"]) + gamma @ params["bias"]
    else:
        y = jnp.einsum("nr,nrk->nk", gamma, phi) @ params["weights"] + params["bias"]
    return denormalise_outputs(config, y).reshape(*lead, config.num_outputs)


# ---------------------------------------------------------------------------------------------
# Sparse form: only the regions next to each input (serving and least-squares training)


class SparseFeatures(NamedTuple):
    """What the sparse form computes per input before the linear head.

    Attributes:
      regions: `(..., P)` int32 indices of the P neighbouring regions.
      gamma: `(..., P)` their indicators.
      phi: `(..., P, K)` their kernel features.
    """

    regions: Array
    gamma: Array
    phi: Array


def _fusion_boundary(a: Array) -> Array:
    """Identity (a rounding to a's own float format) that XLA cannot fuse across.

    Without it XLA:CPU (jax 0.10) hands the gathers, kernel and head reduction of `apply_sparse` to
    one YNNPACK fusion that materialises every gather first: 5-12 ms instead of ~2 ms for 500
    inputs with the default config. Exact in value and gradient for every float dtype.
    """
    info = jnp.finfo(a.dtype)
    return jax.lax.reduce_precision(a, exponent_bits=info.nexp, mantissa_bits=info.nmant)


def _neighbour_offsets(config: IRBFNConfig) -> np.ndarray:
    """`(P, d)` cell offsets of the neighbour block, row-major like the region numbering."""
    ranges = [range(m) for m in config.neighbours]
    return np.array(list(itertools.product(*ranges)), dtype=np.int32).reshape(-1, len(ranges))


def features_sparse(params: Params, config: IRBFNConfig, x: Array) -> SparseFeatures:
    """Region indices, indicators and kernel features of the regions nearest to each input.

    Per split dim it takes the `neighbours_per_dim` cells whose centres are nearest to x (for 2:
    the cell containing x and the neighbour on x's side of the cell centre), shifted to stay inside
    the grid. The regions left out are at least half a cell away in every split dim, where the
    indicator is below exp(-zeta * size) (3e-7 for the default x) so dropping them changes the
    output by about that relative amount. The choice switches at cell centres, so the sparse
    output has steps of that size there.

    Args:
      params: see `param_shapes`.
      config: the architecture.
      x: `(..., D)` raw inputs.

    Returns:
      `SparseFeatures` with P = `config.num_neighbours` (neighbours_per_dim ** d) regions per input.
    """
    _check_params(params, config)
    x2, lead = _as_rows(config, x)
    regions, gamma = neighbour_regions(config, x2)
    xn = normalise_inputs(config, x2)
    phi = kernel_features(params, config, regions, xn[:, None, :])
    p, k = config.num_neighbours, config.centres_per_region
    return SparseFeatures(regions.reshape(*lead, p), gamma.reshape(*lead, p), phi.reshape(*lead, p, k))


def neighbour_regions(config: IRBFNConfig, x: Array) -> tuple[Array, Array]:
    """The P regions nearest to each input and their indicators (see `features_sparse`).

    Args:
      config: the architecture.
      x: `(n, D)` raw inputs.
    Returns:
      regions `(n, P)` int32 and gamma `(n, P)`.
    """
    x2 = jnp.asarray(x)
    n = x2.shape[0]
    offsets = _neighbour_offsets(config)  # (P, d)
    strides = _region_strides(config)
    regions = jnp.zeros((n, config.num_neighbours), jnp.int32)
    gamma = jnp.ones((n, config.num_neighbours), x2.dtype)
    for j, dim in enumerate(config.split_dims):
        m, cells = config.neighbours[j], config.num_cells[j]
        t = (x2[:, dim] - config.region_low[j]) / config.region_size[j]  # position in cells
        # First of the m cells whose centres (i + 1/2) are nearest to t, kept inside the grid; the
        # clip happens in floating point so huge or non-finite inputs cannot overflow the cast.
        first = jnp.clip(jnp.floor(t + 0.5 - m / 2), 0, cells - m).astype(jnp.int32)
        cell = first[:, None] + jnp.arange(m, dtype=jnp.int32)  # (n, m)
        lows, highs = (jnp.asarray(b, x2.dtype) for b in _cell_bounds(config, j))
        # The m cells' factors once per row, then spread over the P pairs (m of the P distinct).
        weight = _interval_weight(x2[:, dim, None], lows[cell], highs[cell], config.zeta[j])
        gamma = gamma * weight[:, offsets[:, j]]
        regions = regions + cell[:, offsets[:, j]] * int(strides[j])
    return regions, gamma


def kernel_features(params: Params, config: IRBFNConfig, regions: Array, xn: Array) -> Array:
    """Kernel values rho(z) of the given regions' K centres at normalised inputs.

    Args:
      params: see `param_shapes`.
      config: the architecture.
      regions: `(...)` int region indices.
      xn: `(..., D)` normalised inputs whose leading shape broadcasts against `regions` (for
        example regions `(n, P)` with xn `(n, 1, D)`, or regions `(B, 1)` with xn `(B, M, D)`).
    Returns:
      `(..., K)` over the broadcast leading shape.
    """
    z2 = 0.0
    for d in range(config.num_inputs):
        centre = params["centres"][d].at[regions].get(mode="promise_in_bounds")  # (..., K)
        log_width = params["log_widths"][d].at[regions].get(mode="promise_in_bounds")
        z2 = z2 + jnp.square((xn[..., d, None] - centre) * jnp.exp(-log_width))
    return _fusion_boundary(_rho(config.kernel, z2))


def apply_sparse(params: Params, config: IRBFNConfig, x: Array) -> Array:
    """The network evaluated on the P nearest regions only (serving form; equals `apply_dense`
    within ~1e-6 relative for the default config).

    Args:
      params: see `param_shapes`.
      config: the architecture.
      x: `(..., D)` raw inputs.

    Returns:
      `(..., O)` outputs in raw units.
    """
    x2, lead = _as_rows(config, x)
    feats = features_sparse(params, config, x2)
    if config.head == "per_region":
        # Gather (O, n, P, K) from the (O, R, K) transpose and reduce with multiply-sum: XLA:CPU
        # runs this several times faster than an einsum over gathered (n, P, K, O) weights, whose
        # trailing O = 3 axis makes every contraction a tiny, strided one.
        weights = jnp.moveaxis(params["weights"], -1, 0).at[:, feats.regions].get(
            mode="promise_in_bounds")
        bias = params["bias"].at[feats.regions].get(mode="promise_in_bounds")  # (n, P, O)
        gamma_phi = feats.gamma[..., None] * feats.phi  # (n, P, K)
        y = (jnp.sum(gamma_phi * weights, axis=(-2, -1)).T
             + jnp.sum(feats.gamma[..., None] * bias, axis=1))
    else:
        y = jnp.einsum("np,npk->nk", feats.gamma, feats.phi) @ params["weights"] + params["bias"]
    return denormalise_outputs(config, y).reshape(*lead, config.num_outputs)


def apply_sparse_with(config: IRBFNConfig, x: Array, region_outputs: Any) -> Array:
    """`apply_sparse` with each neighbour region's head computed by `region_outputs` (for example
    the native kernel, `trajgen.native.region_outputs`); per-region heads only.

    Args:
      config: the architecture.
      x: `(..., D)` raw inputs.
      region_outputs: `(xn (n, D) normalised, regions (n, P), gamma (n, P)) -> (n, P, O)`, each
        region's head output (bias included) in normalised output units; it may give 0 where
        gamma is negligible.

    Returns:
      `(..., O)` outputs in raw units.
    """
    x2, lead = _as_rows(config, x)
    regions, gamma = neighbour_regions(config, x2)
    outputs = region_outputs(normalise_inputs(config, x2), regions, gamma)
    y = jnp.einsum("np,npo->no", gamma, outputs)
    return denormalise_outputs(config, y).reshape(*lead, config.num_outputs)


def in_domain(config: IRBFNConfig, x: Array) -> Array:
    """Whether every input lies in [domain_low, domain_high] (inclusive, DOMAIN_TOLERANCE relative).

    The bounds are cast to x's dtype first, so float32(pi/2) is inside a pi/2 bound. NaN is outside.

    Args:
      config: the architecture.
      x: `(..., D)` raw inputs.

    Returns:
      `(...,)` bool.
    """
    x2, lead = _as_rows(config, x)
    low, high = np.asarray(config.domain_low), np.asarray(config.domain_high)
    tol = DOMAIN_TOLERANCE * np.maximum(1.0, np.maximum(np.abs(low), np.abs(high)))
    inside = (x2 >= jnp.asarray(low - tol, x2.dtype)) & (x2 <= jnp.asarray(high + tol, x2.dtype))
    return jnp.all(inside, axis=-1).reshape(lead)


# ---------------------------------------------------------------------------------------------
# Flax NNX wrapper


class IRBFN(nnx.Module):
    """The same network as an NNX module: the params dict's arrays held as `nnx.Param`s.

    `module(x)` is `apply_sparse`, `module.dense(x)` is `apply_dense`, `module.params()` the dict.
    """

    def __init__(
        self,
        config: IRBFNConfig,
        *,
        rngs: nnx.Rngs | None = None,
        params: Params | None = None,
        inputs: Array | None = None,
        weight_std: float = 0.0,
        dtype: Any = jnp.float32,
    ) -> None:
        """Builds the module from `init_params` (needs `rngs`) or from an existing `params` dict.

        Args:
          config: the architecture.
          rngs: source of the `params` key for `init_params`.
          params: existing parameters (see `param_shapes`); then the other arguments are unused.
          inputs, weight_std, dtype: passed to `init_params`.
        """
        if params is None:
            if rngs is None:
                raise ValueError("IRBFN needs rngs to initialise its parameters, or params")
            params = init_params(config, rngs.params(), inputs=inputs, weight_std=weight_std, dtype=dtype)
        _check_params(params, config)
        self.config = config
        self.centres = nnx.List([nnx.Param(jnp.asarray(a)) for a in params["centres"]])
        self.log_widths = nnx.List([nnx.Param(jnp.asarray(a)) for a in params["log_widths"]])
        self.weights = nnx.Param(jnp.asarray(params["weights"]))
        self.bias = nnx.Param(jnp.asarray(params["bias"]))

    @classmethod
    def from_params(cls, config: IRBFNConfig, params: Params) -> IRBFN:
        """A module holding `params` (for example from `load_model`)."""
        return cls(config, params=params)

    def params(self) -> Params:
        """The plain params dict of the current values."""
        return {
            "centres": tuple(p[...] for p in self.centres),
            "log_widths": tuple(p[...] for p in self.log_widths),
            "weights": self.weights[...],
            "bias": self.bias[...],
        }

    def __call__(self, x: Array) -> Array:
        """`apply_sparse`. x: `(..., D)` raw inputs; returns `(..., O)`."""
        return apply_sparse(self.params(), self.config, x)

    def dense(self, x: Array) -> Array:
        """`apply_dense`. x: `(..., D)` raw inputs; returns `(..., O)`."""
        return apply_dense(self.params(), self.config, x)
