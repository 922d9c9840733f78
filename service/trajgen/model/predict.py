"""From network outputs to trajectory parameters: the glue between the IRBFN and the geometry."""

from __future__ import annotations

import functools

import jax
import jax.numpy as jnp
from jax.custom_derivatives import SymbolicZero

from trajgen import native
from trajgen.limits import GOAL_COLUMNS, PARAM_COLUMNS
from trajgen.model import irbfn

Array = jax.Array


def model_inputs(config: irbfn.IRBFNConfig, goals: Array) -> Array:
    """The network's input columns of each goal. goals: `(n, 5)` -> `(n, D)`."""
    return goals[:, jnp.array([GOAL_COLUMNS.index(name) for name in config.input_names])]


def native_unsupported(config: irbfn.IRBFNConfig) -> str | None:
    """Why the native kernel cannot evaluate this architecture, or None: it computes per-region
    heads of inverse quadratic kernels (the paper's, and the bundled model's)."""
    if config.head != "per_region":
        return f"it covers per-region heads only, not {config.head!r}"
    if config.kernel != "inverse_quadratic":
        return f"it covers the inverse quadratic kernel only, not {config.kernel!r}"
    return None


def serving_weights(config: irbfn.IRBFNConfig, params: irbfn.Params, *, use_native: bool
                    ) -> irbfn.Params | native.NetTables:
    """What `predict_params` takes: the params dict (pure JAX) or the native kernel's tables.

    Raises:
      ValueError: use_native for an architecture the kernel does not cover.
    """
    if not use_native:
        return params
    why_not = native_unsupported(config)
    if why_not is not None:
        raise ValueError(f"the native kernel cannot serve this model: {why_not}")
    return native.net_tables(params)


def net_layout(config: irbfn.IRBFNConfig) -> native.NetLayout:
    """config's columns, grid and normalisation, as `native.goal_params` takes them."""
    sources = []
    for name in PARAM_COLUMNS:
        if name in config.output_names:
            sources.append(config.output_names.index(name))
        else:  # from the goal: kappa0, and kappa3 = kappa_f
            sources.append(-1 - GOAL_COLUMNS.index({"kappa0": "kappa0", "kappa3": "kappa_f"}[name]))
    return native.NetLayout(
        input_columns=tuple(GOAL_COLUMNS.index(name) for name in config.input_names),
        param_sources=tuple(sources), split_dims=tuple(config.split_dims),
        num_cells=tuple(config.num_cells), neighbours=tuple(config.neighbours),
        region_low=tuple(config.region_low), region_size=tuple(config.region_size),
        zeta=tuple(config.zeta), input_mean=tuple(config.input_mean),
        input_scale=tuple(config.input_scale), output_mean=tuple(config.output_mean),
        output_scale=tuple(config.output_scale))


def _params_from(config: irbfn.IRBFNConfig, goals: Array, outputs: Array) -> Array:
    """`(n, 5)` params: the network's outputs `(n, O)`, the boundary curvatures from the goals."""
    outputs = outputs.astype(goals.dtype)
    columns = {"kappa0": goals[:, 3], "kappa3": goals[:, 4]}
    for i, name in enumerate(config.output_names):
        columns[name] = outputs[:, i]
    return jnp.stack([columns[name] for name in PARAM_COLUMNS], axis=-1)


def _composed_params(config: irbfn.IRBFNConfig, tables: native.NetTables, goals: Array) -> Array:
    """`native_params` as a composition: JAX neighbour regions, sums and columns around the
    native pair kernel, whose derivatives are the kernel's (`native.region_outputs`)."""
    outputs = irbfn.apply_sparse_with(
        config, model_inputs(config, goals),
        lambda xn, regions, gamma: native.region_outputs(xn, regions, gamma, tables))
    return _params_from(config, goals, outputs)


@functools.partial(jax.custom_jvp, nondiff_argnums=(0,))
def native_params(config: irbfn.IRBFNConfig, tables: native.NetTables, goals: Array) -> Array:
    """`predict_params` on the native kernels. goals: `(n, 5)` -> `(n, 5)` params.

    The value is one kernel call (`native.goal_params`). A derivative, and the value returned
    beside it, come from `_composed_params`, the same function written as JAX around the pair
    kernel (the two agree to rounding), so Jacobians are exact derivatives of the values they
    come with.
    """
    return native.goal_params(goals, tables, net_layout(config))


@functools.partial(native_params.defjvp, symbolic_zeros=True)
def _native_params_jvp(config, primals, tangents):
    tables, goals = primals
    d_tables, d_goals = tangents
    native.require_zero_tangents(d_tables, "goals")  # train with irbfn.apply_sparse
    if isinstance(d_goals, SymbolicZero):
        out = _composed_params(config, tables, goals)
        return out, jnp.zeros_like(out)
    return jax.jvp(functools.partial(_composed_params, config, tables), (goals,), (d_goals,))


def predict_params(config: irbfn.IRBFNConfig, params: irbfn.Params | native.NetTables,
                   goals: Array) -> Array:
    """Trajectory parameters predicted for goals (sparse form).

    The boundary curvatures come from the goal (kappa0, and kappa3 = kappa_f) unless the model
    predicts them; the other parameters come from the network.

    Args:
      params: the params dict (`irbfn.apply_sparse`), or `native.NetTables` (the native kernels,
        `native_params`; see `serving_weights`).
      goals: `(n, 5)` rows (x, y, theta, kappa0, kappa_f).
    Returns:
      `(n, 5)` (kappa0, kappa1, kappa2, kappa3, arc_length), the dtype of `goals`.
    """
    if isinstance(params, native.NetTables):
        return native_params(config, params, goals)
    return _params_from(config, goals, irbfn.apply_sparse(params, config, model_inputs(config, goals)))
