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
