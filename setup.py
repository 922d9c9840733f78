"""Builds trajgen's CPU kernels (service/trajgen/native/kernels.cc) against jaxlib's XLA FFI
headers, and compiles the modules of COMPILED_MODULES with mypyc.

Everything else about the package is in pyproject.toml. Both are optional: where they cannot be
compiled (no C or C++ compiler), the package installs without them and serves with the pure-JAX
functions (`trajgen.native.available()` says which) and the Python source of those modules
(`trajgen.engine.COMPILED` says which); tests/native and tests/engine/test_compiled.py check both
are built here.
"""

import glob
import hashlib
import importlib.util
import os
import platform
import sys

from setuptools import Extension, setup

# The event loop's per-request path (docs/architecture.md, "Compiled modules"). trajgen.engine
# keeps its own list of the same modules: it runs their source where DIGEST_SUFFIX's file beside
# one does not hold the sha256 of the source (an edit not rebuilt yet).
COMPILED_MODULES = ["service/trajgen/engine/batcher.py"]
DIGEST_SUFFIX = ".compiled-from"


def _ffi_include_dir() -> str:
    """jaxlib's C++ headers (what `jax.ffi.include_dir()` returns), found without importing jax."""
    spec = importlib.util.find_spec("jaxlib")
    if spec is None or spec.origin is None:
        raise RuntimeError("building trajgen's kernels needs jaxlib (a build requirement)")
    return os.path.join(os.path.dirname(spec.origin), "include")


# -fno-math-errno and -fno-trapping-math let the loops with selects and conversions vectorise
# (nothing reads errno or the floating-point exception flags); no -ffast-math: the rounding
# tricks and NaN checks need IEEE arithmetic.
# One expression, which bench/bench_kernels.py reads to build other revisions' kernels alike.
_FLAGS = (["-O3", "-std=c++17", "-fopenmp-simd", "-fno-math-errno", "-fno-trapping-math"]
          + (["-mtune=generic"] if platform.machine() in ("x86_64", "AMD64") else []))


def _mypyc_extensions() -> list[Extension]:
    """The mypyc extensions of COMPILED_MODULES, or none (with a note) where mypyc cannot run."""
    try:
        from mypyc.build import mypycify

        # The modules are type-checked as they are compiled; what they import from packages the
        # build environment lacks (jax) is typed Any.
        extensions = mypycify(COMPILED_MODULES + ["--ignore-missing-imports",
                                                  "--follow-imports=silent"])
    except (Exception, SystemExit) as exc:  # mypyc exits on a type error
        print(f"note: not compiling {COMPILED_MODULES} with mypyc ({exc!r}): "
              "the package runs their Python source", file=sys.stderr)
        return []
    for extension in extensions:
        extension.optional = True  # no C compiler: the source runs (trajgen.engine.COMPILED)
    for path in COMPILED_MODULES:
        for earlier in glob.glob(os.path.splitext(path)[0] + "*.so"):
            os.remove(earlier)  # built in place before: a failed compile must not leave it to run
        with open(path, "rb") as source:
            digest = hashlib.sha256(source.read()).hexdigest()
        with open(os.path.splitext(path)[0] + DIGEST_SUFFIX, "w") as record:
            record.write(digest + "\n")
    return extensions


setup(
    ext_modules=_mypyc_extensions() + [
        Extension(
            "trajgen.native._kernels",
            sources=["service/trajgen/native/kernels.cc"],
            include_dirs=[_ffi_include_dir()],
            extra_compile_args=_FLAGS,
            language="c++",
            optional=True,
        )
    ]
)
