"""The look-up-table generator: solve a grid of goals exactly and store goal -> params.

Work is split into chunks of flat grid indices. Each chunk is solved (float64) and written to
`<parts>/chunk-NNNNN.npz` atomically, so an interrupted run resumes with the chunks it has, and
`shard = (i, n)` lets n machines each build every n-th chunk into a shared parts directory.
`merge_lut` joins complete parts into one `.npz` with a JSON sidecar.

LUT arrays (N rows, grid order): goals (N, 5), params (N, 5), valid (N,) = converged,
residual (N,), feasible (N,), status (N,) int8. Invalid goals are kept and marked, never dropped.
"""

from __future__ import annotations

import concurrent.futures
import hashlib
import json
import multiprocessing
import os
import platform
import time
import zipfile
from dataclasses import dataclass
from pathlib import Path
from typing import NamedTuple

import numpy as np

from trajgen.errors import InputFileError, InvalidRequest
from trajgen.fileio import atomic_write_bytes, atomic_writer
from trajgen.limits import DEFAULT_VEHICLE, SOLVER_MAX_ITERATIONS, SOLVER_TOLERANCE, VehicleProfile
from trajgen.offline.grid import GoalGrid, grid_from_specs

LUT_FORMAT = "trajgen-lut"
LUT_FORMAT_VERSION = 1
# Goals per chunk: ~2.6 MB of results each, so the default grid (4.0 M goals) is 122 chunks and a
# worker's working set stays far below the 4 GiB budget.
DEFAULT_CHUNK_SIZE = 32768
LUT_ARRAYS = ("goals", "params", "valid", "residual", "feasible", "status")


@dataclass(frozen=True)
class SolverSettings:
    tolerance: float = SOLVER_TOLERANCE
    max_iterations: int = SOLVER_MAX_ITERATIONS
    vehicle: VehicleProfile = DEFAULT_VEHICLE

    def to_dict(self) -> dict[str, object]:
        return {"tolerance": self.tolerance, "max_iterations": self.max_iterations,
                "vehicle": self.vehicle._asdict(), "precision": "float64"}


class Lut(NamedTuple):
    """A loaded look-up table; see the module docstring for the arrays."""

    goals: np.ndarray
    params: np.ndarray
    valid: np.ndarray
    residual: np.ndarray
    feasible: np.ndarray
    status: np.ndarray
    meta: dict


class ChunkCounts(NamedTuple):
    goals: int
    valid: int
    feasible: int
    seconds: float


def default_parts_dir(output: Path) -> Path:
    return output.with_name(output.name + ".parts")


