"""Batching a function over a leading axis, split over the local XLA devices: the
batch's lanes padded to the devices, and the operator draws' keys of each setting."""

from __future__ import annotations

import jax
import numpy as np
from jax.sharding import Mesh, NamedSharding, PartitionSpec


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
    return split_over(jax.vmap(fn), devices)


def split_over(fn, devices=None, whole=()):
    """`jit` of `fn`, a function of batches (leading axis) that returns batches, with the
    batch split over `devices` (`shard_map`, as `batched` says): each device runs `fn` on
    its share. The arguments at the positions `whole` go whole to every device (the
    operator draws that every setting of a batch shares). The batch size must be a
    multiple of the device count; with one device this is `jit(fn)`."""
    devices = jax.devices() if devices is None else list(devices)
    if len(devices) == 1:
        return jax.jit(fn)
    mesh = Mesh(np.asarray(devices), ("batch",))

    def spec(i: int) -> PartitionSpec:
        return PartitionSpec() if i in whole else PartitionSpec("batch")

    def split(*args):
        specs = tuple(spec(i) for i in range(len(args)))
        return jax.shard_map(fn, mesh=mesh, in_specs=specs, out_specs=PartitionSpec("batch"),
                             check_vma=False)(*args)  # fmt: skip

    compiled = jax.jit(split)

    def call(*args):
        # Placed as the split will use them: jit compiles per input sharding, and a
        # result fed back (a tuning's next step) would otherwise compile it a second time.
        return compiled(*(jax.device_put(arg, NamedSharding(mesh, spec(i)))
                          for i, arg in enumerate(args)))  # fmt: skip

    call._cache_size = compiled._cache_size  # as a jitted function's: its compiles
    return call


def devices_for(batch: int, devices=None) -> list:
    """The most of `devices` (default: the local ones) that split `batch` evenly."""
    devices = jax.devices() if devices is None else list(devices)
    return devices[: max(k for k in range(1, len(devices) + 1) if batch % k == 0)]


def padded_indices(first: int, count: int, end: int, devices) -> np.ndarray:
    """The items `first`, `first + 1`, ... of a batch of `count`, rounded up to a multiple
    of the devices (`batched` splits evenly), the extra lanes copies of item `end - 1`:
    one compiled function serves every batch; the caller drops the copies' results."""
    lanes = -(-count // len(devices)) * len(devices)
    return np.minimum(np.arange(first, first + lanes), end - 1)


def draw_keys(seed: int, *streams, count: int):
    """`count` PRNG keys of the stream `streams` (ints, traced or not) of `seed`: each
    stream is folded into the seed's key in turn, so every setting, scenario or purpose
    draws its own operators, the same in every run."""
    key = jax.random.key(seed)
    for stream in streams:
        key = jax.random.fold_in(key, stream)
    return jax.random.split(key, count)
