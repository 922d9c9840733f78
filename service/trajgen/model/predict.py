"""From network outputs to trajectory parameters: the glue between the IRBFN and the geometry."""

from __future__ import annotations

import jax
import jax.numpy as jnp

from trajgen.limits import GOAL_COLUMNS, PARAM_COLUMNS
from trajgen.model import irbfn

Array = jax.Array


def model_inputs(config: irbfn.IRBFNConfig, goals: Array) -> Array:
    """The network's input columns of each goal. goals: `(n, 5)` -> `(n, D)`."""
    return goals[:, jnp.array([GOAL_COLUMNS.index(name) for name in config.input_names])]


def predict_params(config: irbfn.IRBFNConfig, params: irbfn.Params, goals: Array) -> Array:
    """Trajectory parameters predicted for goals (sparse form).

    The boundary curvatures come from the goal (kappa0, and kappa3 = kappa_f) unless the model
    predicts them; the other parameters come from the network.

    Args:
      goals: `(n, 5)` rows (x, y, theta, kappa0, kappa_f).
    Returns:
      `(n, 5)` (kappa0, kappa1, kappa2, kappa3, arc_length), the dtype of `goals`.
    """
    outputs = irbfn.apply_sparse(params, config, model_inputs(config, goals)).astype(goals.dtype)
    columns = {"kappa0": goals[:, 3], "kappa3": goals[:, 4]}
    for i, name in enumerate(config.output_names):
        columns[name] = outputs[:, i]
    return jnp.stack([columns[name] for name in PARAM_COLUMNS], axis=-1)
