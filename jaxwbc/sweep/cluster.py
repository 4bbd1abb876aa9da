"""Sweeps on a Ray cluster: one Ray task per chunk, results back to the driver.

    jaxwbc sweep SPEC --out DIR --ray auto       # the cluster at RAY_ADDRESS (as Ray's tools)
    jaxwbc sweep SPEC --out DIR --ray local      # start a one-machine cluster in-process
    jaxwbc sweep SPEC --out DIR --ray HOST:6379  # a given cluster

Each chunk runs the function the sweep hands the executor (`jaxwbc.sweep.run.compute_chunk`)
as a task that asks for `task_cpus` CPUs and shards its chunk over as many XLA CPU
devices: the task's worker process is
started with the matching XLA_FLAGS (`runtime_env`), so jax in it sees them when it
starts its backend. The compiled chunk function is cached per worker process, so a
worker compiles once and then serves task after task. A task whose worker or node dies
is retried by Ray (`MAX_RETRIES`); the driver writes each result as a chunk file when it
arrives and claims chunks before submitting them (`jaxwbc.sweep.claims`), so the table
ends with every setting exactly once. Workers need jaxwbc installed (the same version
as the driver); they need no shared filesystem.

Ray is an optional dependency: `pip install "jaxwbc[ray]"`.
"""

from __future__ import annotations

import os
import socket
import time
import warnings

import jax

from jaxwbc import runtime
from jaxwbc.errors import ConfigError, UserError

MAX_RETRIES = 3
INSTALL_HINT = 'install it with: pip install "jaxwbc[ray]"'


def import_ray():
    """The `ray` module, or a one-line `UserError` that says how to install it."""
    try:
        import ray
    except ImportError:
        raise UserError(f"--ray needs Ray, which is not installed; {INSTALL_HINT}") from None
    return ray


def connect(address: str):
    """Connect to (or start) the cluster `address` names; return the `ray` module."""
    ray = import_ray()
    if ray.is_initialized():  # the caller connected already (a notebook, a test)
        return ray
    options = {"include_dashboard": False, "log_to_driver": False}
    with warnings.catch_warnings():
        # Ray starts its processes with fork + exec, which is safe with jax's threads
        warnings.filterwarnings(
            "ignore", message=r"os\.fork\(\) was called", category=RuntimeWarning
        )
        if address == "local":
            ray.init(num_cpus=runtime.available_cores(), **options)
        elif address == "auto":
            ray.init(address=os.environ.get("RAY_ADDRESS") or "auto", **options)
        else:
            ray.init(address=address, **options)
    return ray


def _chunk_task(compute, spec, index: int, x64: bool):
    """The body of one Ray task (runs in a worker process)."""
    jax.config.update("jax_enable_x64", x64)
    runtime.single_threaded_lapack()  # the worker's XLA_FLAGS came with its runtime_env
    started = time.perf_counter()
    devices = jax.devices()
    columns = compute(spec, index, devices)
    record = {"seconds": time.perf_counter() - started, "devices": len(devices),
              "where": f"ray:{socket.gethostname()}:{os.getpid()}"}  # fmt: skip
    return columns, record


class RayExecutor:
    """Submits chunk tasks to a Ray cluster and hands back their results.

    `compute(spec, index, devices) -> columns` is what each task runs (the sweep's
    `compute_chunk`): a module-level function, which Ray sends by reference.
    """

    def __init__(self, address: str, compute, task_cpus: int = 1):
        if not isinstance(task_cpus, int) or task_cpus < 1:
            raise ConfigError("--task-cpus", task_cpus, "an integer >= 1")
        self.ray = connect(address)

        self.x64 = bool(jax.config.jax_enable_x64)
        self.task_cpus = task_cpus
        self.compute = compute
        cpus = int(self.ray.cluster_resources().get("CPU", 0))
        if cpus < task_cpus:
            raise ConfigError("--task-cpus", task_cpus, f"at most the cluster's {cpus} CPUs")
        # enough tasks in flight to keep every worker busy while results come back
        self.window = 2 * max(1, cpus // task_cpus)
        env = {"XLA_FLAGS": runtime.xla_flags("", host_device_count=task_cpus)}
        self._task = self.ray.remote(
            num_cpus=task_cpus, max_retries=MAX_RETRIES, runtime_env={"env_vars": env}
        )(_chunk_task)

    def describe(self) -> dict:
        return {"ray_cpus": int(self.ray.cluster_resources().get("CPU", 0)),
                "task_cpus": self.task_cpus}  # fmt: skip

    def submit(self, spec, index: int):
        return self._task.remote(self.compute, spec, index, self.x64)

    def wait(self, refs: list, timeout: float):
        """[(ref, result)] of the tasks among `refs` that finished within `timeout`."""
        ready, _ = self.ray.wait(refs, num_returns=1, timeout=timeout)
        return [(ref, self.ray.get(ref)) for ref in ready]
