"""Model files: save and load an IRBFN as model.json plus weights.safetensors, checked on load."""

from __future__ import annotations

import hashlib
import json
import os
from collections.abc import Mapping
from pathlib import Path
from typing import Any

import jax.numpy as jnp
import numpy as np
import safetensors
import safetensors.numpy

from trajgen.errors import ModelFileError
from trajgen.fileio import atomic_write_bytes
from trajgen.model.irbfn import IRBFNConfig, Params, flatten_params, param_shapes, unflatten_params

# The two files of a model directory and the format tag of the description file.
MODEL_FILE = "model.json"
WEIGHTS_FILE = "weights.safetensors"
FORMAT = "trajgen-irbfn"
FORMAT_VERSION = 1
# Tensor dtypes a model file may hold.
WEIGHT_DTYPES = ("float32", "float64")


def save_model(
    directory: str | os.PathLike[str],
    config: IRBFNConfig,
    params: Params,
    metadata: Mapping[str, Any],
) -> None:
    """Writes a model directory: `weights.safetensors` and `model.json`.

    model.json holds the format tag and version, the config, the sha256 of the weights file, each
    tensor's shape and dtype, and `metadata`. Both files are written to temporary files in the
    directory, flushed to disk and renamed over the old ones (weights first), so a crash leaves
    either the old model or the new one; in the instant between the two renames a reader sees old
    model.json with new weights, which `load_model` rejects by their sha256 rather than loading.

    Args:
      directory: created if missing.
      config: the architecture.
      params: parameters matching `config` (see `irbfn.param_shapes`), float32 or float64, finite.
      metadata: free-form JSON-serialisable dict (trained domain, LUT grid and hash, training time,
        metrics, ...).

    Raises:
      ValueError: params do not match the config or are not finite, or metadata is not JSON.
    """
    expected = param_shapes(config)
    tensors = {name: np.ascontiguousarray(np.asarray(a)) for name, a in flatten_params(params).items()}
    for name, shape in expected.items():
        a = tensors[name]
        if a.shape != shape:
            raise ValueError(f"params tensor {name!r} has shape {a.shape}, config needs {shape}")
        if a.dtype.name not in WEIGHT_DTYPES:
            raise ValueError(f"params tensor {name!r} has dtype {a.dtype}, expected one of {WEIGHT_DTYPES}")
        if not np.all(np.isfinite(a)):
            raise ValueError(f"params tensor {name!r} has non-finite values")
    weights = safetensors.numpy.save(tensors)
    description = {
        "format": FORMAT,
        "format_version": FORMAT_VERSION,
        "config": config.to_dict(),
        "weights_sha256": hashlib.sha256(weights).hexdigest(),
        "tensors": {name: {"shape": list(a.shape), "dtype": a.dtype.name} for name, a in tensors.items()},
        "metadata": dict(metadata),
    }
    text = json.dumps(description, indent=2, allow_nan=False) + "\n"  # raises before any write
    path = Path(directory)
    path.mkdir(parents=True, exist_ok=True)
    atomic_write_bytes(path / WEIGHTS_FILE, weights)
    atomic_write_bytes(path / MODEL_FILE, text.encode())
    _fsync_directory(path)


def _fsync_directory(path: Path) -> None:
    """Makes the renames durable (a no-op where directories cannot be opened, e.g. Windows)."""
    try:
        fd = os.open(path, os.O_RDONLY)
    except OSError:
        return
    try:
        os.fsync(fd)
    except OSError:
        pass
    finally:
        os.close(fd)


# The trained model that ships inside the package (written by `make model`, see docs/accuracy.md).
BUNDLED_MODEL_NAME = "default"


def bundled_model_dir() -> Path:
    """The directory of the model that ships with the package."""
    return Path(__file__).resolve().parent.parent / "models" / BUNDLED_MODEL_NAME


def load_model(directory: str | os.PathLike[str]) -> tuple[IRBFNConfig, Params, dict[str, Any]]:
    """Reads and checks a model directory written by `save_model`.

    Args:
      directory: the model directory.

    Returns:
      `(config, params, metadata)`; params are jnp arrays of the stored dtype (float64 tensors
      become float32 unless jax x64 is enabled).

    Raises:
      ModelFileError: naming the file and the problem: a missing directory or file, JSON that does
        not parse, a wrong format or version, a sha256 mismatch (corrupt or truncated weights), a
        missing or extra tensor, a shape that does not match the config or model.json, a dtype
        that is not float32/float64, or non-finite values.
    """
    path = Path(directory)
    if not path.is_dir():
        raise ModelFileError(f"{path}: model directory does not exist")
    description = _read_description(path / MODEL_FILE)
    config, expected_sha, listed = _parse_description(path / MODEL_FILE, description)
    weights_path = path / WEIGHTS_FILE
    weights = _read_bytes(weights_path)
    actual_sha = hashlib.sha256(weights).hexdigest()
    if actual_sha != expected_sha:
        raise ModelFileError(
            f"{weights_path}: sha256 {actual_sha} does not match {expected_sha} recorded in "
            f"{MODEL_FILE} (the file is corrupt, truncated or from another model)")
    try:
        tensors = safetensors.numpy.load(weights)
    except (safetensors.SafetensorError, ValueError, TypeError) as exc:
        raise ModelFileError(f"{weights_path}: not a readable safetensors file: {exc}") from exc
    _check_tensors(weights_path, config, listed, tensors)
    params = unflatten_params({name: jnp.asarray(a) for name, a in tensors.items()}, config.num_inputs)
    return config, params, description["metadata"]


