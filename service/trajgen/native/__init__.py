"""CPU kernels for the serving path, as XLA custom calls, with exact forward-mode derivatives.

Two functions of the serving path run poorly under XLA:CPU: the sparse IRBFN, whose lowering gathers
every neighbour region's tables into new arrays, and the sampled states, whose cumulative sum over
a short axis becomes a reduce-window. `kernels.cc` computes both in plain loops, built by setup.py
into `_kernels*.so` and registered here with `jax.ffi`. The pure-JAX functions stay the definition:
`irbfn.apply_sparse` and `spiral.sample_states`; tests/native checks that these agree with them,
values and Jacobians, in float32 and float64.

The network has two forms. `region_outputs` is the per-region head of each (row, neighbour) pair,
with JAX choosing the neighbours and summing around it; `goal_params` is the whole of it, from
goal rows to trajectory parameters, in one call. Likewise `plan_checks` is `sample_states` with the
plan's endpoint error, convergence and feasibility (`spiral.is_feasible`) computed in the same
call. (On the CPU every XLA operation around a kernel is a step of its own, and for 500 rows the
steps around the network cost about as much as its kernel.)

The functions are jittable, and all but `plan_checks` (which takes whole batches) vmappable. The
Jacobians of `region_outputs` and `sample_states` come from the kernels (a second handler that
also returns d outputs / d inputs), wrapped in `jax.custom_jvp`, so `jax.jvp`, `jax.jacfwd`,
`jax.vjp` and `jax.grad` with respect to the inputs work; `goal_params` and `plan_checks` compute
values only (`trajgen.model.predict.native_params` differentiates the first through
`region_outputs`; the planner uses the second without Jacobians). The tables (the network's
weights, the quadrature nodes) are constants here: differentiating with respect to them raises,
and training uses `irbfn.apply_sparse`.

`available()` says whether the library was built and loaded; without it (no C++ compiler when the
package was installed, or a backend other than the CPU) the planner uses the pure-JAX functions.
"""

from __future__ import annotations

import ctypes
import functools
import importlib.machinery
from pathlib import Path
from typing import Any, NamedTuple

import jax
import jax.numpy as jnp
import numpy as np
from jax.custom_derivatives import SymbolicZero

from trajgen.core import spiral, trig

Array = jax.Array

_TARGETS = {
    # (kernel, with jacobian, dtype) -> FFI target name, the C symbol in kernels.cc
    ("irbfn", False, np.dtype(np.float32)): "TrajgenIrbfnF32",
    ("irbfn", False, np.dtype(np.float64)): "TrajgenIrbfnF64",
    ("irbfn", True, np.dtype(np.float32)): "TrajgenIrbfnJacF32",
    ("irbfn", True, np.dtype(np.float64)): "TrajgenIrbfnJacF64",
    ("goal_params", False, np.dtype(np.float32)): "TrajgenGoalParamsF32",
    ("goal_params", False, np.dtype(np.float64)): "TrajgenGoalParamsF64",
    ("spiral", False, np.dtype(np.float32)): "TrajgenSpiralF32",
    ("spiral", False, np.dtype(np.float64)): "TrajgenSpiralF64",
    ("spiral", True, np.dtype(np.float32)): "TrajgenSpiralJacF32",
    ("spiral", True, np.dtype(np.float64)): "TrajgenSpiralJacF64",
    ("spiral_chained", True, np.dtype(np.float32)): "TrajgenSpiralChainedF32",
    ("spiral_chained", True, np.dtype(np.float64)): "TrajgenSpiralChainedF64",
    ("plan_checks", False, np.dtype(np.float32)): "TrajgenPlanChecksF32",
    ("plan_checks", False, np.dtype(np.float64)): "TrajgenPlanChecksF64",
}
_ABI = 6  # kernels.cc's trajgen_native_abi()


def library_path() -> Path | None:
    """The built kernel library next to this file, or None when it was not built."""
    here = Path(__file__).resolve().parent
    for suffix in importlib.machinery.EXTENSION_SUFFIXES:
        candidate = here / f"_kernels{suffix}"
        if candidate.is_file():
            return candidate
    return None


