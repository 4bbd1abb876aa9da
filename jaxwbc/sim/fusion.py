"""`fusion_friendly(f)`: f rewritten so that XLA:CPU runs it well under `vmap`.

Written for MJX's physics step, whose code is not ours to change. Under `vmap` on CPU it
lost time in two ways, measured on the shipped robot (11 bodies, 9 dofs) at batch 512 on
one core, 8.9 us per environment and step as MJX writes it:

- **Library calls per instance.** LAPACK's potrf and trsm (the mass matrix, the implicit
  integrator) are custom calls that loop over the batch, and a batched dot of 9 x 6
  matrices is one small matrix product per instance. Written elementwise (the forms of
  `jaxwbc.control.linalg`), XLA fuses them with their neighbours.
- **Recomputed producers.** MJX builds each body's quaternion and position as a small
  vector (`concatenate` of scalars) that the next body along the chain reads element by
  element. XLA's loop fusion fuses cheap producers into every consumer, so a kernel for a
  body deep in the arm recomputed the whole chain before it once per element it read:
  kernels of 1536 numbers took 50-90 us. An `optimization_barrier` on each concatenate's
  result makes XLA compute it once and store it.

Both together: 5.4 us instead of 8.9, and the closed loop on the MJX plant ran
1.35-1.5x faster (docs/benchmarks.md). The result equals f's to rounding (tests/test_fusion.py
against f itself, tests/test_sim.py on the plant).
"""

from __future__ import annotations

import functools
import math

import jax
import jax.numpy as jnp
from jax.extend import core as jax_core

from jaxwbc.control import linalg

# Past these sizes (per instance, before any vmap) the library call is the faster one and
# the unrolled forms' trace grows as n^2 (triangular solve) and n^3 (Cholesky).
SMALL_DOT_PRODUCTS = 4096  # multiplications of one dot_general
SMALL_FACTOR_SIZE = 16  # n of an (n, n) Cholesky factor or triangular solve


def fusion_friendly(f):
    """`f` with its small linear algebra written elementwise and each concatenate's
    result materialised (see the module docstring for why); equal to f to rounding.

    It traces f to a jaxpr and evaluates it, inlining nested `jit`s and rewriting, among
    their equations:
    - `dot_general` of floating dtype with at most SMALL_DOT_PRODUCTS multiplications:
      multiply and sum (any batch and contracting dimensions);
    - `cholesky` and `triangular_solve` of at most SMALL_FACTOR_SIZE rows:
      `linalg.cholesky` and unrolled forward or back substitution;
    - `concatenate`: its result behind an `optimization_barrier`.
    Everything else is bound as it is, including the bodies of loops, conditionals and
    custom derivatives (they keep their dots). The result is ordinary JAX: jit-, vmap-
    and grad-able like f. Its gradient is that of the rewritten arithmetic, f's to
    rounding for a function of symmetric matrices built as such (a mass matrix); for a
    factor of an arbitrary matrix it differs off the symmetric part (LAPACK's rule spreads
    it over both triangles, the unrolled factor reads the lower one).

    Examples:
        >>> import jax.numpy as jnp
        >>> m = jnp.array([[4.0, 2.0], [2.0, 3.0]])
        >>> fusion_friendly(jnp.linalg.cholesky)(m).tolist() == jnp.linalg.cholesky(m).tolist()
        True
    """

    @functools.wraps(f)
    def rewritten(*args):
        flat, tree = jax.tree.flatten(args)
        jaxpr, out_shape = jax.make_jaxpr(
            lambda *leaves: f(*jax.tree.unflatten(tree, leaves)), return_shape=True
        )(*flat)
        outs = _evaluate(jaxpr.jaxpr, jaxpr.consts, flat)
        return jax.tree.unflatten(jax.tree.structure(out_shape), outs)

    return rewritten


def _evaluate(jaxpr, consts, args):
    env = {}

    def read(var):
        return var.val if isinstance(var, jax_core.Literal) else env[var]

    env.update(zip(jaxpr.constvars, consts, strict=True))
    env.update(zip(jaxpr.invars, args, strict=True))
    for eqn in jaxpr.eqns:
        ins = [read(v) for v in eqn.invars]
        # f's scope names, so that a profile still attributes the time to f's parts
        with jax.named_scope(str(eqn.source_info.name_stack) or "fusion_friendly"):
            outs = _evaluate_equation(eqn, ins)
        env.update(zip(eqn.outvars, outs, strict=True))
    return [read(v) for v in jaxpr.outvars]


