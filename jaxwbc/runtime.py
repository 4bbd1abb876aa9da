"""Process-level XLA configuration that must happen before jax starts.

jaxlib 0.9-0.10 on CPU runs MJX about 300x slower unless the fusion emitters are off,
and one XLA CPU device uses about one core, so batches are split over several forced
host devices. Both are XLA_FLAGS, read once when jax initialises its backend: they
cannot be changed afterwards and the library never changes them at import time. The
CLI and the test suite call `configure` first; users of the library call it at the top
of their script (or export the same XLA_FLAGS themselves).

A process that runs the controller one step at a time (`jaxwbc run`, `jaxwbc replay`,
`examples/run_exported.py`, a user's own loop around `jaxwbc.export.load`) also wants
`IN_LINE_FLAGS`: XLA:CPU then runs a while loop whose state is small in-line, as one
kernel of generated code, and the exported step is such a loop (`export.artifact.in_line`).
It is left out of the batched processes (sweeps, tuning, evaluation), whose loops carry
whole batches and are better run by XLA's runtime. A process wants the same setting for
the step it records and for its replay, so that both run the same code.

Such a process also wants tcmalloc (`use_tcmalloc`): a call of the in-line step
allocates and frees its buffers, and with glibc's malloc that took about a quarter of
its time (the exported step 1.5x faster with tcmalloc, `docs/robot.md`). An allocator
is chosen when a process starts, so `use_tcmalloc` starts the process again with it
preloaded (`LD_PRELOAD`), before jax has done anything.

Every process also wants jaxlib's LAPACK kernels on one thread (`single_threaded_lapack`,
which `configure` calls). jaxlib takes them from scipy's OpenBLAS, whose worker threads
spin for a while after each call; MJX factorises its mass matrix with them every physics
step, and on two cores the spinning took the cores from XLA's own thread pool (which
already splits the batch): the batched MJX closed loop ran about 1.4x faster on one
LAPACK thread (`docs/benchmarks.md`). The matrices are a few rows, so one thread loses
nothing. numpy's own OpenBLAS (a separate library) keeps its threads.
"""

from __future__ import annotations

import ctypes.util
import os
import sys

CPU_FLAGS = ("--xla_cpu_use_fusion_emitters=false",)
IN_LINE_OPTION = "xla_cpu_small_while_loop_byte_threshold=100000000"
"""XLA:CPU's bound (bytes of loop state) under which it runs a while loop in-line; its
default (1 KiB) is below the exported step's state."""
IN_LINE_FLAGS = (f"--xla_backend_extra_options={IN_LINE_OPTION}",)


def configure(host_device_count: int | None = None, in_line: bool = False) -> str:
    """Add the CPU flags (and optionally a forced host device count) to XLA_FLAGS, and
    run jaxlib's LAPACK kernels on one thread (`single_threaded_lapack`).

    Args:
        host_device_count: number of XLA CPU devices to create, or None to leave the
            default (one). Use the number of cores to shard a batch over all of them.
        in_line: add `IN_LINE_FLAGS`, for a process that runs the exported step one
            call at a time.

    Returns:
        The resulting XLA_FLAGS string.

    Raises:
        RuntimeError: if jax has already initialised a backend, because the flags would
            then silently have no effect.
    """
    if _jax_backend_started():
        raise RuntimeError(
            "jaxwbc.runtime.configure() must run before jax initialises its backend; "
            "call it at the top of the program, before any jax computation"
        )
    existing = os.environ.get("XLA_FLAGS", "")
    os.environ["XLA_FLAGS"] = xla_flags(existing, host_device_count, in_line)
    single_threaded_lapack()
    return os.environ["XLA_FLAGS"]


def _lapack_symbol(*names: str):
    """The first of `names` that the LAPACK jaxlib calls (scipy's) exports, or None."""
    try:
        from scipy.linalg import cython_lapack  # what jaxlib's LAPACK kernels call

        library = ctypes.CDLL(cython_lapack.__file__)  # its symbols and its libraries'
    except (ImportError, OSError):
        return None
    return next((f for f in (getattr(library, n, None) for n in names) if f is not None), None)


def single_threaded_lapack() -> bool:
    """Run the LAPACK that jaxlib calls (scipy's) on one thread; any time, any number of
    times. Returns False where that LAPACK is not an OpenBLAS (MKL, Accelerate: left as
    they are)."""
    setter = _lapack_symbol("scipy_openblas_set_num_threads", "openblas_set_num_threads")
    if setter is None:
        return False
    setter(ctypes.c_int(1))
    return True