@functools.cache
def _load() -> str | None:
    """Loads and registers the kernels once; returns None on success, else why they are missing."""
    path = library_path()
    if path is None:
        return "the kernel library was not built (setup.py needs a C++ compiler at install time)"
    try:
        lib = ctypes.CDLL(str(path))
        if lib.trajgen_native_abi() != _ABI:
            return f"{path.name} is from another version of trajgen (reinstall the package)"
        for name in _TARGETS.values():
            jax.ffi.register_ffi_target(name, jax.ffi.pycapsule(getattr(lib, name)), platform="cpu")
    except (OSError, AttributeError) as exc:
        return f"{path.name} could not be loaded: {exc}"
    return None


def available() -> bool:
    """Whether the kernels are built and registered (they run on the CPU backend only)."""
    return _load() is None


def unavailable_reason() -> str | None:
    """Why `available()` is False, or None."""
    return _load()


def _target(kernel: str, jacobian: bool, dtype: Any) -> str:
    """The FFI target of a kernel for dtype. Raises RuntimeError (not loaded), ValueError (dtype)."""
    reason = _load()
    if reason is not None:
        raise RuntimeError(f"trajgen's native kernels are unavailable: {reason}")
    target = _TARGETS.get((kernel, jacobian, np.dtype(dtype)))
    if target is None:
        raise ValueError(f"trajgen's native kernels take float32 or float64, got {np.dtype(dtype)}")
    return target


def _call(target: str, results: list[jax.ShapeDtypeStruct], *args, **attrs):
    """The kernel's outputs: results[0] alone, or all of them for a Jacobian target."""
    single = len(results) == 1
    fn = jax.ffi.ffi_call(target, results[0] if single else results, vmap_method="expand_dims")
    return fn(*args, **attrs)


def require_zero_tangents(tangents: Any, what: str) -> None:
    """Raise NotImplementedError unless every leaf of the tangent tree `tangents` (of the tables)
    is a symbolic zero: the kernels differentiate with respect to `what` only."""
    leaves = jax.tree.leaves(tangents, is_leaf=lambda t: isinstance(t, SymbolicZero))
    if any(not isinstance(t, SymbolicZero) for t in leaves):
        raise NotImplementedError(f"trajgen.native differentiates with respect to the {what} "
                                  "only; use the pure-JAX function to differentiate the rest")


# ---------------------------------------------------------------------------------------------
# Sparse IRBFN


class NetTables(NamedTuple):
    """The sparse IRBFN's weights in the kernel's layout (centres along the last axis).

    Attributes:
      scaled_centres: `(R, D, K)` centre times inverse width, so that the kernel's scaled
        offset (x - centre) * inv_width is x * inv_width - scaled_centre (one fused multiply-add).
      inv_widths: `(R, D, K)` exp(-log_width).
      weights: `(R, O, K)` the per-region linear heads.
      bias: `(R, O)`.
    """

    scaled_centres: Array
    inv_widths: Array
    weights: Array
    bias: Array


# The kernel sums centres in blocks of this many (kernels.cc, kCentreBlock): `net_tables` pads
# each region's centres to a multiple of it with centres of weight 0, which add exactly 0.
CENTRE_BLOCK = 8


def net_tables(params: dict[str, Any]) -> NetTables:
    """`NetTables` from an IRBFN params dict with per-region heads (`irbfn.param_shapes`), the
    centres padded to a multiple of `CENTRE_BLOCK` (centre 0, inverse width 0, weight 0)."""
    k = np.shape(params["centres"][0])[-1]
    pad = [(0, 0), (0, 0), (0, -k % CENTRE_BLOCK)]
    centres = jnp.stack([jnp.asarray(c) for c in params["centres"]], axis=1)
    inv_widths = jnp.stack([jnp.exp(-jnp.asarray(w)) for w in params["log_widths"]], axis=1)
    return NetTables(
        scaled_centres=jnp.pad(centres * inv_widths, pad),
        inv_widths=jnp.pad(inv_widths, pad),
        weights=jnp.pad(jnp.moveaxis(jnp.asarray(params["weights"]), -1, 1), pad),
        bias=jnp.asarray(params["bias"]),
    )