def chunk_count(grid: GoalGrid, chunk_size: int) -> int:
    return -(-grid.size // chunk_size)


def shard_chunks(num_chunks: int, shard: tuple[int, int]) -> list[int]:
    """The chunk indices that shard (i, n) builds: every n-th chunk starting at i."""
    index, count = shard
    if not (count >= 1 and 0 <= index < count):
        raise InvalidRequest(f"shard must be I/N with 0 <= I < N, got {index}/{count}", field="shard")
    return list(range(index, num_chunks, count))


def _chunk_path(parts: Path, chunk: int) -> Path:
    return parts / f"chunk-{chunk:05d}.npz"


def _manifest(grid: GoalGrid, chunk_size: int, settings: SolverSettings) -> dict[str, object]:
    return {"format": LUT_FORMAT + "-parts", "format_version": LUT_FORMAT_VERSION,
            "grid": grid.to_dict(), "size": grid.size, "chunk_size": chunk_size,
            "solver": settings.to_dict()}


def _prepare_parts(parts: Path, manifest: dict[str, object]) -> None:
    """Create the parts directory, or check that an existing one was made for the same job."""
    parts.mkdir(parents=True, exist_ok=True)
    path = parts / "manifest.json"
    if path.exists():
        try:
            existing = json.loads(path.read_text())
        except (OSError, json.JSONDecodeError) as exc:
            raise InputFileError(f"{path}: unreadable manifest ({exc}); remove {parts}", field="parts")
        if existing != json.loads(json.dumps(manifest)):
            raise InvalidRequest(
                f"{parts} holds chunks of a different grid or solver setting; remove it or choose "
                f"another output", field="parts")
        return
    atomic_write_bytes(path, json.dumps(manifest, indent=2).encode())


def _save_npz_atomic(path: Path, arrays: dict[str, np.ndarray]) -> None:
    with atomic_writer(path) as handle:
        np.savez(handle, **arrays)


def _chunk_is_complete(path: Path, expected_goals: np.ndarray) -> bool:
    """True when a chunk file exists, reads back whole and holds exactly the expected goals."""
    try:
        with np.load(path, allow_pickle=False) as data:
            if not all(name in data for name in LUT_ARRAYS):
                return False
            return data["goals"].shape == expected_goals.shape and np.array_equal(
                data["goals"], expected_goals)
    except (OSError, ValueError, EOFError, KeyError, zipfile.BadZipFile):
        return False


def solve_chunk(grid: GoalGrid, chunk: int, chunk_size: int, parts: Path,
                settings: SolverSettings) -> ChunkCounts:
    """Solve one chunk of the grid and write it atomically (skipped when already complete)."""
    from trajgen.core.solver import solve  # imported here so worker processes start quickly

    start = chunk * chunk_size
    goals = grid.goals(start, min(start + chunk_size, grid.size))
    path = _chunk_path(parts, chunk)
    t0 = time.perf_counter()
    if not _chunk_is_complete(path, goals):
        result = solve(goals, tolerance=settings.tolerance, max_iterations=settings.max_iterations,
                       vehicle=settings.vehicle)
        _save_npz_atomic(path, {
            "goals": goals, "params": result.params, "valid": result.converged,
            "residual": result.residual, "feasible": result.feasible, "status": result.status,
            "seconds": np.array(time.perf_counter() - t0)})
    with np.load(path, allow_pickle=False) as data:
        return ChunkCounts(len(goals), int(data["valid"].sum()), int(data["feasible"].sum()),
                           float(data["seconds"]))


def default_workers() -> int:
    """One process per core on the CPU; one process when an accelerator does the work."""
    import jax

    return 1 if jax.default_backend() != "cpu" else max(1, os.cpu_count() or 1)


def build_lut(
    grid: GoalGrid,
    output: Path,
    *,
    parts: Path | None = None,
    chunk_size: int = DEFAULT_CHUNK_SIZE,
    workers: int | None = None,
    shard: tuple[int, int] = (0, 1),
    settings: SolverSettings = SolverSettings(),
    progress: bool = True,
    keep_parts: bool = False,
) -> dict | None:
    """Solve the grid into parts and, when every chunk is there, merge them into `output`.

    Args:
      grid: the goals to solve.
      output: the merged `.npz` (a `.json` sidecar is written beside it).
      parts: chunk directory (default `<output>.parts`); reused on resume.
      chunk_size: goals per chunk.
      workers: processes (default: one per core on CPU, 1 with an accelerator).
      shard: (i, n): build only every n-th chunk from i (for n machines sharing `parts`).
      settings: solver settings (recorded in the metadata).
      progress: show a progress bar on stderr.
      keep_parts: keep the chunk directory after a successful merge.
    Returns:
      The merged metadata, or None when this shard finished but other chunks are still missing.
    """
    if chunk_size < 1:
        raise InvalidRequest(f"chunk_size must be at least 1, got {chunk_size}", field="chunk_size")
    output = Path(output)
    parts = Path(parts) if parts is not None else default_parts_dir(output)
    _prepare_parts(parts, _manifest(grid, chunk_size, settings))
    chunks = shard_chunks(chunk_count(grid, chunk_size), shard)
    workers = workers or default_workers()
    t0 = time.perf_counter()
    _run_chunks(grid, chunks, chunk_size, parts, settings, workers, progress)
    wall = time.perf_counter() - t0
    missing = _missing_chunks(grid, chunk_size, parts)
    if missing:
        return None
    return merge_lut(parts, output, build_seconds=wall, workers=workers, keep_parts=keep_parts)


def _run_chunks(grid: GoalGrid, chunks: list[int], chunk_size: int, parts: Path,
                settings: SolverSettings, workers: int, progress: bool) -> None:
    from tqdm import tqdm

    bar = tqdm(total=sum(min(chunk_size, grid.size - c * chunk_size) for c in chunks), unit="goal",
               unit_scale=True, disable=not progress, desc="lut", smoothing=0.1)
    try:
        if workers == 1:
            for chunk in chunks:
                bar.update(solve_chunk(grid, chunk, chunk_size, parts, settings).goals)
            return
        context = multiprocessing.get_context("spawn")  # fork is unsafe once JAX has threads
        with concurrent.futures.ProcessPoolExecutor(max_workers=workers, mp_context=context) as pool:
            futures = [pool.submit(solve_chunk, grid, c, chunk_size, parts, settings) for c in chunks]
            try:
                for future in concurrent.futures.as_completed(futures):
                    bar.update(future.result().goals)
            except BaseException:
                for future in futures:
                    future.cancel()
                raise
    finally:
        bar.close()


def _missing_chunks(grid: GoalGrid, chunk_size: int, parts: Path) -> list[int]:
    return [c for c in range(chunk_count(grid, chunk_size)) if not _chunk_path(parts, c).exists()]


def content_hash(arrays: dict[str, np.ndarray]) -> str:
    """sha256 over the LUT arrays in a fixed order (dtype, shape and bytes of each)."""
    digest = hashlib.sha256()
    for name in LUT_ARRAYS:
        arr = np.ascontiguousarray(arrays[name])
        digest.update(f"{name}:{arr.dtype.str}:{arr.shape}".encode())
        digest.update(arr.tobytes())
    return digest.hexdigest()


def merge_lut(parts: Path, output: Path, *, build_seconds: float | None = None,
              workers: int | None = None, keep_parts: bool = False) -> dict:
    """Join a complete parts directory into `output` (.npz) and `output` with suffix .json.

    Raises:
      InputFileError: no manifest, or chunks missing or unreadable (lists which).
    """
    import jax

    import trajgen

    parts, output = Path(parts), Path(output)
    try:
        manifest = json.loads((parts / "manifest.json").read_text())
    except (OSError, json.JSONDecodeError) as exc:
        raise InputFileError(f"{parts}: no readable manifest.json ({exc})", field="parts") from exc
    grid = grid_from_specs({name: axis["spec"] for name, axis in manifest["grid"].items()})
    chunk_size = int(manifest["chunk_size"])
    missing = _missing_chunks(grid, chunk_size, parts)
    if missing:
        shown = ",".join(map(str, missing[:10])) + ("..." if len(missing) > 10 else "")
        raise InputFileError(f"{parts}: {len(missing)} chunk(s) missing ({shown}); build them first",
                             field="parts")
    pieces: dict[str, list[np.ndarray]] = {name: [] for name in LUT_ARRAYS}
    solve_seconds = 0.0
    for c in range(chunk_count(grid, chunk_size)):
        path = _chunk_path(parts, c)
        start = c * chunk_size
        expected = grid.goals(start, min(start + chunk_size, grid.size))
        if not _chunk_is_complete(path, expected):
            raise InputFileError(f"{path}: unreadable or holds other goals; delete it and rebuild",
                                 field="parts")
        with np.load(path, allow_pickle=False) as data:
            for name in LUT_ARRAYS:
                pieces[name].append(data[name])
            solve_seconds += float(data["seconds"])
    arrays = {name: np.concatenate(chunks) for name, chunks in pieces.items()}
    valid, feasible = arrays["valid"], arrays["feasible"]
    meta = {
        "format": LUT_FORMAT,
        "format_version": LUT_FORMAT_VERSION,
        "grid": manifest["grid"],
        "solver": manifest["solver"],
        "counts": {"goals": int(valid.size), "valid": int(valid.sum()),
                   "invalid": int((~valid).sum()), "feasible": int(feasible.sum()),
                   "infeasible": int((valid & ~feasible).sum())},
        "sha256": content_hash(arrays),
        "seconds": {"solve_total": round(solve_seconds, 3),
                    "wall": None if build_seconds is None else round(build_seconds, 3)},
        "workers": workers,
        "created": time.strftime("%Y-%m-%dT%H:%M:%SZ", time.gmtime()),
        "versions": {"trajgen": trajgen.__version__, "jax": jax.__version__, "numpy": np.__version__,
                     "python": platform.python_version()},
        "machine": {"platform": platform.platform(), "cpus": os.cpu_count(),
                    "backend": jax.default_backend()},
    }
    output.parent.mkdir(parents=True, exist_ok=True)
    _save_npz_atomic(output, {**arrays, "meta": np.array(json.dumps(meta))})
    atomic_write_bytes(output.with_suffix(".json"), json.dumps(meta, indent=2).encode())
    if not keep_parts:
        for c in range(chunk_count(grid, chunk_size)):
            _chunk_path(parts, c).unlink()
        (parts / "manifest.json").unlink()
        try:
            parts.rmdir()
        except OSError:
            pass  # something else lives there; leave it
    return meta


def load_lut(path: str | os.PathLike[str]) -> Lut:
    """Load a merged LUT and check it against its own hash.

    Raises:
      InputFileError: missing, unreadable, not a trajgen LUT, arrays missing or of the wrong shape,
        or contents that do not match the recorded sha256.
    """
    path = Path(path)
    try:
        with np.load(path, allow_pickle=False) as data:
            arrays = {name: data[name] for name in (*LUT_ARRAYS, "meta")}
    except FileNotFoundError:
        raise InputFileError(f"{path}: no such LUT file", field="lut") from None
    except KeyError as exc:
        raise InputFileError(f"{path}: not a trajgen LUT (array {exc} missing)", field="lut") from None
    except (OSError, ValueError, EOFError, zipfile.BadZipFile) as exc:
        raise InputFileError(f"{path}: unreadable LUT ({exc})", field="lut") from None
    try:
        meta = json.loads(str(arrays.pop("meta")))
    except json.JSONDecodeError as exc:
        raise InputFileError(f"{path}: LUT metadata is not JSON ({exc})", field="lut") from None
    if meta.get("format") != LUT_FORMAT or meta.get("format_version") != LUT_FORMAT_VERSION:
        raise InputFileError(f"{path}: not a {LUT_FORMAT} v{LUT_FORMAT_VERSION} file", field="lut")
    n = arrays["goals"].shape[0]
    for name, arr in arrays.items():
        want = (n, 5) if name in ("goals", "params") else (n,)
        if arr.shape != want:
            raise InputFileError(f"{path}: array {name} has shape {arr.shape}, expected {want}",
                                 field="lut")
    if content_hash(arrays) != meta.get("sha256"):
        raise InputFileError(f"{path}: contents do not match the recorded sha256 (corrupt file?)",
                             field="lut")
    return Lut(**arrays, meta=meta)
