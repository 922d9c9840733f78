"""The `trajgen` command line: help on every subcommand, `solve` on CSV files, bad input."""

from __future__ import annotations

import csv
import json
import subprocess
import sys

import numpy as np
import pytest

from trajgen import solve
from trajgen.cli import SOLVE_COLUMNS, build_parser, main
from trajgen.offline import lut

SUBCOMMANDS = ("serve", "solve", "generate", "lut", "train", "evaluate", "bench")


def test_every_subcommand_has_help():
    # through a real process, as a user runs it
    out = subprocess.run([sys.executable, "-m", "trajgen", "--help"], capture_output=True, text=True)
    assert out.returncode == 0
    for name in SUBCOMMANDS:
        assert name in out.stdout
    parser = build_parser()
    for name in SUBCOMMANDS:
        with pytest.raises(SystemExit) as info:
            parser.parse_args([name, "--help"])
        assert info.value.code == 0


def test_bench_times_the_planner_on_set_p(capsys):
    assert main(["bench", "--repeats", "3", "--num-samples", "8", "--json"]) == 0
    figures = json.loads(capsys.readouterr().out)
    assert figures["goals"] == 500 and figures["bucket"] == 512 and figures["repeats"] == 3
    assert 0 < figures["best_ms"] <= figures["median_ms"] <= figures["p90_ms"]
    assert figures["hz"] == pytest.approx(1e3 / figures["median_ms"])
    assert main(["bench", "--num-samples", "1"]) == 2
    assert "num_samples" in capsys.readouterr().err


def test_serve_help_names_its_flags(capsys):
    with pytest.raises(SystemExit) as info:
        main(["serve", "--help"])
    assert info.value.code == 0
    out = capsys.readouterr().out
    for flag in ("--host", "--http-port", "--grpc-port", "--model", "--max-queue-rows",
                 "--kernels", "TRAJGEN_API_TOKEN"):
        assert flag in out


def test_serve_takes_the_kernels_from_flag_or_environment(monkeypatch):
    from trajgen.cli import _serve_overrides, build_parser
    from trajgen.config import Settings

    args = build_parser().parse_args(["serve", "--kernels", "jax"])
    assert Settings(**_serve_overrides(args)).kernels == "jax"
    monkeypatch.setenv("TRAJGEN_KERNELS", "native")
    assert Settings(**_serve_overrides(build_parser().parse_args(["serve"]))).kernels == "native"
    with pytest.raises(SystemExit):
        build_parser().parse_args(["serve", "--kernels", "fast"])


@pytest.mark.parametrize(("flag", "field"), [("cpu-async-dispatch", "cpu_async_dispatch"),
                                             ("colocate-threads", "colocate_threads")])
def test_serve_takes_its_switches_from_flag_or_environment(monkeypatch, flag, field):
    from trajgen.cli import _serve_overrides, build_parser
    from trajgen.config import Settings

    def setting(*argv: str) -> bool:
        return getattr(Settings(**_serve_overrides(build_parser().parse_args(["serve", *argv]))),
                       field)

    assert setting() is False  # both default off
    assert setting(f"--{flag}") is True
    monkeypatch.setenv(f"TRAJGEN_{field.upper()}", "true")
    assert setting() is True
    assert setting(f"--no-{flag}") is False


def test_serve_takes_its_event_loop_from_flag_or_environment(monkeypatch):
    from trajgen.cli import _serve_overrides, build_parser
    from trajgen.config import Settings

    def event_loop(*argv: str) -> str:
        return Settings(**_serve_overrides(build_parser().parse_args(["serve", *argv]))).event_loop

    assert event_loop() == "auto"
    assert event_loop("--event-loop", "asyncio") == "asyncio"
    monkeypatch.setenv("TRAJGEN_EVENT_LOOP", "uvloop")
    assert event_loop() == "uvloop"
    assert event_loop("--event-loop", "auto") == "auto"  # the flag over the environment
    with pytest.raises(SystemExit):
        build_parser().parse_args(["serve", "--event-loop", "trio"])


