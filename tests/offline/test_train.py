"""Training and evaluation end to end on a tiny LUT and a tiny model."""

from __future__ import annotations

import csv
import dataclasses
import json
import math

import numpy as np
import pytest

from trajgen.errors import InvalidRequest
from trajgen.model import irbfn, load_model
from trajgen.offline import evaluate, lut, train
from trajgen.offline.grid import grid_from_specs

TINY_GRID = train.SMOKE_GRID_SPECS
TINY_MODEL = train.SMOKE_MODEL


@pytest.fixture(scope="module")
def tiny_lut(tmp_path_factory):
    path = tmp_path_factory.mktemp("lut") / "tiny.npz"
    lut.build_lut(grid_from_specs(TINY_GRID), path, chunk_size=4096, workers=1, progress=False)
    return path


@pytest.fixture(scope="module")
def trained(tiny_lut, tmp_path_factory):
    out = tmp_path_factory.mktemp("model") / "tiny"
    config = train.TrainConfig(model=TINY_MODEL, epochs=2, batch_size=200, micro_batch=100)
    result = train.train(tiny_lut, out, config, progress=False)
    return out, result, config


def test_parameter_count_of_the_tiny_model(trained):
    _, result, _ = trained
    regions = 5 * 5 * 4
    assert result.model.num_regions == regions
    k, d, o = 12, 4, 3
    assert irbfn.param_count(result.params) == regions * (2 * d * k + k * o + o) == 13_500


def test_least_squares_fits_and_adam_runs(trained, tiny_lut):
    _, result, config = trained
    data = train.load_dataset(tiny_lut, config)
    model = train.with_output_normalisation(config.model, data.y_train)
    untrained = irbfn.init_params(model, __import__("jax").random.key(0), inputs=data.x_train)
    before = train.mse(untrained, model, data.x_train, data.y_train)  # zero heads: predicts the mean
    stages = [row["stage"] for row in result.log]
    assert stages == ["lstsq", "adam", "adam"]
    lstsq = result.log[0]
    assert lstsq["train_mse"] < 0.05 * before, (lstsq, before)
    assert lstsq["val_mse"] < 0.1 * before
    assert all(math.isfinite(row["train_mse"]) and math.isfinite(row["val_mse"]) for row in result.log)
    assert result.log[-1]["train_mse"] < before


def test_logs_plot_and_model_file(trained):
    out, result, _ = trained
    work = out.with_name(out.name + ".work")
    rows = list(csv.DictReader((work / "train_log.csv").open()))
    assert [r["stage"] for r in rows] == ["lstsq", "adam", "adam"]
    assert (work / "loss.png").read_bytes()[:8] == b"\x89PNG\r\n\x1a\n"
    config, params, meta = load_model(out)
    assert config == result.model
    for a, b in zip(__import__("jax").tree.leaves(params), __import__("jax").tree.leaves(result.params)):
        np.testing.assert_array_equal(np.asarray(a), np.asarray(b))
    assert meta["lut"]["sha256"] and meta["training"]["rows"]["train"] > 0
    assert meta["trained_domain"]["low"] == list(TINY_MODEL.domain_low)


def test_training_resumes_from_its_checkpoint(tiny_lut, tmp_path):
    config = train.TrainConfig(model=TINY_MODEL, epochs=1, batch_size=200, micro_batch=100)
    first = train.train(tiny_lut, None, config, workdir=tmp_path, progress=False)
    more = train.train(tiny_lut, None, dataclasses.replace(config, epochs=2), workdir=tmp_path,
                       progress=False)
    assert len(more.log) == 3 and more.log[:2] == first.log  # epoch 1 reused, not redone
    fresh = train.train(tiny_lut, None, dataclasses.replace(config, epochs=2),
                        workdir=tmp_path / "fresh", progress=False)
    assert fresh.log[2]["val_mse"] == pytest.approx(more.log[2]["val_mse"], rel=1e-4)


def test_loops_are_left_out_by_length_ratio(tiny_lut):
    def rows(ratio):
        data = train.load_dataset(tiny_lut, train.TrainConfig(model=TINY_MODEL, max_length_ratio=ratio))
        x, y = np.concatenate([data.x_train, data.x_val]), np.concatenate([data.y_train, data.y_val])
        return y[:, 2] / np.hypot(x[:, 0], x[:, 1])  # arc_length / straight distance

    everything, short = rows(None), rows(1.05)
    assert everything.max() > 1.05 and short.max() <= 1.05
    assert len(short) == int((everything <= 1.05).sum())


def test_bad_training_settings_are_rejected(tiny_lut):
    with pytest.raises(InvalidRequest, match="batch_size"):
        train.train(tiny_lut, None, train.TrainConfig(model=TINY_MODEL, batch_size=300,
                                                     micro_batch=200))
    with pytest.raises(InvalidRequest, match="validation_fraction"):
        train.train(tiny_lut, None, train.TrainConfig(model=TINY_MODEL, validation_fraction=1.5))
    with pytest.raises(InvalidRequest, match="width_factor"):
        train.train(tiny_lut, None, train.TrainConfig(model=TINY_MODEL, width_factor=(1.0, 2.0)))


def test_evaluate_writes_its_report(trained, tmp_path, tiny_lut):
    out, result, _ = trained
    config, params, meta = load_model(out)
    report = evaluate.evaluate(config, params, meta, tmp_path, lut_path=tiny_lut, set_w_size=40)
    assert report["set_p"]["goals"] == 500 and report["set_w"]["goals"] == 40
    for name in ("report.json", "report.md", "fig3.png", "error_heatmap.png"):
        assert (tmp_path / name).stat().st_size > 0
    assert json.loads((tmp_path / "report.json").read_text())["set_w"]["mean"]["x"] >= 0
    assert "Set P" in (tmp_path / "report.md").read_text()
    bound = report["bound"]
    assert all(v > 0 for v in bound["lipschitz"].values()) and bound["samples"] > 0
    # inside its small domain the tiny model lands within centimetres (an untrained one: metres)
    inside = evaluate.endpoint_errors(config, params, np.array([[3.0, 0.5, 0.1, 0.0, 0.0]]))
    assert inside.max() < 0.15


def test_set_p_is_the_papers():
    goals = evaluate.set_p()
    assert goals.shape == (500, 5)
    assert goals[:, 0].min() == 2 and goals[:, 0].max() == 6
    assert goals[:, 1].min() == -4 and goals[:, 1].max() == 4
    assert np.allclose(sorted(set(goals[:, 2])), np.linspace(-0.3, 0.3, 5))
    assert not goals[:, 3:].any()
