"""From network outputs to trajectory parameters: the glue between the IRBFN and the geometry."""

from __future__ import annotations

import jax
import jax.numpy as jnp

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


def predict_params(config: irbfn.IRBFNConfig, params: irbfn.Params | native.NetTables,
                   goals: Array) -> Array:
    """Trajectory parameters predicted for goals (sparse form).

    The boundary curvatures come from the goal (kappa0, and kappa3 = kappa_f) unless the model
    predicts them; the other parameters come from the network.

    Args:
      params: the params dict (`irbfn.apply_sparse`), or `native.NetTables` (the native kernel,
        `irbfn.apply_sparse_with`; see `serving_weights`).
      goals: `(n, 5)` rows (x, y, theta, kappa0, kappa_f).
    Returns:
      `(n, 5)` (kappa0, kappa1, kappa2, kappa3, arc_length), the dtype of `goals`.
    """
    inputs = model_inputs(config, goals)
    if isinstance(params, native.NetTables):
        outputs = irbfn.apply_sparse_with(
            config, inputs, lambda xn, regions, gamma: native.region_outputs(xn, regions, gamma, params))
    else:
        outputs = irbfn.apply_sparse(params, config, inputs)
    outputs = outputs.astype(goals.dtype)
    columns = {"kappa0": goals[:, 3], "kappa3": goals[:, 4]}
    for i, name in enumerate(config.output_names):
        columns[name] = outputs[:, i]
    return jnp.stack([columns[name] for name in PARAM_COLUMNS], axis=-1)
