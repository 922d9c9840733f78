"""The online engine: planner, batcher and the engine the transports share.

Where the build found a C compiler, setup.py compiles the modules of COMPILED_MODULE_NAMES with
mypyc, and records beside each the digest of the source it compiled (DIGEST_SUFFIX). Importing
this package decides once which of the two runs for each: the compiled module, unless it is
missing, fails to import, was compiled from another source (an edit not rebuilt yet: run
`pip install -e .`), or TRAJGEN_PURE_PYTHON=1 asks for the source (to debug or profile it with
Python's own tools). `COMPILED` says what was chosen.
"""

from __future__ import annotations

import hashlib
import importlib
import importlib.machinery
import importlib.util
import os
import sys
import warnings
from pathlib import Path

# The modules of this package that setup.py compiles (its COMPILED_MODULES).
COMPILED_MODULE_NAMES = ("batcher",)
PURE_PYTHON_ENV = "TRAJGEN_PURE_PYTHON"
# `x.compiled-from`, beside `x.py`: the sha256 of the source `x`'s extension was compiled from
# (setup.py writes it, under the same name).
DIGEST_SUFFIX = ".compiled-from"

# module name -> whether its compiled version runs
COMPILED: dict[str, bool] = {}


def compiled_file(source: Path) -> Path | None:
    """The extension module compiled from `source` (`x.py` -> `x.cpython-311-...so`), if any."""
    for suffix in importlib.machinery.EXTENSION_SUFFIXES:
        candidate = source.with_suffix(suffix)
        if candidate.exists():
            return candidate
    return None


def source_digest(source: Path) -> str:
    """sha256 of the source file, hex."""
    return hashlib.sha256(source.read_bytes()).hexdigest()


def is_stale(source: Path) -> bool:
    """The compiled version of `source` was compiled from another text, or its digest is lost."""
    try:
        recorded = source.with_suffix(DIGEST_SUFFIX).read_text().strip()
    except OSError:
        return True
    return recorded != source_digest(source)


def _run_source(name: str, source: Path) -> None:
    """Import `source` as the module `name`, in place of its compiled version."""
    spec = importlib.util.spec_from_file_location(name, source)
    assert spec is not None and spec.loader is not None
    module = importlib.util.module_from_spec(spec)
    sys.modules[name] = module
    try:
        spec.loader.exec_module(module)
    except BaseException:
        del sys.modules[name]
        raise


def _choose(short_name: str) -> bool:
    """Import the compiled or the source version of a module; True for the compiled one."""
    name = f"{__name__}.{short_name}"
    source = Path(__file__).with_name(f"{short_name}.py")
    compiled = compiled_file(source)
    if compiled is None:
        return False  # the normal import finds the source
    if os.environ.get(PURE_PYTHON_ENV, "") not in ("", "0"):
        _run_source(name, source)
        return False
    if is_stale(source):
        warnings.warn(f"{compiled.name} was not compiled from this {source.name}: running the "
                      "source, which is slower (rebuild with `pip install -e .`)",
                      RuntimeWarning, stacklevel=2)
        _run_source(name, source)
        return False
    try:
        importlib.import_module(name)
    except ImportError as exc:  # e.g. built for another interpreter, or half built
        sys.modules.pop(name, None)
        warnings.warn(f"{compiled.name} does not import ({exc}): running {source.name}",
                      RuntimeWarning, stacklevel=2)
        _run_source(name, source)
        return False
    return True


for _short_name in COMPILED_MODULE_NAMES:
    COMPILED[_short_name] = _choose(_short_name)