def skip_below(dtype: Any) -> float:
    """Pairs with gamma below this fraction of their row's largest gamma are not evaluated: half
    an ulp of 1 in dtype (float32 6e-8, float64 1.1e-16)."""
    return float(np.finfo(dtype).eps) / 2


def _net_attrs(tables: NetTables, regions: Array, dtype: Any) -> dict[str, Any]:
    num_regions, inputs, centres = tables.scaled_centres.shape[-3:]
    return {"inputs": np.int64(inputs), "outputs": np.int64(tables.bias.shape[-1]),
            "centres_per_region": np.int64(centres), "num_regions": np.int64(num_regions),
            "regions_per_row": np.int64(regions.shape[-1]),
            "skip_below": np.float64(skip_below(dtype))}


def _net(jacobian: bool, xn: Array, regions: Array, gamma: Array, tables: NetTables):
    target = _target("irbfn", jacobian, xn.dtype)
    (n, inputs), p, outputs = xn.shape, regions.shape[-1], tables.bias.shape[-1]
    results = [jax.ShapeDtypeStruct((n, p, outputs), xn.dtype),
               jax.ShapeDtypeStruct((n, p, outputs, inputs), xn.dtype)][: 2 if jacobian else 1]
    tables = NetTables(*(jnp.asarray(t, xn.dtype) for t in tables))
    return _call(target, results, xn, regions.astype(jnp.int32),
                 jnp.asarray(gamma, xn.dtype), *tables, **_net_attrs(tables, regions, xn.dtype))


@jax.custom_jvp
def region_outputs(xn: Array, regions: Array, gamma: Array, tables: NetTables) -> Array:
    """Each neighbour region's head output at normalised inputs (bias included).

    `irbfn.apply_sparse` is sum_p gamma[n, p] * region_outputs(...)[n, p], denormalised. A pair
    whose gamma is below `skip_below(dtype)` of its row's largest is not evaluated and gives 0:
    its term is below half an ulp of the largest term (about half the pairs of a typical input).

    Args:
      xn: `(n, D)` normalised inputs, float32 or float64.
      regions: `(n, P)` int region indices (`irbfn.neighbour_regions`).
      gamma: `(n, P)` their indicators (only which pairs to skip; not differentiated: the choice
        is piecewise constant).
      tables: `NetTables` (cast to xn's dtype).
    Returns:
      `(n, P, O)` in xn's dtype.
    """
    return _net(False, xn, regions, gamma, tables)


@functools.partial(region_outputs.defjvp, symbolic_zeros=True)
def _region_outputs_jvp(primals, tangents):
    xn, regions, gamma, tables = primals
    d_xn, _, _, d_tables = tangents
    require_zero_tangents(d_tables, "inputs of the network")
    out, jac = _net(True, xn, regions, gamma, tables)
    if isinstance(d_xn, SymbolicZero):
        return out, jnp.zeros_like(out)
    return out, jnp.einsum("npod,nd->npo", jac, d_xn)


class NetLayout(NamedTuple):
    """Where a sparse IRBFN's inputs come from and its outputs go, its region grid and its
    normalisation (hashable: a static argument).

    `input_columns[d]`: the goal column of network input d. `param_sources[q]`: parameter column
    q is network output `param_sources[q]` when that is >= 0, else goal column
    `-1 - param_sources[q]`. Per split dim j (input `split_dims[j]`): `num_cells`, `neighbours`
    (m nearest cells taken), `region_low`, `region_size` and `zeta` as in `irbfn.IRBFNConfig`;
    per input the `input_mean` / `input_scale`, per output the `output_mean` / `output_scale`.
    """

    input_columns: tuple[int, ...]
    param_sources: tuple[int, ...]
    split_dims: tuple[int, ...]
    num_cells: tuple[int, ...]
    neighbours: tuple[int, ...]
    region_low: tuple[float, ...]
    region_size: tuple[float, ...]
    zeta: tuple[float, ...]
    input_mean: tuple[float, ...]
    input_scale: tuple[float, ...]
    output_mean: tuple[float, ...]
    output_scale: tuple[float, ...]


