"""Small helpers shared by the package's pytrees (Robot, Params, Scenario, plants)."""

from __future__ import annotations

import dataclasses

import jax
import jax.numpy as jnp
import numpy as np


def static_field(default=None):
    """A dataclass field that `register_dataclass` keeps out of the leaves (a static)."""
    return dataclasses.field(default=default, metadata={"static": True})


def as_dtype(value, dtype) -> jax.Array:
    """`value` as an array of `dtype`, read through float64 so no precision is lost first."""
    return jnp.asarray(np.asarray(value, dtype=np.float64), dtype=dtype)


def kind_of(dtype) -> str:
    """A leaf's kind in a packed vector's layout: "bool", "int" or "float" (ints and
    bools travel in it as exact floats)."""
    dtype = np.dtype(dtype)
    if dtype == np.bool_:
        return "bool"
    return "int" if np.issubdtype(dtype, np.integer) else "float"
