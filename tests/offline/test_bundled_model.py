"""The bundled model: loads, is what `trajgen train` makes by default, and `trajgen evaluate` on it
is ten times better than the paper's Table II on set P (the model issue's target)."""

from __future__ import annotations

import json

from trajgen.cli import main
from trajgen.model import load_model
from trajgen.model.artifact import bundled_model_dir
from trajgen.offline.evaluate import PAPER_SET_P
from trajgen.offline.train import BUNDLED_MODEL, default_train_config


def test_bundled_model_is_the_documented_recipe():
    config, params, meta = load_model(bundled_model_dir())
    normalisation = ("output_mean", "output_scale")  # set from the data by training
    trained = {k: v for k, v in config.to_dict().items() if k not in normalisation}
    assert trained == {k: v for k, v in BUNDLED_MODEL.to_dict().items() if k not in normalisation}
    assert meta["lut"]["counts"]["goals"] == 3_996_993  # trained on the paper's full grid
    assert meta["training"]["seconds"] < 2 * 3600
    recorded = meta["training"]["config"]
    defaults = default_train_config().to_dict()
    for key in ("width_factor", "ridge", "max_length_ratio", "epochs", "feasible_only", "seed"):
        assert recorded[key] == (list(defaults[key]) if isinstance(defaults[key], tuple)
                                 else defaults[key]), key


def test_evaluate_on_the_bundled_model_is_ten_times_better_than_table_ii(tmp_path, capsys):
    assert main(["evaluate", "-o", str(tmp_path), "--set-w", "500", "--lut", str(tmp_path / "none")]) == 0
    report = json.loads((tmp_path / "report.json").read_text())
    for axis, paper in PAPER_SET_P.items():
        assert report["set_p"]["mean"][axis] <= paper / 10, (axis, report["set_p"]["mean"])
    assert "set P mean" in capsys.readouterr().err


def test_dense_and_sparse_forms_agree_on_the_bundled_model_in_float64():
    """The sparse form drops regions whose indicator is below ~3e-7; with the bundled heads that
    changes the outputs by < 1e-5 relative. (In float32 both forms round at ~1e-3 where the wide
    kernels' heads have large weights; docs/accuracy.md.)"""
    import jax
    import jax.numpy as jnp
    import numpy as np

    from trajgen.model import irbfn

    config, params, _ = load_model(bundled_model_dir())
    rng = np.random.default_rng(5)
    low, high = np.array(config.domain_low), np.array(config.domain_high)
    inputs = rng.uniform(low, high, (300, 4))
    corners = rng.integers(0, 2, (60, 4))
    inputs[:60] = np.where(corners, high, low)  # corners of the domain
    inputs[60:120, 0] = rng.choice([low[0], high[0]], 60)  # faces
    with jax.enable_x64(True):
        p64 = jax.tree.map(lambda a: jnp.asarray(np.asarray(a), jnp.float64), params)
        dense = jax.jit(lambda x: irbfn.apply_dense(p64, config, x))
        for chunk in np.array_split(inputs, 6):
            x = jnp.asarray(chunk)
            d, s = np.asarray(dense(x)), np.asarray(irbfn.apply_sparse(p64, config, x))
            assert np.all(np.abs(d - s) <= 1e-5 * np.maximum(np.abs(d), 1.0))
