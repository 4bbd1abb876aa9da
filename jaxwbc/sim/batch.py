"""Batching a function over a leading axis, split over the local XLA devices."""

from __future__ import annotations

import jax
import numpy as np
from jax.sharding import Mesh, PartitionSpec


def batched(fn, devices=None):
    """`jit` of `fn` `vmap`ped over the leading axis of every argument, split over devices.

    With more than one device (see `jaxwbc.runtime.configure(host_device_count=N)`) the
    batch is split with `shard_map`, so that each device runs its share on its own. A
    plain `vmap` with the batch axis sharded by `NamedSharding` was 30x *slower* here:
    the QP's bounded loops reduce their stopping test over the whole batch, which then
    becomes a cross-device reduction at every iteration. The batch size must be a
    multiple of the device count. `check_vma=False`: the QP's batching rule builds
    loop carries that are not annotated as varying over the mesh axis.

    Examples:
        >>> run = batched(lambda p: rollout(scenario, p, plant))  # doctest: +SKIP
        >>> metrics, log = run(batch_of_params)  # doctest: +SKIP
    """
    devices = jax.devices() if devices is None else list(devices)
    vmapped = jax.vmap(fn)
    if len(devices) == 1:
        return jax.jit(vmapped)
    mesh = Mesh(np.asarray(devices), ("batch",))
    spec = PartitionSpec("batch")
    return jax.jit(
        jax.shard_map(vmapped, mesh=mesh, in_specs=spec, out_specs=spec, check_vma=False)
    )
