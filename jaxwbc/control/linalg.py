"""Small dense products written as multiply-and-sum, the one matrix helper of the package.

XLA on CPU runs each `dot` as a separate library call of about a microsecond, and
batches of tiny dots under `vmap` about ten times slower than the same arithmetic
written elementwise, which XLA fuses with its neighbours (measured: a chain of eight
4x4 products at batch 1024 took 1.17 ms as dots, 0.11 ms this way). The kinematics, the
barrier rows, the QP assembly and the QP solver's iterations all use these.
"""

from __future__ import annotations

import jax
import jax.numpy as jnp


def mm(a: jax.Array, b: jax.Array) -> jax.Array:
    """a @ b for vectors and matrices (1-D or 2-D each), as multiply-and-sum."""
    if a.ndim == 1:
        return jnp.sum(a[:, None] * b, axis=0)
    if b.ndim == 1:
        return jnp.sum(a * b[None, :], axis=1)
    return jnp.sum(a[:, :, None] * b[None, :, :], axis=1)


def dot(a: jax.Array, b: jax.Array) -> jax.Array:
    """Inner products along the last axis (row by row for matrices)."""
    return jnp.sum(a * b, axis=-1)