_INT_LAYOUT_FIELDS = ("input_columns", "param_sources", "split_dims", "num_cells", "neighbours")


def goal_params(goals: Array, tables: NetTables, layout: NetLayout) -> Array:
    """Trajectory parameters from goal rows in one kernel call: the sparse IRBFN (what
    `irbfn.apply_sparse_with` computes with `region_outputs`, the neighbour regions, indicators
    and sums included) and the parameter columns (`layout.param_sources`). Values only:
    `trajgen.model.predict` gives it the derivatives of the same composition in JAX.

    Args:
      goals: `(n, G)` rows, float32 or float64.
      tables: `NetTables` (cast to goals' dtype).
      layout: `NetLayout`.
    Returns:
      `(n, len(layout.param_sources))` in goals' dtype.
    """
    target = _target("goal_params", False, goals.dtype)
    tables = NetTables(*(jnp.asarray(t, goals.dtype) for t in tables))
    attrs = {name: np.asarray(value, np.int64 if name in _INT_LAYOUT_FIELDS else np.float64)
             for name, value in layout._asdict().items()}
    result = jax.ShapeDtypeStruct((*goals.shape[:-1], len(layout.param_sources)), goals.dtype)
    return _call(target, [result], goals, *tables, goal_width=np.int64(goals.shape[-1]),
                 centres_per_region=np.int64(tables.scaled_centres.shape[-1]),
                 skip_below=np.float64(skip_below(goals.dtype)), **attrs)


# ---------------------------------------------------------------------------------------------
# Sampled states


@functools.cache
def _sampling_tables(num_samples: int) -> tuple[np.ndarray, ...]:
    """float64 (heading at the gap nodes (4, G), node weights (G,), heading (4, S) and curvature
    (4, S) bases at the samples, u at the samples (S,)) and the nodes per gap; from `spiral`."""
    nodes, weights, per_gap = spiral.gap_nodes(num_samples)
    u = np.linspace(0.0, 1.0, num_samples)
    heading_nodes = spiral.HEADING_BASIS @ (nodes.ravel()[None, :] ** np.arange(5)[:, None])
    heading_samples = spiral.HEADING_BASIS @ (u[None, :] ** np.arange(5)[:, None])
    curvature_samples = spiral.CURVATURE_BASIS @ (u[None, :] ** np.arange(4)[:, None])
    return heading_nodes, weights.ravel(), heading_samples, curvature_samples, u, per_gap


def _trig_attrs(dtype: Any) -> dict[str, np.ndarray]:
    half_pi, sin_series, cos_series = trig.reduction_constants(dtype)
    return {"half_pi": np.asarray(half_pi, np.float64),
            "sin_series": np.asarray(sin_series, np.float64),
            "cos_series": np.asarray(cos_series, np.float64)}


def _states(jacobian: bool, params: Array, num_samples: int, chain: Array | None = None):
    if num_samples < 2:
        raise ValueError(f"num_samples must be at least 2, got {num_samples}")
    lead, dtype = params.shape[:-1], params.dtype
    target = _target("spiral" if chain is None else "spiral_chained", jacobian, dtype)
    *tables, per_gap = _sampling_tables(num_samples)
    results = [jax.ShapeDtypeStruct((*lead, num_samples, 5), dtype),
               jax.ShapeDtypeStruct((*lead, num_samples, 4, 5), dtype)][: 2 if jacobian else 1]
    chained = () if chain is None else (chain.astype(dtype),)
    return _call(target, results, params, *chained,
                 *(jnp.asarray(t, dtype) for t in tables),
                 samples=np.int64(num_samples), per_gap=np.int64(per_gap), **_trig_attrs(dtype))