def test_serve_takes_inline_batches_from_flag_or_environment(monkeypatch):
    from trajgen.cli import _serve_overrides, build_parser
    from trajgen.config import Settings

    def inline_max_rows(*argv: str) -> int:
        settings = Settings(**_serve_overrides(build_parser().parse_args(["serve", *argv])))
        return settings.batcher.to_config().inline_max_rows

    assert inline_max_rows() == 0  # off
    assert inline_max_rows("--inline-max-rows", "64") == 64
    monkeypatch.setenv("TRAJGEN_BATCHER__INLINE_MAX_ROWS", "8")
    assert inline_max_rows() == 8
    assert inline_max_rows("--inline-max-rows", "0") == 0  # the flag over the environment
    with pytest.raises(ValueError, match="inline_max_rows must be an integer >= 0"):
        inline_max_rows("--inline-max-rows", "-1")


def test_the_cpu_dispatch_mode_takes_effect_only_before_jax_starts():
    # In a fresh process: set before the backend starts, it holds; once the backend runs, a
    # request for the other mode changes nothing and says so.
    code = ("import jax\n"
            "from trajgen.engine.planner import Planner, set_cpu_async_dispatch as mode\n"
            "before = mode(False)\n"
            "Planner.load(buckets=(1,))\n"
            "print(before, jax.config.read('jax_cpu_enable_async_dispatch'), mode(True), "
            "mode(False))\n")
    out = subprocess.run([sys.executable, "-c", code], capture_output=True, text=True,
                         check=True, timeout=120).stdout.split()
    assert out == ["True", "False", "False", "True"]


def test_solve_writes_the_documented_columns(tmp_path, capsys):
    goals = tmp_path / "goals.csv"
    goals.write_text("x,y,theta,kappa0,kappa_f\n5,1,0.2,0,0\n3,-2,-0.5,0.3,0.1\n"
                     "0,0,0.5,0,0\n\n")
    out = tmp_path / "out.csv"
    assert main(["solve", str(goals), "-o", str(out)]) == 0
    assert "solved 3 goals" in capsys.readouterr().err
    with out.open() as handle:
        rows = list(csv.DictReader(handle))
    assert list(rows[0]) == list(SOLVE_COLUMNS)
    expected = solve(np.array([[5, 1, 0.2, 0, 0], [3, -2, -0.5, 0.3, 0.1], [0, 0, 0.5, 0, 0]]))
    for row, params, ok in zip(rows, expected.params, expected.converged):
        assert row["converged"] == ("true" if ok else "false")
        got = [float(row[c]) for c in ("kappa0", "kappa1", "kappa2", "kappa3", "arc_length")]
        np.testing.assert_allclose(got, params, atol=1e-12)
    assert float(rows[1]["kappa3"]) == 0.1
    assert rows[2]["converged"] == "false"  # turning on the spot: no spiral does it


def test_solve_three_columns_in_any_order(tmp_path):
    goals = tmp_path / "g.csv"
    goals.write_text("theta,x,y\n0.2,5,1\n")
    out = tmp_path / "o.csv"
    assert main(["solve", str(goals), "-o", str(out)]) == 0
    row = next(csv.DictReader(out.open()))
    assert (float(row["x"]), float(row["y"]), float(row["theta"])) == (5.0, 1.0, 0.2)


BAD_FILES = [
    ("x,y\n1,2\n", "missing column(s) theta"),
    ("x,y,theta\n1,abc,0\n", "line 2, column y: 'abc' is not a number"),
    ("x,y,theta\n1,2,0\n1,nan,0\n", "line 3, column y: 'nan' is not a finite number"),
    ("x,y,theta\n1,2,inf\n", "line 2, column theta: 'inf' is not a finite number"),
    ("", "empty file"),
    ("x,y,theta\n", "no goal rows"),
    ("x,y,theta\n1,2\n", "line 2: expected 3 fields"),
    ("x,y,theta,speed\n1,2,0,3\n", "unknown column 'speed'"),
    ("x,y,theta,x\n1,2,0,1\n", "column 'x' appears twice"),
]


