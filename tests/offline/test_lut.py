"""LUT generation end to end on small grids: contents, resume, shards, merge, corrupt files."""

from __future__ import annotations

import json
import os

import numpy as np
import pytest

from trajgen import InvalidRequest, solve
from trajgen.errors import InputFileError
from trajgen.offline import lut
from trajgen.offline.grid import PAPER_GRID, grid_from_specs, grid_from_toml, parse_axis, parse_number

SMALL = {"x": "1:3:1", "y": "-1:1:1", "theta": "-0.4:0.4:0.4", "kappa0": "-1:1:1", "kappa_f": "0"}


def test_paper_grid_is_the_papers():
    assert PAPER_GRID.shape == (91, 121, 33, 11, 1)
    assert PAPER_GRID.size == 3_996_993
    assert PAPER_GRID.theta.values()[[0, -1]] == pytest.approx([-np.pi / 2, np.pi / 2])
    assert PAPER_GRID.x.values()[-1] == pytest.approx(10.0)
    last = PAPER_GRID.goals(PAPER_GRID.size - 1, PAPER_GRID.size)[0]
    np.testing.assert_allclose(last, [10.0, 6.0, np.pi / 2, 1.0, 0.0])


@pytest.mark.parametrize("text, value", [("1.5", 1.5), ("-pi/2", -np.pi / 2), ("pi/32", np.pi / 32),
                                         ("2*pi/8 + 1", np.pi / 4 + 1), ("-(1)", -1.0)])
def test_numbers_with_pi(text, value):
    assert parse_number(text, field="x") == pytest.approx(value)


@pytest.mark.parametrize("text", ["__import__('os').system('true')", "pi**2", "abc", "1/0", "",
                                  "1e400", "True"])
def test_anything_but_arithmetic_is_rejected(text):
    with pytest.raises(InvalidRequest) as info:
        parse_number(text, field="theta")
    assert info.value.field == "theta"


@pytest.mark.parametrize("text", ["1:2", "1:2:0", "2:1:0.1", "1:2:-1", "a:b:c"])
def test_bad_axes_are_rejected(text):
    with pytest.raises(InvalidRequest):
        parse_axis(text, field="x")


def test_axis_counts_include_the_stop():
    assert parse_axis("1:10:0.1", field="x").count == 91
    assert parse_axis("-6:6:0.1", field="y").count == 121
    assert parse_axis("0.5", field="x").count == 1
    assert parse_axis("0:1:0.3", field="x").values() == pytest.approx([0.0, 0.3, 0.6, 0.9])


def test_grid_from_toml(tmp_path):
    path = tmp_path / "grid.toml"
    path.write_text('[grid]\nx = "1:2:0.5"\ny = 0\ntheta = "-pi/4:pi/4:pi/4"\n')
    grid = grid_from_toml(path)
    assert grid.shape == (3, 1, 3, 11, 1)  # kappa0 and kappa_f fall back to the paper's axes
    bad = tmp_path / "bad.toml"
    bad.write_text('[grid]\nz = "1"\n')
    with pytest.raises(InvalidRequest, match="unknown grid axis"):
        grid_from_toml(bad)


def test_small_lut_matches_the_solver(tmp_path):
    grid = grid_from_specs(SMALL)
    out = tmp_path / "small.npz"
    meta = lut.build_lut(grid, out, chunk_size=20, workers=1, progress=False)
    table = lut.load_lut(out)
    assert table.goals.shape == (grid.size, 5) == table.params.shape
    np.testing.assert_array_equal(table.goals, grid.goals(0, grid.size))
    direct = solve(table.goals)
    np.testing.assert_allclose(table.params[direct.converged], direct.params[direct.converged],
                               atol=1e-12)
    np.testing.assert_array_equal(table.valid, direct.converged)
    np.testing.assert_array_equal(table.feasible, direct.feasible)
    counts = meta["counts"]
    assert counts["goals"] == grid.size == counts["valid"] + counts["invalid"]
    assert counts["feasible"] + counts["infeasible"] == counts["valid"]
    assert json.loads(out.with_suffix(".json").read_text())["sha256"] == meta["sha256"]
    assert meta["solver"]["tolerance"] == 1e-6 and meta["grid"]["x"]["count"] == 3
    assert not (tmp_path / "small.npz.parts").exists()  # parts removed after a successful merge


