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
"""

from __future__ import annotations

import os
import sys

CPU_FLAGS = ("--xla_cpu_use_fusion_emitters=false",)
IN_LINE_OPTION = "xla_cpu_small_while_loop_byte_threshold=100000000"
"""XLA:CPU's bound (bytes of loop state) under which it runs a while loop in-line; its
default (1 KiB) is below the exported step's state."""
IN_LINE_FLAGS = (f"--xla_backend_extra_options={IN_LINE_OPTION}",)


def configure(host_device_count: int | None = None, in_line: bool = False) -> str:
    """Add the CPU flags (and optionally a forced host device count) to XLA_FLAGS.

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
    return os.environ["XLA_FLAGS"]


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


def in_line_enabled() -> bool:
    """Whether this process's XLA_FLAGS run small while loops in-line."""
    return IN_LINE_OPTION.split("=")[0] in os.environ.get("XLA_FLAGS", "")