@pytest.mark.parametrize("content, message", BAD_FILES)
def test_bad_goal_files_exit_2_and_write_nothing(tmp_path, capsys, content, message):
    goals = tmp_path / "bad.csv"
    goals.write_text(content)
    out = tmp_path / "out.csv"
    assert main(["solve", str(goals), "-o", str(out)]) == 2
    err = capsys.readouterr().err
    assert message in err and str(goals) in err
    assert len(err.strip().splitlines()) == 1
    assert not out.exists()


def test_unreadable_paths_exit_2(tmp_path, capsys):
    out = tmp_path / "out.csv"
    assert main(["solve", str(tmp_path / "nope.csv"), "-o", str(out)]) == 2
    assert "cannot read goals" in capsys.readouterr().err
    assert main(["solve", str(tmp_path), "-o", str(out)]) == 2  # a directory
    (tmp_path / "binary.csv").write_bytes(b"\xff\xfe\x00x,y")
    assert main(["solve", str(tmp_path / "binary.csv"), "-o", str(out)]) == 2
    assert not out.exists()


def test_lut_command_end_to_end_with_shards_and_merge(tmp_path, capsys):
    out = tmp_path / "t.npz"
    args = ["lut", "--x", "1:2:1", "--y=-1:1:1", "--theta=-0.4:0.4:0.4", "--kappa0=0",
            "-o", str(out), "--chunk-size", "5", "--workers", "1", "--quiet"]
    assert main(args + ["--shard", "0/2"]) == 0
    assert "merge with" in capsys.readouterr().err and not out.exists()
    assert main(args + ["--shard", "1/2"]) == 0
    err = capsys.readouterr().err
    assert "18 goals" in err and "18 valid" in err
    table = lut.load_lut(out)
    assert table.valid.all() and table.goals.shape == (18, 5)
    assert main(["lut", "--x", "1:2:0", "-o", str(out)]) == 2
    assert "step must be positive" in capsys.readouterr().err
    assert main(["lut", "--merge", "-o", str(tmp_path / "none.npz")]) == 2


def test_generate_writes_trajectories_and_states(tmp_path, capsys):
    goals = tmp_path / "g.csv"
    goals.write_text("x,y,theta,kappa0\n5,1,0.2,0\n4,-1,-0.3,0.2\n30,0,0,0\n")
    out, states = tmp_path / "o.csv", tmp_path / "s.csv"
    assert main(["generate", str(goals), "-o", str(out), "--states", str(states), "--num-samples",
                 "11", "--refine-steps", "4"]) == 0
    assert "generated 3 trajectories" in capsys.readouterr().err
    rows = list(csv.DictReader(out.open()))
    assert [r["in_domain"] for r in rows] == ["true", "true", "false"]
    assert all(r["converged"] == "true" for r in rows)
    assert max(float(r["error_x"]) for r in rows) < 1e-3
    state_rows = list(csv.DictReader(states.open()))
    assert len(state_rows) == 33 and state_rows[0]["goal"] == "0" and float(state_rows[0]["s"]) == 0


def test_train_and_evaluate_report_bad_input(tmp_path, capsys):
    assert main(["train", "--lut", str(tmp_path / "none.npz"), "-o", str(tmp_path / "m")]) == 2
    assert "no such LUT file" in capsys.readouterr().err
    assert main(["evaluate", "--model", str(tmp_path / "none"), "-o", str(tmp_path / "r")]) == 1
    assert "model directory does not exist" in capsys.readouterr().err
    assert main(["generate", str(tmp_path / "none.csv"), "-o", str(tmp_path / "o.csv")]) == 2
