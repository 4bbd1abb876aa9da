"""`fusion_friendly`: the rewritten function against the one it rewrites, whose dots,
Cholesky factorisations and triangular solves XLA and LAPACK compute (the reference)."""

from __future__ import annotations

import itertools

import jax
import jax.numpy as jnp
import numpy as np
import pytest

from jaxwbc.sim.fusion import fusion_friendly

REWRITTEN = {"dot_general", "cholesky", "triangular_solve"}


def _primitives(f, *args) -> set[str]:
    names = set()

    def walk(jaxpr):
        for eqn in jaxpr.eqns:
            names.add(eqn.primitive.name)
            for param in eqn.params.values():
                if hasattr(param, "jaxpr") and hasattr(param, "consts"):
                    walk(param.jaxpr)

    walk(jax.make_jaxpr(f)(*args).jaxpr)
    return names


def _random(key, *shape):
    return jax.random.normal(jax.random.key(key), shape, jnp.float64)


@pytest.mark.parametrize(
    "shapes, dimension_numbers",
    [
        (((9, 6), (6, 9)), (((1,), (0,)), ((), ()))),  # matrix product
        (((9, 9), (9,)), (((1,), (0,)), ((), ()))),  # matrix-vector
        (((11, 9, 3), (11, 3)), (((2,), (1,)), ((0,), (0,)))),  # batched, as MJX's
        (((4, 3, 5, 2), (6, 5, 4, 3)), (((1, 2), (3, 1)), ((0,), (2,)))),  # transposed dims
        (((0, 9), (9,)), (((1,), (0,)), ((), ()))),  # empty
    ],
)
def test_a_small_dot_becomes_a_sum_and_equals_xlas_dot(shapes, dimension_numbers):
    lhs, rhs = _random(0, *shapes[0]), _random(1, *shapes[1])
    f = lambda a, b: jax.lax.dot_general(a, b, dimension_numbers)  # noqa: E731
    rewritten = fusion_friendly(f)
    assert "dot_general" not in _primitives(rewritten, lhs, rhs)
    np.testing.assert_allclose(rewritten(lhs, rhs), f(lhs, rhs), rtol=1e-13, atol=1e-13)


def test_a_large_dot_and_an_integer_dot_stay_dots():
    big = _random(0, 64, 128)
    ints = jnp.arange(12).reshape(3, 4)
    f = lambda a, i: (a @ a.T, i @ i.T)  # noqa: E731
    assert "dot_general" in _primitives(fusion_friendly(lambda a: f(a, ints)[0]), big)
    assert "dot_general" in _primitives(fusion_friendly(lambda i: f(big, i)[1]), ints)
    np.testing.assert_array_equal(fusion_friendly(f)(big, ints)[1], ints @ ints.T)


@pytest.mark.parametrize(
    "left_side, lower, transpose_a, unit_diagonal",
    list(itertools.product([True, False], repeat=4)),
)
def test_a_triangular_solve_equals_lapacks(left_side, lower, transpose_a, unit_diagonal):
    a = jnp.tril(_random(0, 2, 7, 7)) + 4.0 * jnp.eye(7)[None]
    a = a if lower else jnp.swapaxes(a, -1, -2)
    b = _random(1, 2, 7, 3) if left_side else _random(1, 2, 3, 7)

    def f(a, b):
        return jax.lax.linalg.triangular_solve(
            a, b, left_side=left_side, lower=lower, transpose_a=transpose_a,
            unit_diagonal=unit_diagonal,
        )  # fmt: skip

    rewritten = fusion_friendly(f)
    assert "triangular_solve" not in _primitives(rewritten, a, b)
    np.testing.assert_allclose(rewritten(a, b), f(a, b), rtol=1e-12, atol=1e-12)


def test_cho_solve_and_its_gradient_equal_lapacks_batched_and_under_vmap():
    """What MJX calls: cho_factor and cho_solve on a mass matrix, here batched two ways.

    The gradient is taken through a symmetric matrix built from `a`, as a mass matrix is:
    with respect to the matrix itself it is not unique (LAPACK's rule spreads it over
    both triangles, the unrolled factor reads the lower one)."""

    def f(a, v):
        m = jnp.swapaxes(a, -1, -2) @ a + 9.0 * jnp.eye(9).reshape((1,) * (a.ndim - 2) + (9, 9))
        factor = jax.scipy.linalg.cho_factor(m, lower=True)
        return jax.scipy.linalg.cho_solve(factor, v) + jnp.linalg.cholesky(m) @ v

    a, v = _random(0, 5, 9, 9), _random(1, 5, 9, 1)
    rewritten = fusion_friendly(f)
    assert not REWRITTEN & _primitives(rewritten, a, v)
    np.testing.assert_allclose(rewritten(a, v), f(a, v), rtol=1e-12, atol=1e-12)
    batched = jax.jit(jax.vmap(rewritten))
    np.testing.assert_allclose(batched(a, v), jax.vmap(f)(a, v), rtol=1e-12, atol=1e-12)
    loss = lambda g: lambda a, v: jnp.sum(g(a, v) ** 2)  # noqa: E731
    for ours, reference in zip(
        jax.grad(loss(rewritten), argnums=(0, 1))(a, v),
        jax.grad(loss(f), argnums=(0, 1))(a, v),
        strict=True,
    ):
        np.testing.assert_allclose(ours, reference, rtol=1e-10, atol=1e-12)


def test_a_matrix_that_is_not_positive_definite_gives_a_non_finite_factor_as_lapack():
    m = jnp.diag(jnp.asarray([1.0, -1.0, 2.0]))
    assert not bool(jnp.all(jnp.isfinite(fusion_friendly(jnp.linalg.cholesky)(m))))
    assert not bool(jnp.all(jnp.isfinite(jnp.linalg.cholesky(m))))


def test_the_bodies_of_loops_are_left_as_they_are():
    """Documented limit: only nested `jit`s are entered; a loop's body keeps its dots."""
    a = _random(0, 3, 3)
    f = lambda a: jax.lax.fori_loop(0, 2, lambda i, x: x @ a, a)  # noqa: E731
    np.testing.assert_allclose(fusion_friendly(f)(a), f(a), rtol=1e-14)
    assert "dot_general" in _primitives(fusion_friendly(f), a)


def test_each_concatenate_is_materialised():
    """Its result goes through an optimization_barrier, so that XLA computes it once
    instead of in every consumer it would fuse into (the module docstring's second cost)."""
    x = _random(0, 3)
    f = lambda x: jnp.stack([x[0] * x[1], x[2]]) * jnp.concatenate([x, x])[:2]  # noqa: E731
    eqns = jax.make_jaxpr(fusion_friendly(f))(x).jaxpr.eqns
    concatenated = [e.outvars[0] for e in eqns if e.primitive.name == "concatenate"]
    barriered = {v for e in eqns if e.primitive.name == "optimization_barrier" for v in e.invars}
    assert len(concatenated) == 2 and set(concatenated) <= barriered
    np.testing.assert_allclose(fusion_friendly(f)(x), f(x), rtol=1e-15)