@functools.partial(jax.custom_jvp, nondiff_argnums=(1,))
def sample_states(params: Array, num_samples: int) -> Array:
    """`spiral.sample_states` for any leading shape: the same nodes, sums and sin/cos.

    Args:
      params: `(..., 5)` float32 or float64.
      num_samples: static int >= 2 (else ValueError).
    Returns:
      `(..., num_samples, 5)` rows (s, x, y, theta, kappa).
    """
    return _states(False, params, num_samples)


@sample_states.defjvp
def _sample_states_jvp(num_samples: int, primals, tangents):
    (params,), (d_params,) = primals, tangents
    states, jac = _states(True, params, num_samples)  # jac (..., S, 4, 5): x, y, theta, kappa
    u = jnp.asarray(_sampling_tables(num_samples)[4], params.dtype)
    d_s = u * d_params[..., 4:5]  # s = sf * u
    d_rest = jnp.einsum("...src,...c->...sr", jac, d_params)
    return states, jnp.concatenate([d_s[..., None], d_rest], axis=-1)


def sample_states_and_jacobian(params: Array, num_samples: int, chain: Array | None = None
                               ) -> tuple[Array, Array]:
    """The states and d (x, y, theta, kappa) / d params from one kernel call (values only).

    With `chain`, d params / d z of some z (the planner's: the goal), the jacobian returned is
    d (x, y, theta, kappa) / d z = d states / d params . chain, computed in the kernel as it
    writes (the product `planner.chain_jacobians` computes in JAX), without the intermediate.

    Args:
      params: `(..., 5)`; num_samples: static int >= 2.
      chain: None, or `(..., 5, 5)` with params' leading shape (else ValueError).
    Returns:
      states `(..., S, 5)` and jacobian `(..., S, 4, 5)`: columns k0, k1, k2, k3, arc_length,
      or with chain the columns of z.
    """
    if chain is not None and chain.shape != (*params.shape[:-1], 5, 5):
        raise ValueError(f"chain must have shape {(*params.shape[:-1], 5, 5)} for params of "
                         f"shape {params.shape}, got {chain.shape}")
    return _states(True, params, num_samples, chain)


# ---------------------------------------------------------------------------------------------
# The checks of a plan


def plan_checks(params: Array, goals: Array, limit: Array, num_samples: int,
                tolerance: float) -> tuple[Array, Array, Array, Array]:
    """A plan's states and checks from one kernel call: `sample_states`, then the endpoint error,
    convergence and feasibility as the planner computes them in JAX (`spiral.is_feasible`).
    Values only (no derivatives).

    Args:
      params: `(n, 5)` float32 or float64.
      goals: `(n, G)` rows whose first three columns are the goal's x, y, theta.
      limit: `()` the largest feasible |kappa| (`spiral.curvature_limit`), params' dtype.
      num_samples: static int >= 2.
      tolerance: converged means max(endpoint_error) <= tolerance.
    Returns:
      states `(n, S, 5)`, endpoint_error `(n, 3)`, feasible `(n,)` bool, converged `(n,)` bool.
    """
    if num_samples < 2:
        raise ValueError(f"num_samples must be at least 2, got {num_samples}")
    n, dtype = params.shape[0], params.dtype
    *tables, per_gap = _sampling_tables(num_samples)
    results = [jax.ShapeDtypeStruct((n, num_samples, 5), dtype),
               jax.ShapeDtypeStruct((n, 3), dtype), jax.ShapeDtypeStruct((n,), jnp.bool_),
               jax.ShapeDtypeStruct((n,), jnp.bool_)]
    return _call(_target("plan_checks", False, dtype), results, params, goals.astype(dtype),
                 jnp.reshape(limit, (1,)).astype(dtype),
                 *(jnp.asarray(t, dtype) for t in tables), samples=np.int64(num_samples),
                 per_gap=np.int64(per_gap),
                 curvature_basis=np.asarray(spiral.CURVATURE_BASIS, np.float64).ravel(),
                 tolerance=np.float64(tolerance), **_trig_attrs(dtype))


__all__ = ["NetLayout", "NetTables", "available", "goal_params", "library_path", "net_tables",
           "plan_checks", "region_outputs", "require_zero_tangents", "sample_states",
           "sample_states_and_jacobian", "unavailable_reason"]
