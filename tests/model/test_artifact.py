"""Model files: bit-exact save/load round trip and every kind of damage rejected with ModelFileError."""

from __future__ import annotations

import hashlib
import json
import shutil
from pathlib import Path

import jax
import jax.numpy as jnp
import numpy as np
import pytest
import safetensors.numpy

from trajgen.errors import ModelFileError
from trajgen.model.artifact import FORMAT, FORMAT_VERSION, MODEL_FILE, WEIGHTS_FILE, load_model, save_model
from trajgen.model.irbfn import IRBFNConfig, flatten_params, init_params

METADATA = {"trained_domain": {"low": [1, -6, -1.5708, -1], "high": [10, 6, 1.5708, 1]},
            "lut": {"grid": [0.1, 0.1, 0.0982], "sha256": "ab" * 32}, "train_time_s": 12.5,
            "metrics": {"set_p_mean_x_m": 0.0026}}


def small_config(**overrides) -> IRBFNConfig:
    return IRBFNConfig(centres_per_region=4, output_mean=(0.0, 0.0, 5.0), output_scale=(0.5, 0.5, 3.0),
                       **overrides)


@pytest.fixture()
def saved(tmp_path: Path):
    """A saved small model: (directory, config, params)."""
    config = small_config()
    params = init_params(config, jax.random.key(0), weight_std=1.0)
    directory = tmp_path / "model"
    save_model(directory, config, params, METADATA)
    return directory, config, params


def assert_same_params(a, b):
    fa, fb = flatten_params(a), flatten_params(b)
    assert fa.keys() == fb.keys()
    for name in fa:
        x, y = np.asarray(fa[name]), np.asarray(fb[name])
        assert x.dtype == y.dtype and x.shape == y.shape, name
        assert x.tobytes() == y.tobytes(), name  # bit-exact


def test_round_trip_is_bit_exact(saved):
    directory, config, params = saved
    loaded_config, loaded, metadata = load_model(directory)
    assert loaded_config == config
    assert metadata == METADATA
    assert_same_params(loaded, params)
    assert isinstance(loaded["centres"], tuple) and isinstance(loaded["weights"], jax.Array)
    assert sorted(p.name for p in directory.iterdir()) == [MODEL_FILE, WEIGHTS_FILE]  # no temp files
    description = json.loads((directory / MODEL_FILE).read_text())
    assert description["format"] == FORMAT and description["format_version"] == FORMAT_VERSION
    weights = (directory / WEIGHTS_FILE).read_bytes()
    assert description["weights_sha256"] == hashlib.sha256(weights).hexdigest()
    assert description["tensors"]["weights"] == {"shape": [1100, 4, 3], "dtype": "float32"}


def test_round_trip_float64_and_shared_head(tmp_path):
    with jax.enable_x64(True):
        config = small_config(head="shared")
        params = init_params(config, jax.random.key(1), weight_std=1.0, dtype=jnp.float64)
        save_model(tmp_path, config, params, {})
        loaded_config, loaded, metadata = load_model(tmp_path)
        assert loaded_config == config and metadata == {}
        assert_same_params(loaded, params)


def test_save_overwrites_an_existing_model(saved):
    directory, config, _ = saved
    other = init_params(config, jax.random.key(2), weight_std=1.0)
    save_model(directory, config, other, {"run": 2})
    _, loaded, metadata = load_model(directory)
    assert metadata == {"run": 2}
    assert_same_params(loaded, other)


def test_save_rejects_bad_params_and_metadata_without_writing(tmp_path):
    config = small_config()
    params = init_params(config, jax.random.key(3))
    bad = dict(params, bias=params["bias"].at[0, 0].set(jnp.nan))
    with pytest.raises(ValueError, match="bias"):
        save_model(tmp_path / "a", config, bad, {})
    with pytest.raises(ValueError, match="weights"):
        save_model(tmp_path / "b", config, dict(params, weights=params["weights"][:, :2]), {})
    with pytest.raises(ValueError):
        save_model(tmp_path / "c", config, params, {"loss": float("nan")})
    assert not any(tmp_path.iterdir())


