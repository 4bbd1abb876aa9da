"""The native backend of `qp`: its Goldfarb–Idnani solve in C++ behind the XLA FFI.

`qp_native.cc` is `qp._warm_state` (or `qp._cold_state`), then `qp._iterate` (the
add/drop steps, then the refinement) for a whole batch in one custom call: under
`jax.vmap` the call receives the batch (`vmap_method="broadcast_all"`) and runs each
instance for exactly the steps it needs, where the JAX backend's lanes
(`qp._iterate_many`) come close to that at the cost of gathers and scatters. The warm
start factorises only the working set's rows, where batched JAX factorises every
instance's whole (K, K) system (at batch 512 that was more than a quarter of the
kinematic closed loop's time). Everything around the solve stays in JAX and is shared
by both backends: the scaling, the sanitising of bad input, the back-transform and the
implicit gradient (`qp._solve_bwd` reads only the solution). So the backends agree to
rounding and the gradient needs nothing from C++.

`pip install .` compiles it (`setup.py`; the FFI's headers come with jaxlib, a build
requirement). Where that failed (no compiler), `available()` is False, `unavailable_reason`
says why and `qp` uses the JAX backend. The library is found next to this module and
registered with XLA on first use, in every process that uses it (Ray workers included).
"""

from __future__ import annotations

import ctypes
import functools
import importlib.machinery
import os
import pathlib

import jax
import jax.numpy as jnp
import numpy as np

from jaxwbc.errors import ConfigError

TARGET = "jaxwbc_qp_solve"
_STEM = "_qp_native"
ISA_VARIABLE = "JAXWBC_QP_NATIVE_ISA"
"""Set to "portable" for the solver's build that runs on any x86-64 (otherwise its AVX2 +
FMA build where the CPU has them, whose last bits differ: FMA rounds once, not twice).
Read when a solve is traced."""


def _library_path() -> pathlib.Path | None:
    here = pathlib.Path(__file__).parent
    for suffix in importlib.machinery.EXTENSION_SUFFIXES:
        path = here / f"{_STEM}{suffix}"
        if path.exists():
            return path
    return None


@functools.cache
def _load() -> tuple[bool, str]:
    path = _library_path()
    if path is None:
        return False, "the native QP library was not built (pip install . builds it with g++)"
    try:
        library = ctypes.CDLL(str(path))
        handler = jax.ffi.pycapsule(library.JaxwbcQpSolve)
        jax.ffi.register_ffi_target(TARGET, handler, platform="cpu")
    except (OSError, AttributeError) as error:  # a broken or foreign build
        return False, f"the native QP library {path.name} did not load: {error}"
    return True, ""


def available() -> bool:
    """Whether the native library is built and registered in this process."""
    return _load()[0]


def unavailable_reason() -> str:
    """Why `available()` is False ("" when it is True)."""
    return _load()[1]


def portable_isa() -> bool:
    """Whether solves traced now use the portable build (`ISA_VARIABLE`)."""
    value = os.environ.get(ISA_VARIABLE, "")
    if value not in ("", "portable", "best"):
        raise ConfigError(ISA_VARIABLE, value, "'portable', 'best' or unset")
    return value == "portable"


def solve(rows, z0, cold, act0, status, nb: int, dep_tol: float, max_iter: int, refine_steps: int):
    """`qp._iterate(rows, z0, nb, options, st0)` in C++, st0 being `qp._warm_state` from
    the active set `act0` (or `cold`, the cold state, where `act0` is None): the state
    after the loop and the refinement (a `qp._State`; `M`, `N`, `sact`, `p`, `p_sgn` and
    `y_p` are `cold`'s, which nothing reads after the solve). `status`: the status to
    start from (`qp._RUNNING`, or where no iteration is to run the one to return)."""
    if not available():
        raise RuntimeError(unavailable_reason())
    dtype = z0.dtype
    packed_rows = jnp.stack(
        [rows.lo, rows.hi, rows.norm, rows.thr_lo, rows.thr_hi, rows.fixed.astype(dtype)], axis=-2
    )
    warm = act0 is not None
    act0 = (act0 if warm else jnp.zeros_like(cold.act)).astype(jnp.int32)  # read if warm
    outputs = (cold.z, cold.lam, cold.srow, cold.act, cold.it, cold.status)
    shapes = [jax.ShapeDtypeStruct(a.shape, a.dtype) for a in outputs]
    call = jax.ffi.ffi_call(TARGET, shapes, vmap_method="broadcast_all")
    z, lam, srow, act, it, status = call(
        rows.C, packed_rows, z0, act0, status.astype(jnp.int32),
        nb=np.int64(nb), slots=np.int64(cold.M.shape[-1]), warm=warm,
        dep_tol=np.float64(dep_tol), max_iter=np.int64(max_iter),
        refine_steps=np.int64(refine_steps), portable_isa=portable_isa(),
    )  # fmt: skip
    return cold._replace(z=z, lam=lam, srow=srow, act=act, it=it, status=status)
