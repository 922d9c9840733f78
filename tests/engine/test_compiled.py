"""The batcher compiled by mypyc (setup.py): built here, chosen only when it matches its source,
and its Python source still passes the batcher's tests."""

from __future__ import annotations

import os
import shutil
import subprocess
import sys
from pathlib import Path

import pytest

import trajgen
import trajgen.engine
from trajgen.engine import batcher

PACKAGE = Path(trajgen.__file__).parent
BATCHER_TESTS = Path(__file__).with_name("test_batcher.py")


def _python(code: str, *, path: Path | None = None, pure: bool = False,
            timeout: float = 120) -> subprocess.CompletedProcess[str]:
    env = {k: v for k, v in os.environ.items() if k != trajgen.engine.PURE_PYTHON_ENV}
    if path is not None:
        env["PYTHONPATH"] = str(path)
    if pure:
        env[trajgen.engine.PURE_PYTHON_ENV] = "1"
    return subprocess.run([sys.executable, "-c", code], env=env, capture_output=True, text=True,
                          timeout=timeout, cwd=path or Path.cwd())


WHICH = ("import trajgen.engine as e, trajgen.engine.batcher as b; "
         "print(e.COMPILED['batcher'], b.__file__)")


def test_the_batcher_is_compiled_here() -> None:
    # Like the native kernels (tests/native): this machine has a C compiler, so the build compiled
    # the batcher; a failed compile would otherwise only show as a slower service.
    assert trajgen.engine.COMPILED["batcher"]
    assert not batcher.__file__.endswith(".py")
    assert not trajgen.engine.is_stale(Path(batcher.__file__).with_name("batcher.py"))


def test_is_stale_compares_the_recorded_digest_with_the_source(tmp_path: Path) -> None:
    source = tmp_path / "module.py"
    source.write_text("X = 1\n")
    assert trajgen.engine.is_stale(source)  # no digest recorded
    digest = source.with_suffix(trajgen.engine.DIGEST_SUFFIX)
    digest.write_text(trajgen.engine.source_digest(source) + "\n")
    assert not trajgen.engine.is_stale(source)
    source.write_text("X = 2\n")
    assert trajgen.engine.is_stale(source)


@pytest.fixture(scope="module")
def package_copy(tmp_path_factory: pytest.TempPathFactory) -> Path:
    """A copy of the installed trajgen package (compiled batcher included) on its own path."""
    root = tmp_path_factory.mktemp("copy")
    shutil.copytree(PACKAGE, root / "trajgen", ignore=shutil.ignore_patterns("__pycache__"))
    return root


def test_a_copy_as_built_runs_the_compiled_batcher(package_copy: Path) -> None:
    run = _python(WHICH, path=package_copy)
    assert run.returncode == 0, run.stderr
    compiled, file = run.stdout.split()
    assert compiled == "True" and file.startswith(str(package_copy)) and not file.endswith(".py")


def test_an_edited_source_runs_in_place_of_the_stale_compiled_batcher(tmp_path: Path) -> None:
    shutil.copytree(PACKAGE, tmp_path / "trajgen", ignore=shutil.ignore_patterns("__pycache__"))
    source = tmp_path / "trajgen" / "engine" / "batcher.py"
    source.write_text(source.read_text() + "\nEDITED = True\n")
    run = _python(WHICH + "; print(b.EDITED)", path=tmp_path)
    assert run.returncode == 0, run.stderr
    compiled, file, edited = run.stdout.split()
    assert (compiled, file, edited) == ("False", str(source), "True")
    assert "was not compiled from this batcher.py" in run.stderr


def test_a_compiled_batcher_that_does_not_import_leaves_the_source_to_run(tmp_path: Path) -> None:
    shutil.copytree(PACKAGE, tmp_path / "trajgen", ignore=shutil.ignore_patterns("__pycache__"))
    source = tmp_path / "trajgen" / "engine" / "batcher.py"
    compiled = trajgen.engine.compiled_file(source)
    assert compiled is not None
    compiled.write_bytes(b"not an extension module")  # e.g. a build for another interpreter
    run = _python(WHICH, path=tmp_path)
    assert run.returncode == 0, run.stderr
    assert run.stdout.split() == ["False", str(source)]
    assert f"{compiled.name} does not import" in run.stderr


def test_trajgen_pure_python_runs_the_source(package_copy: Path) -> None:
    run = _python(WHICH, path=package_copy, pure=True)
    assert run.returncode == 0, run.stderr
    assert run.stdout.split() == ["False", str(package_copy / "trajgen" / "engine" / "batcher.py")]
    assert run.stderr == ""  # asked for: no warning


@pytest.mark.timeout(300)
def test_the_python_source_of_the_batcher_passes_the_batcher_tests() -> None:
    # Where no C compiler is found the source is what runs; the compiled module enforces its
    # declared types where the source checks them itself, so both must answer alike.
    code = ("import sys, pytest, trajgen.engine as e; assert not e.COMPILED['batcher']; "
            f"sys.exit(pytest.main(['-q', '-p', 'no:cacheprovider', {str(BATCHER_TESTS)!r}]))")
    run = _python(code, pure=True, timeout=280)
    assert run.returncode == 0, run.stdout[-3000:] + run.stderr[-2000:]
    assert " passed" in run.stdout and "failed" not in run.stdout
