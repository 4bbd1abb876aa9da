"""The native QP backend (`jaxwbc/control/qp_native.cc`), compiled by `pip install .`.

Everything else about the package is in pyproject.toml. The extension is a plain shared
library that `jaxwbc.control.qp_native` loads with ctypes and registers with XLA's FFI;
its headers come with jaxlib (a build requirement). A failed build is not a failed
install: the package then runs the JAX backend and says so once.
"""

import pathlib
import sys

from setuptools import Extension, setup
from setuptools.command.build_ext import build_ext


def _ffi_include_dir() -> str:
    import importlib.util

    spec = importlib.util.find_spec("jaxlib")
    if spec is None or not spec.submodule_search_locations:
        raise RuntimeError("jaxlib is not installed in the build environment")
    return str(pathlib.Path(next(iter(spec.submodule_search_locations))) / "include")


# Reassociation lets GCC vectorise the small dot products (the order of a sum changes
# its last bits only); infinities and NaN keep their meaning (no -ffinite-math-only):
# the bounds use them. -fno-wrapv undoes the -fwrapv of Python's own CFLAGS, which
# setuptools puts first: with signed overflow defined, GCC could not strength-reduce or
# vectorise the loops over `s * K + r` (the batched solve 1.3-1.4x slower).
COMPILE_ARGS = ["-O3", "-std=c++17", "-fno-math-errno", "-fassociative-math", "-fno-signed-zeros",
                "-fno-trapping-math", "-funroll-loops", "-fno-wrapv"]  # fmt: skip


class OptionalBuildExt(build_ext):
    def build_extension(self, ext):
        try:
            ext.include_dirs.append(_ffi_include_dir())
            super().build_extension(ext)
        except Exception as error:  # no compiler, no headers: the JAX backend then
            print(f"jaxwbc: the native QP was not built ({error}); the JAX QP will be used",
                  file=sys.stderr)  # fmt: skip


setup(
    ext_modules=[
        Extension(
            "jaxwbc.control._qp_native",
            sources=["jaxwbc/control/qp_native.cc"],
            depends=["jaxwbc/control/qp_native_solver.h"],
            language="c++",
            extra_compile_args=COMPILE_ARGS,
        )
    ],
    cmdclass={"build_ext": OptionalBuildExt},
)
