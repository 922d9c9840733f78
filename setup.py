"""Builds trajgen's CPU kernels (service/trajgen/native/kernels.cc) against jaxlib's XLA FFI headers.

Everything else about the package is in pyproject.toml. The extension is optional: where it cannot
be compiled (no C++ compiler), the package installs without it and serves with the pure-JAX
functions (`trajgen.native.available()` says which; tests/native checks it is built here).
"""

import importlib.util
import os
import platform

from setuptools import Extension, setup


def _ffi_include_dir() -> str:
    """jaxlib's C++ headers (what `jax.ffi.include_dir()` returns), found without importing jax."""
    spec = importlib.util.find_spec("jaxlib")
    if spec is None or spec.origin is None:
        raise RuntimeError("building trajgen's kernels needs jaxlib (a build requirement)")
    return os.path.join(os.path.dirname(spec.origin), "include")


# -fno-math-errno and -fno-trapping-math let the loops with selects and conversions vectorise
# (nothing reads errno or the floating-point exception flags); no -ffast-math: the rounding
# tricks and NaN checks need IEEE arithmetic.
_FLAGS = ["-O3", "-std=c++17", "-fopenmp-simd", "-fno-math-errno", "-fno-trapping-math"]
if platform.machine() in ("x86_64", "AMD64"):
    _FLAGS.append("-mtune=generic")

setup(
    ext_modules=[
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