def _evaluate_equation(eqn, ins) -> list:
    rule = _RULES.get(eqn.primitive.name)
    outs = rule(eqn, ins) if rule is not None else None
    if outs is None and eqn.primitive.name == "jit":
        inner = eqn.params["jaxpr"]
        outs = _evaluate(inner.jaxpr, inner.consts, ins)
    if outs is None:
        outs = _bind(eqn, ins)
    return outs


def _bind(eqn, ins) -> list:
    with eqn.ctx.manager:  # as jax's own eval_jaxpr binds (jax 0.9)
        outs = eqn.primitive.bind(*ins, **eqn.primitive.get_bind_params(eqn.params))
    return outs if eqn.primitive.multiple_results else [outs]


def _floating(*arrays) -> bool:
    return all(jnp.issubdtype(a.dtype, jnp.floating) for a in arrays)


def _materialised(eqn, ins):
    return list(jax.lax.optimization_barrier(tuple(_bind(eqn, ins))))


def _dot_general_as_sum(eqn, ins):
    lhs, rhs = ins
    (lhs_contract, rhs_contract), (lhs_batch, rhs_batch) = eqn.params["dimension_numbers"]
    lhs_free = [i for i in range(lhs.ndim) if i not in lhs_contract and i not in lhs_batch]
    rhs_free = [i for i in range(rhs.ndim) if i not in rhs_contract and i not in rhs_batch]
    products = math.prod(lhs.shape) * math.prod(rhs.shape[i] for i in rhs_free)
    if not _floating(lhs, rhs) or products > SMALL_DOT_PRODUCTS:
        return None
    # (batch, lhs free, contracted) times (batch, rhs free, contracted), summed
    a = jnp.transpose(lhs, (*lhs_batch, *lhs_free, *lhs_contract))
    b = jnp.transpose(rhs, (*rhs_batch, *rhs_free, *rhs_contract))
    batch = a.shape[: len(lhs_batch)]
    a_free = a.shape[len(batch) : len(batch) + len(lhs_free)]
    b_free = b.shape[len(batch) : len(batch) + len(rhs_free)]
    k = math.prod(a.shape[len(batch) + len(lhs_free) :])
    a = a.reshape(*batch, math.prod(a_free), 1, k)
    b = b.reshape(*batch, 1, math.prod(b_free), k)
    out = jnp.sum(a * b, axis=-1).reshape(*batch, *a_free, *b_free)
    return [out.astype(eqn.outvars[0].aval.dtype)]


def _unrolled_cholesky(eqn, ins):
    (a,) = ins
    if not _floating(a) or a.shape[-1] > SMALL_FACTOR_SIZE:
        return None
    return [jnp.vectorize(linalg.cholesky, signature="(n,n)->(n,n)")(a)]


def _unrolled_triangular_solve(eqn, ins):
    a, b = ins
    if not _floating(a, b) or a.shape[-1] > SMALL_FACTOR_SIZE:
        return None
    params = eqn.params  # real matrices: conjugate_a changes nothing
    transpose = params["transpose_a"]
    if not params["left_side"]:  # x op(a) = b  <=>  op(a)^T x^T = b^T
        b = jnp.swapaxes(b, -1, -2)
        transpose = not transpose
    matrix = jnp.swapaxes(a, -1, -2) if transpose else a
    lower = params["lower"] != transpose
    x = _substitute(matrix, b, lower, params["unit_diagonal"])
    return [x if params["left_side"] else jnp.swapaxes(x, -1, -2)]


def _substitute(matrix, b, lower: bool, unit_diagonal: bool):
    """x with matrix @ x = b, matrix (..., n, n) triangular, b (..., n, m): row by row."""
    n = matrix.shape[-1]
    rows = [None] * n
    for i in range(n) if lower else reversed(range(n)):
        solved = range(i) if lower else range(i + 1, n)
        row = b[..., i, :]
        for j in solved:
            row = row - matrix[..., i, j, None] * rows[j]
        rows[i] = row if unit_diagonal else row / matrix[..., i, i, None]
    return jnp.stack(rows, axis=-2)


_RULES = {
    "concatenate": _materialised,
    "dot_general": _dot_general_as_sum,
    "cholesky": _unrolled_cholesky,
    "triangular_solve": _unrolled_triangular_solve,
}
