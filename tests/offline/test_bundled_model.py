"""The bundled model: loads, and `trajgen evaluate` on it meets the paper's Table II on set P."""

from __future__ import annotations

import json

from trajgen.cli import main
from trajgen.model import load_model
from trajgen.model.artifact import bundled_model_dir
from trajgen.offline.evaluate import PAPER_SET_P
from trajgen.offline.train import BUNDLED_MODEL


def test_bundled_model_is_the_documented_recipe():
    config, params, meta = load_model(bundled_model_dir())
    normalisation = ("output_mean", "output_scale")  # set from the data by training
    trained = {k: v for k, v in config.to_dict().items() if k not in normalisation}
    assert trained == {k: v for k, v in BUNDLED_MODEL.to_dict().items() if k not in normalisation}
    assert meta["lut"]["counts"]["goals"] == 3_996_993  # trained on the paper's full grid
    assert meta["training"]["seconds"] < 2 * 3600


def test_evaluate_on_the_bundled_model_beats_table_ii(tmp_path, capsys):
    assert main(["evaluate", "-o", str(tmp_path), "--set-w", "500", "--lut", str(tmp_path / "none")]) == 0
    report = json.loads((tmp_path / "report.json").read_text())
    for axis, paper in PAPER_SET_P.items():
        assert report["set_p"]["mean"][axis] <= paper, (axis, report["set_p"]["mean"])
    assert "set P mean" in capsys.readouterr().err