def lapack_threads() -> int | None:
    """The thread count of the OpenBLAS behind jaxlib's LAPACK (None: not an OpenBLAS)."""
    getter = _lapack_symbol("scipy_openblas_get_num_threads", "openblas_get_num_threads")
    return None if getter is None else int(getter())


def xla_flags(existing: str = "", host_device_count: int | None = None, in_line=False) -> str:
    """`existing` XLA_FLAGS with the CPU flags added (and the device count set): for a
    process about to start, such as a Ray worker (`jaxwbc.sweep.cluster`)."""
    flags = existing.split()
    for flag in CPU_FLAGS:
        name = flag.split("=")[0]
        if not any(f.split("=")[0] == name for f in flags):
            flags.append(flag)
    if in_line:
        extra = "--xla_backend_extra_options="
        given = [f for f in flags if f.startswith(extra)]
        if not given:
            flags.append(extra + IN_LINE_OPTION)
        elif IN_LINE_OPTION.split("=")[0] not in given[-1]:  # keep the user's other options
            flags[flags.index(given[-1])] = given[-1] + "," + IN_LINE_OPTION
    if host_device_count is not None:
        if host_device_count < 1:
            raise ValueError(f"host_device_count={host_device_count}: must be >= 1")
        flags = [f for f in flags if not f.startswith("--xla_force_host_platform_device_count")]
        flags.append(f"--xla_force_host_platform_device_count={host_device_count}")
    return " ".join(flags)


def available_cores() -> int:
    """Cores this process may run on (what a scheduler or `taskset` granted)."""
    if hasattr(os, "sched_getaffinity"):
        return len(os.sched_getaffinity(0))
    return os.cpu_count() or 1


def _jax_backend_started() -> bool:
    xla_bridge = sys.modules.get("jax._src.xla_bridge")
    return bool(xla_bridge is not None and getattr(xla_bridge, "_backends", None))


TCMALLOC_LIBRARIES = ("tcmalloc_minimal", "tcmalloc")
"""gperftools' allocator, as `ctypes.util.find_library` names it (Debian and Ubuntu:
`apt install libtcmalloc-minimal4`; Fedora: `gperftools-libs`)."""
SYSTEM_MALLOC = "JAXWBC_MALLOC"
"""Set to "system" to keep the C library's malloc (`use_tcmalloc` then does nothing)."""
_RESTARTED = "JAXWBC_TCMALLOC_RESTARTED"  # set for the restarted process: restart once


def tcmalloc_loaded() -> bool:
    """Whether this process's allocator is tcmalloc (a library of its memory map)."""
    try:
        with open("/proc/self/maps") as maps:
            return any("libtcmalloc" in line for line in maps)
    except OSError:
        return False


def find_tcmalloc() -> str | None:
    """The shared library's name the dynamic loader resolves, or None where not installed."""
    for name in TCMALLOC_LIBRARIES:
        found = ctypes.util.find_library(name)
        if found:
            return found
    return None


def use_tcmalloc() -> None:
    """Make this process run on tcmalloc: restart it (same pid, same arguments) with the
    library preloaded where the system has it and it is not loaded yet. Call it first
    thing in `__main__`: the restart runs the program again from the top. Where it cannot
    (not installed, `JAXWBC_MALLOC=system`, a preload that did not take), it returns and
    the process goes on with the system's malloc: `allocator()` says which and why.
    """
    restarted = os.environ.pop(_RESTARTED, None)
    if restarted or tcmalloc_loaded() or os.environ.get(SYSTEM_MALLOC) == "system":
        return
    library = find_tcmalloc()
    if library is None:
        return
    os.environ["LD_PRELOAD"] = f"{library} {os.environ.get('LD_PRELOAD', '')}".strip()
    os.environ[_RESTARTED] = "1"
    sys.stdout.flush()
    sys.stderr.flush()
    os.execv(sys.executable, [sys.executable, *sys.orig_argv[1:]])


def allocator() -> str:
    """One line for a start-up message: which malloc this process runs on, and, where it
    is the system's, why and what it costs."""
    if tcmalloc_loaded():
        return "malloc: tcmalloc"
    if os.environ.get(SYSTEM_MALLOC) == "system":
        return f"malloc: the system's ({SYSTEM_MALLOC}=system)"
    library = find_tcmalloc()
    if library is None:
        return ("malloc: the system's, tcmalloc is not installed (the step runs about "
                "1.5x faster with it: apt install libtcmalloc-minimal4)")  # fmt: skip
    return f"malloc: the system's, {library} is installed but not preloaded (LD_PRELOAD)"


def in_line_enabled() -> bool:
    """Whether this process's XLA_FLAGS run small while loops in-line."""
    return IN_LINE_OPTION.split("=")[0] in os.environ.get("XLA_FLAGS", "")