def _read_bytes(path: Path) -> bytes:
    if not path.is_file():
        raise ModelFileError(f"{path}: file is missing")
    try:
        return path.read_bytes()
    except OSError as exc:
        raise ModelFileError(f"{path}: cannot be read: {exc}") from exc


def _read_description(path: Path) -> dict[str, Any]:
    """Parses model.json into a dict (strict JSON: NaN and Infinity are rejected)."""
    def reject_constant(name: str) -> None:
        raise ValueError(f"non-finite number {name} is not allowed")

    try:
        description = json.loads(_read_bytes(path), parse_constant=reject_constant)
    except json.JSONDecodeError as exc:
        raise ModelFileError(f"{path}: not valid JSON: {exc}") from exc
    except (ValueError, UnicodeDecodeError) as exc:
        raise ModelFileError(f"{path}: not valid JSON: {exc}") from exc
    if not isinstance(description, dict):
        raise ModelFileError(f"{path}: must hold a JSON object, got {type(description).__name__}")
    return description


def _parse_description(
    path: Path, description: dict[str, Any]
) -> tuple[IRBFNConfig, str, dict[str, tuple[tuple[int, ...], str]]]:
    """Checks format, version and keys of model.json.

    Returns:
      The config, the recorded weights sha256 and the listed tensors (name -> (shape, dtype)).
    """
    if description.get("format") != FORMAT:
        raise ModelFileError(f"{path}: format is {description.get('format')!r}, expected {FORMAT!r}")
    version = description.get("format_version")
    if version != FORMAT_VERSION or isinstance(version, bool):
        raise ModelFileError(
            f"{path}: format_version {version!r} is not supported (this trajgen reads {FORMAT_VERSION})")
    for key in ("config", "weights_sha256", "tensors", "metadata"):
        if key not in description:
            raise ModelFileError(f"{path}: missing key {key!r}")
    try:
        config = IRBFNConfig.from_dict(description["config"])
    except ModelFileError as exc:
        raise ModelFileError(f"{path}: {exc}") from exc
    sha = description["weights_sha256"]
    if not isinstance(sha, str):
        raise ModelFileError(f"{path}: weights_sha256 must be a string")
    if not isinstance(description["metadata"], dict):
        raise ModelFileError(f"{path}: metadata must be a JSON object")
    tensors = description["tensors"]
    if not isinstance(tensors, dict):
        raise ModelFileError(f"{path}: tensors must be a JSON object")
    listed = {}
    for name, entry in tensors.items():
        shape = entry.get("shape") if isinstance(entry, dict) else None
        dtype = entry.get("dtype") if isinstance(entry, dict) else None
        if (not isinstance(shape, list) or not all(isinstance(s, int) and not isinstance(s, bool)
                                                   for s in shape) or not isinstance(dtype, str)):
            raise ModelFileError(f"{path}: tensor {name!r} needs a list of integers 'shape' and a 'dtype'")
        listed[name] = (tuple(shape), dtype)
    return config, sha, listed


def _check_tensors(
    path: Path,
    config: IRBFNConfig,
    listed: dict[str, tuple[tuple[int, ...], str]],
    tensors: dict[str, np.ndarray],
) -> None:
    """Checks the weights against the config and the model.json listing."""
    expected = param_shapes(config)
    for name in expected:
        if name not in tensors:
            raise ModelFileError(f"{path}: tensor {name!r} is missing")
    for name in tensors:
        if name not in expected:
            raise ModelFileError(f"{path}: unexpected tensor {name!r}")
    if set(listed) != set(expected):
        odd = sorted(set(listed) ^ set(expected))[0]
        raise ModelFileError(f"{path.parent / MODEL_FILE}: tensor list does not match the config at {odd!r}")
    for name, shape in expected.items():
        a = tensors[name]
        if a.shape != shape:
            raise ModelFileError(f"{path}: tensor {name!r} has shape {a.shape}, the config needs {shape}")
        if a.dtype.name not in WEIGHT_DTYPES:
            raise ModelFileError(f"{path}: tensor {name!r} has dtype {a.dtype.name}, expected one of "
                                 f"{WEIGHT_DTYPES}")
        if listed[name] != (a.shape, a.dtype.name):
            raise ModelFileError(
                f"{path.parent / MODEL_FILE}: tensor {name!r} is listed as shape {listed[name][0]} "
                f"{listed[name][1]}, the weights file has {a.shape} {a.dtype.name}")
        if not np.all(np.isfinite(a)):
            raise ModelFileError(f"{path}: tensor {name!r} has non-finite values")