def test_resume_reuses_finished_chunks_and_redoes_broken_ones(tmp_path):
    grid = grid_from_specs(SMALL)
    out, parts = tmp_path / "r.npz", tmp_path / "r.parts"
    # first "machine": only the even chunks (as if the run was interrupted half-way)
    assert lut.build_lut(grid, out, parts=parts, chunk_size=20, workers=1, shard=(0, 2),
                         progress=False) is None
    chunks = sorted(parts.glob("chunk-*.npz"))
    assert [c.name for c in chunks] == ["chunk-00000.npz", "chunk-00002.npz", "chunk-00004.npz"]
    stamp = {c.name: c.stat().st_mtime_ns for c in chunks}
    chunks[1].write_bytes(chunks[1].read_bytes()[:100])  # a truncated chunk is rebuilt, not trusted
    with pytest.raises(InputFileError, match="missing"):
        lut.merge_lut(parts, out)
    meta = lut.build_lut(grid, out, parts=parts, chunk_size=20, workers=1, progress=False,
                         keep_parts=True)
    assert meta is not None
    assert (parts / "chunk-00000.npz").stat().st_mtime_ns == stamp["chunk-00000.npz"]
    assert (parts / "chunk-00002.npz").stat().st_mtime_ns != stamp["chunk-00002.npz"]
    whole = lut.build_lut(grid, tmp_path / "w.npz", chunk_size=20, workers=1, progress=False)
    assert whole["sha256"] == meta["sha256"]


def test_parts_of_another_grid_are_refused(tmp_path):
    parts = tmp_path / "p.parts"
    lut.build_lut(grid_from_specs(SMALL), tmp_path / "p.npz", parts=parts, chunk_size=20, workers=1,
                  shard=(0, 3), progress=False)
    other = grid_from_specs({**SMALL, "x": "1:2:1"})
    with pytest.raises(InvalidRequest, match="different grid"):
        lut.build_lut(other, tmp_path / "p.npz", parts=parts, chunk_size=20, workers=1,
                      progress=False)


def test_two_worker_processes(tmp_path):
    grid = grid_from_specs({**SMALL, "kappa0": "0"})
    meta = lut.build_lut(grid, tmp_path / "two.npz", chunk_size=9, workers=2, progress=False)
    assert meta["counts"]["goals"] == grid.size and meta["workers"] == 2
    assert meta["counts"]["valid"] == grid.size  # kappa0 = 0: every goal solves


def test_corrupt_lut_files_are_rejected(tmp_path):
    grid = grid_from_specs({**SMALL, "kappa0": "0"})
    out = tmp_path / "c.npz"
    lut.build_lut(grid, out, chunk_size=100, workers=1, progress=False)
    with np.load(out) as data:
        arrays = {k: data[k] for k in data.files}
    tampered = dict(arrays, params=arrays["params"] + 1e-3)
    np.savez(tmp_path / "tampered.npz", **tampered)
    with pytest.raises(InputFileError, match="sha256"):
        lut.load_lut(tmp_path / "tampered.npz")
    (tmp_path / "truncated.npz").write_bytes(out.read_bytes()[: os.path.getsize(out) // 2])
    with pytest.raises(InputFileError, match="unreadable"):
        lut.load_lut(tmp_path / "truncated.npz")
    np.savez(tmp_path / "other.npz", goals=np.zeros((2, 5)))
    with pytest.raises(InputFileError, match="not a trajgen LUT"):
        lut.load_lut(tmp_path / "other.npz")
    with pytest.raises(InputFileError, match="no such"):
        lut.load_lut(tmp_path / "missing.npz")


def test_shard_arguments_are_checked():
    assert lut.shard_chunks(10, (1, 3)) == [1, 4, 7]
    with pytest.raises(InvalidRequest):
        lut.shard_chunks(10, (3, 3))