# ---------------------------------------------------------------------------------------------
# Damage


def rewrite_weights(directory: Path, change) -> None:
    """Rewrites the weights file through `change(tensors)` and records its new sha256, so only
    the damage that `change` does is left to detect."""
    tensors = dict(safetensors.numpy.load((directory / WEIGHTS_FILE).read_bytes()))
    change(tensors)
    data = safetensors.numpy.save(tensors)
    (directory / WEIGHTS_FILE).write_bytes(data)
    edit_description(directory, lambda d: d.update(weights_sha256=hashlib.sha256(data).hexdigest()))


def edit_description(directory: Path, change) -> None:
    description = json.loads((directory / MODEL_FILE).read_text())
    change(description)
    (directory / MODEL_FILE).write_text(json.dumps(description))


def truncate(directory: Path) -> None:
    path = directory / WEIGHTS_FILE
    path.write_bytes(path.read_bytes()[:-100])


def flip_byte(directory: Path) -> None:
    path = directory / WEIGHTS_FILE
    data = bytearray(path.read_bytes())
    data[len(data) // 2] ^= 0x01
    path.write_bytes(bytes(data))


def set_nan(tensors) -> None:
    tensors["centres.2"] = tensors["centres.2"].copy()
    tensors["centres.2"][3, 1] = np.nan


DAMAGE = {
    "truncated weights": (truncate, "sha256"),
    "flipped byte": (flip_byte, "sha256"),
    "shape edited in model.json": (
        lambda d: edit_description(d, lambda j: j["tensors"]["bias"].update(shape=[1100, 2])), "'bias'"),
    "config no longer matches the weights": (
        lambda d: edit_description(d, lambda j: j["config"].update(centres_per_region=5)), "centres.0"),
    "deleted tensor": (lambda d: rewrite_weights(d, lambda t: t.pop("log_widths.1")), "log_widths.1"),
    "extra tensor": (lambda d: rewrite_weights(d, lambda t: t.update(extra=np.zeros(3, np.float32))),
                     "extra"),
    "wrong tensor shape": (lambda d: rewrite_weights(d, lambda t: t.update(bias=t["bias"][:10])), "bias"),
    "non-finite values": (lambda d: rewrite_weights(d, set_nan), "non-finite"),
    "integer tensor": (lambda d: rewrite_weights(d, lambda t: t.update(bias=t["bias"].astype(np.int32))),
                       "dtype int32"),
    "bad JSON": (lambda d: (d / MODEL_FILE).write_text('{"format": "trajgen-irbfn",'), "not valid JSON"),
    "NaN in JSON": (lambda d: (d / MODEL_FILE).write_text((d / MODEL_FILE).read_text().replace(
        '"zeta": [\n      15.0', '"zeta": [\n      NaN')), "NaN"),
    "wrong format": (lambda d: edit_description(d, lambda j: j.update(format="onnx")), "format"),
    "future version": (lambda d: edit_description(d, lambda j: j.update(format_version=2)), "format_version"),
    "bad config value": (lambda d: edit_description(d, lambda j: j["config"].update(kernel="cubic")),
                         "kernel"),
    "missing metadata": (lambda d: edit_description(d, lambda j: j.pop("metadata")), "metadata"),
    "missing model.json": (lambda d: (d / MODEL_FILE).unlink(), "model.json.*missing"),
    "missing weights": (lambda d: (d / WEIGHTS_FILE).unlink(), "weights.safetensors.*missing"),
    "missing directory": (lambda d: shutil.rmtree(d), "does not exist"),
}


@pytest.mark.parametrize("damage", list(DAMAGE))
def test_damaged_model_is_rejected(saved, damage):
    directory, _, _ = saved
    apply_damage, message = DAMAGE[damage]
    apply_damage(directory)
    with pytest.raises(ModelFileError, match=message):
        load_model(directory)
