"""The IRBFN model: architecture, pure init/apply functions, NNX wrapper and model files."""

from trajgen.model.artifact import load_model, save_model
from trajgen.model.irbfn import (
    IRBFN,
    IRBFNConfig,
    SparseFeatures,
    apply_dense,
    apply_sparse,
    features_sparse,
    in_domain,
    indicator,
    init_params,
    param_count,
    param_shapes,
)

__all__ = [
    "IRBFN",
    "IRBFNConfig",
    "SparseFeatures",
    "apply_dense",
    "apply_sparse",
    "features_sparse",
    "in_domain",
    "indicator",
    "init_params",
    "load_model",
    "param_count",
    "param_shapes",
    "save_model",
]
