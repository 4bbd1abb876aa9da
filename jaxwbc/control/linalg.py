"""Small dense linear algebra written as elementwise arithmetic, the one matrix helper of
the package.

XLA on CPU runs each `dot` as a separate library call of about a microsecond, and
batches of tiny dots under `vmap` about ten times slower than the same arithmetic
written elementwise, which XLA fuses with its neighbours (measured: a chain of eight
4x4 products at batch 1024 took 1.17 ms as dots, 0.11 ms this way). The kinematics, the
barrier rows, the QP assembly and the QP solver's warm start and iterations all use these.

The Cholesky factor and the triangular inverse are unrolled for the same reason, and for
one more: LAPACK's potrf and trsm are custom calls, and a custom call splits the
compiled step into separate kernels, which keeps XLA:CPU from running the whole step
in-line as one (`jaxwbc.runtime`'s in-line option). For the QP's working sets (at most
the number of variables, 14 for the controller) the unrolled loops are a few hundred
fused operations.

`jaxwbc.sim.fusion.fusion_friendly` applies the same to code that is not ours (MJX's
physics step), with these forms.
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


def cholesky(a: jax.Array) -> jax.Array:
    """Lower Cholesky factor of a small symmetric positive definite matrix, unrolled
    (column by column, Cholesky-Banachiewicz). Like LAPACK's, a matrix that is not
    positive definite gives a non-finite factor."""
    n = a.shape[-1]
    factor = jnp.zeros_like(a)
    for j in range(n):
        row = factor[j, :j]
        pivot = jnp.sqrt(a[j, j] - jnp.sum(row * row))
        below = (a[j + 1 :, j] - jnp.sum(factor[j + 1 :, :j] * row[None, :], axis=1)) / pivot
        factor = factor.at[j, j].set(pivot).at[j + 1 :, j].set(below)
    return factor


def lower_triangular_inverse(factor: jax.Array) -> jax.Array:
    """The inverse of a small lower triangular matrix, by unrolled forward substitution
    (row i of the inverse from the rows above it)."""
    n = factor.shape[-1]
    inverse = jnp.zeros_like(factor)
    for i in range(n):
        row = -jnp.sum(factor[i, :i, None] * inverse[:i, :], axis=0)
        inverse = inverse.at[i].set((row.at[i].add(1.0)) / factor[i, i])
    return inverse
