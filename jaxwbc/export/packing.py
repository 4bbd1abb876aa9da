"""Flat named views of the controller's pytrees and the packed vectors built from them.

`flatten` names every leaf of a NamedTuple / dataclass pytree by its path
("obs.wrench", "params.admittance.alpha_a"); `layout` says where each named array lies
in a packed vector (offset, shape, kind, unit, frame); `pack` / `unpack` convert. The
order is the sorted names, the order in which jax flattens a dict, so a layout computed
from `jax.eval_shape` agrees with the one `pack` writes.
"""

from __future__ import annotations

from collections.abc import Mapping

import jax
import jax.numpy as jnp
import numpy as np

from jaxwbc.control.pytree import kind_of


def _path_name(path) -> str:
    return ".".join(str(getattr(key, "name", getattr(key, "key", key))) for key in path)


def flatten(prefix: str, tree) -> dict[str, jax.Array]:
    """{"prefix.field[.sub]": leaf} for a NamedTuple / dataclass pytree."""
    leaves = jax.tree_util.tree_flatten_with_path(tree)[0]
    return {f"{prefix}.{_path_name(path)}": leaf for path, leaf in leaves}


def unflatten(prefix: str, template, named: Mapping[str, jax.Array]):
    """Inverse of `flatten`, with the structure (and static fields) of `template`."""
    paths, treedef = jax.tree_util.tree_flatten_with_path(template)
    return jax.tree_util.tree_unflatten(
        treedef, [named[f"{prefix}.{_path_name(path)}"] for path, _ in paths]
    )


def layout(named: Mapping[str, jax.Array], docs: Mapping[str, tuple[str, str]]) -> dict:
    """Header entry of one packed vector: its size and where each named array lies.

    Names are laid out in sorted order, the order in which jax flattens a dict, so a
    layout computed from `jax.eval_shape` agrees with the one `pack` writes.
    """
    fields, offset = [], 0
    for name, value in sorted(named.items()):
        field = name.split(".", 1)[-1].split(".")[0]
        unit, frame = docs.get(field, ("", ""))
        dtype = jnp.dtype(value.dtype)
        kind = kind_of(dtype)
        size = int(np.prod(value.shape))
        fields.append(
            {"name": name, "offset": offset, "shape": list(value.shape), "kind": kind,
             "dtype": str(dtype), "unit": unit, "frame": frame}
        )  # fmt: skip
        offset += size
    return {"size": offset, "fields": fields}


def pack(named: Mapping[str, jax.Array], dtype) -> jax.Array:
    """Ravel and concatenate named arrays, in sorted name order, into one vector."""
    return jnp.concatenate(
        [jnp.ravel(jnp.asarray(named[name])).astype(dtype) for name in sorted(named)]
    )


def slots(vector_layout: Mapping) -> list[tuple[str, slice, tuple, str, str]]:
    """(name, slice, shape, kind, dtype) of every field of a packed vector, in order: a
    caller that packs or unpacks every step computes them once."""
    return [
        (f["name"], slice(f["offset"], f["offset"] + int(np.prod(f["shape"]))),
         tuple(f["shape"]), f["kind"], f["dtype"])
        for f in vector_layout["fields"]
    ]  # fmt: skip


def unpack(vector, vector_layout: Mapping | list) -> dict:
    """Inverse of `pack`: the named arrays, back in their own shapes and dtypes.

    `vector_layout` is a header's layout or its precomputed `slots`. A float field of
    the vector's own dtype is a view of `vector`, not a copy."""
    fields = vector_layout if isinstance(vector_layout, list) else slots(vector_layout)
    named = {}
    for name, where, shape, kind, dtype in fields:
        chunk = vector[where].reshape(shape)
        if kind != "float":  # integers and booleans travel as exact floats
            chunk = chunk.round()
        named[name] = chunk.astype(dtype, copy=False)
    return named
