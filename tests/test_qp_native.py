"""The native QP backend against the JAX backend, its reference, on every QP set the
suite has: planted (diagonal and dense P, weakly active and nearly parallel rows,
equalities), controller QPs in float64 and float32, dense IK-sized QPs (the slotted
working set) up to cond(P) = 1e10, infeasible and non-finite input, warm starts, the
iteration limit, gradients, batch 1 and nested vmap. `test_qp` checks the default
backend (native where built) against independent references; this file ties the two
backends together, so each is checked against the references through the other.

Float64: x to 1e-9 relative with equal status, where the problem determines x to that
(cond(P) <= 1e8); at cond(P) = 1e10 one float64 solve of the right KKT system is itself
off by up to ~1e-7 (`testing.float64_floor`), and the backends, two orders of the same
sums, may differ by that. Float32: both solve, and agree to float32's reach.
"""

import functools
import os
import subprocess
import sys

import jax
import jax.numpy as jnp
import numpy as np
import pytest

from jaxwbc import ConfigError, testing
from jaxwbc.control import qp, qp_native

pytestmark = pytest.mark.skipif(
    not qp_native.available() and os.environ.get("CI") is None,
    reason=f"native QP not built here: {qp_native.unavailable_reason()}",
)
DENSE_OPTIONS = qp.Options(max_iter=300)


@functools.cache
def _batched(backend: str, options=qp.Options(), isa=""):  # noqa: B008 (frozen)
    # `isa`: the value of `qp_native.ISA_VARIABLE` the solve is traced under (a new jit)
    return jax.jit(jax.vmap(functools.partial(qp.solve, options=options, backend=backend)))


def _both(data, options=qp.Options(), dtype=jnp.float64, isa=""):  # noqa: B008
    args = [jnp.asarray(v, dtype) for v in data]
    return [jax.tree.map(np.asarray, _batched(b, options, isa)(*args)) for b in ("jax", "native")]


def _relative(a, b):
    return np.abs(a - b).max(-1) / (1.0 + np.abs(b).max(-1))


def test_a_fresh_install_builds_and_uses_the_native_backend():
    assert qp_native.available(), qp_native.unavailable_reason()
    assert qp.backend_in_effect() == "native"  # the default on the CPU


def test_planted_qps_agree():
    for i, kind in enumerate(testing.PLANTED_KINDS):
        data = testing.planted_qps(20 + i, 64, 12, 16, kind)
        ref, native = _both(data[:5])
        np.testing.assert_array_equal(native.status, ref.status)
        assert np.all(native.status == qp.SOLVED), kind
        assert _relative(native.x, ref.x).max() <= 1e-9, kind
        # y is unique but for weakly active rows; nearly parallel rows amplify rounding
        # in it by about their angle's inverse square
        y_tol = {"weak": np.inf, "parallel": 1e-7}.get(kind, 1e-9)
        assert _relative(native.y, ref.y).max() <= y_tol, kind
        # a working set may differ only by rows whose multiplier is zero (degenerate)
        differ = native.active != ref.active
        assert np.abs(ref.y[differ]).max(initial=0.0) <= 1e-9, kind


@pytest.mark.parametrize("dtype", [jnp.float64, jnp.float32])
def test_controller_qps_agree(dtype):
    data = testing.controller_qps(31, 256, n_cbf=8)
    ref, native = _both(data[:7], dtype=dtype)
    np.testing.assert_array_equal(native.status, ref.status)
    assert np.all(native.status == qp.SOLVED)
    tol = 1e-9 if dtype == jnp.float64 else 1e-4
    assert _relative(native.x, ref.x).max() <= tol
    assert _relative(native.y_box, ref.y_box).max() <= tol * 10
    np.testing.assert_array_equal(native.iterations, ref.iterations)


def test_dense_ik_sized_qps_agree_up_to_the_float64_floor():
    for n, m in testing.DENSE_SIZES[:2]:
        data = testing.dense_qps(8, 36, n, m)
        ref, native = _both(data[:5], DENSE_OPTIONS)
        np.testing.assert_array_equal(native.status, ref.status)
        assert np.all(native.status == qp.SOLVED)
        rel = _relative(native.x, ref.x)
        ok = data.cond <= 1e8
        assert rel[ok].max() <= 1e-9, rel[ok].max()
        assert np.all(rel <= np.maximum(1e-9, 20.0 * data.floor))


def test_the_portable_and_the_avx2_builds_both_agree(monkeypatch):
    # The suite's other tests run the build this CPU gets (AVX2 + FMA on most x86-64);
    # the portable one, which a CPU without them runs, is checked here on the same sets.
    controller = testing.controller_qps(32, 128, n_cbf=8)
    dense = testing.dense_qps(9, 24, *testing.DENSE_SIZES[1])
    for isa in ("portable", "best"):
        monkeypatch.setenv(qp_native.ISA_VARIABLE, isa)
        assert qp_native.portable_isa() == (isa == "portable")
        ref, native = _both(controller[:7], isa=isa)
        np.testing.assert_array_equal(native.status, ref.status)
        np.testing.assert_array_equal(native.iterations, ref.iterations)
        assert _relative(native.x, ref.x).max() <= 1e-9, isa
        ref, native = _both(dense[:5], DENSE_OPTIONS, isa=isa)
        np.testing.assert_array_equal(native.status, ref.status)
        rel = _relative(native.x, ref.x)
        assert rel[dense.cond <= 1e8].max() <= 1e-9, isa
        assert np.all(rel <= np.maximum(1e-9, 20.0 * dense.floor)), isa
    monkeypatch.setenv(qp_native.ISA_VARIABLE, "avx512")
    with pytest.raises(ConfigError, match=f"{qp_native.ISA_VARIABLE}.*avx512.*portable"):
        qp_native.portable_isa()


def test_infeasible_non_finite_and_iteration_limit_agree():
    P, q = jnp.ones(2), jnp.array([-1.0, -1.0])
    A = jnp.array([[1.0, 1.0]])
    cases = [
        (P, q, A, jnp.array([3.0]), jnp.array([jnp.inf]), -jnp.ones(2), jnp.ones(2)),  # unreachable
        (P, q, A, jnp.array([1.0]), jnp.array([0.0]), -jnp.ones(2), jnp.ones(2)),  # l > u
        (P, q.at[0].set(jnp.nan), A, jnp.zeros(1), jnp.ones(1), -jnp.ones(2), jnp.ones(2)),
        (P.at[1].set(-1.0), q, A, jnp.zeros(1), jnp.ones(1), -jnp.ones(2), jnp.ones(2)),
    ]
    expected = [qp.PRIMAL_INFEASIBLE, qp.PRIMAL_INFEASIBLE, qp.NON_FINITE, qp.NON_FINITE]
    for case, status in zip(cases, expected, strict=True):
        out = [qp.solve(*case, backend=b) for b in ("jax", "native")]
        assert [int(s.status) for s in out] == [status, status]
        assert np.all(np.isfinite(out[1].x))
        np.testing.assert_allclose(out[1].x, out[0].x, atol=1e-12)
    data = testing.controller_qps(32, 16, n_cbf=8)
    ref, native = _both(data[:7], qp.Options(max_iter=2))
    np.testing.assert_array_equal(native.status, ref.status)
    assert np.any(native.status == qp.MAX_ITER)
    assert _relative(native.x, ref.x).max() <= 1e-9


def test_warm_starts_batch_1_and_nested_vmap_agree():
    data = testing.controller_qps(33, 8, n_cbf=8)
    args = [jnp.asarray(v) for v in data[:7]]
    solve = {b: jax.jit(functools.partial(qp.solve, backend=b)) for b in ("jax", "native")}
    for i in range(4):
        one = [a[i] for a in args]
        cold = {b: f(*one) for b, f in solve.items()}
        assert _relative(cold["native"].x, cold["jax"].x) <= 1e-9
        # the next control step, warm-started from this one's solution
        q2 = one[1] * 1.01
        warm = {b: f(one[0], q2, *one[2:], warm_start=cold[b]) for b, f in solve.items()}
        assert int(warm["native"].status) == int(warm["jax"].status) == qp.SOLVED
        assert int(warm["native"].iterations) == int(warm["jax"].iterations)
        assert _relative(warm["native"].x, warm["jax"].x) <= 1e-9
    nested = [
        jax.jit(jax.vmap(jax.vmap(functools.partial(qp.solve, backend=b))))(
            *[a.reshape(2, 4, *a.shape[1:]) for a in args]
        )
        for b in ("jax", "native")
    ]
    assert _relative(nested[1].x, nested[0].x).max() <= 1e-9


def _warm_from(solution, active, active_box):
    return solution._replace(active=jnp.asarray(active), active_box=jnp.asarray(active_box))


@functools.cache
def _warm_batched(backend: str, options=qp.Options()):  # noqa: B008 (frozen)
    solve = functools.partial(qp.solve, options=options, backend=backend)
    return jax.jit(jax.vmap(lambda *a: solve(*a[:-1], warm_start=a[-1])))


def test_batched_warm_starts_agree_accepted_or_rejected():
    """The native warm start (the working set factorised on its own rows) against the
    JAX one (every instance's whole system): equal status and iteration counts, so
    the same working sets were accepted or fell back to the cold start, and x to 1e-9.
    Warm starts from each instance's own solution of a perturbed problem (mostly
    accepted), from another instance's (often not dual feasible: rejected), and from
    random sides, some on infinite bounds (filtered out)."""
    rng = np.random.default_rng(35)
    sets = [
        ("controller", testing.controller_qps(36, 128, n_cbf=8)[:7], qp.Options(), 0.0),
        ("equality", testing.planted_qps(38, 32, 12, 16, "equality")[:5], qp.Options(), 0.0),
    ]
    dense = testing.dense_qps(37, 24, 6, 24)
    # above cond(P) = 1e8 the backends' two orders of the same sums differ by up to
    # float64's floor on such problems, ~1e-7 (module docstring); the perturbed
    # problems' own floors are not known, so the bound is that
    sets.append(("dense 6x24", dense[:5], DENSE_OPTIONS, np.where(dense.cond <= 1e8, 0.0, 1e-7)))
    for name, data, options, floor in sets:
        args = [jnp.asarray(v) for v in data]
        first = _batched("jax", options)(*args)
        assert np.all(np.asarray(first.status) == qp.SOLVED), name
        q = args[1] * (1.0 + 0.02 * jnp.asarray(rng.normal(size=args[1].shape)))
        perturbed = [args[0], q, *args[2:]]
        sides = lambda shape: jnp.asarray(rng.integers(-1, 2, size=shape), jnp.int32)  # noqa: E731
        starts = {
            "own": first,
            "another's": jax.tree.map(lambda a: jnp.roll(a, 1, axis=0), first),
            "random": _warm_from(first, sides(first.active.shape), sides(first.active_box.shape)),
        }
        cold = jax.tree.map(np.asarray, _batched("jax", options)(*perturbed))
        accepted = {}
        for start_name, start in starts.items():
            out = [jax.tree.map(np.asarray, _warm_batched(b, options)(*perturbed, start))
                   for b in ("jax", "native")]  # fmt: skip
            ref, native = out
            label = f"{name}, {start_name}"
            np.testing.assert_array_equal(native.status, ref.status, err_msg=label)
            np.testing.assert_array_equal(native.iterations, ref.iterations, err_msg=label)
            solved = ref.status == qp.SOLVED
            assert solved.mean() >= 0.9, label
            tol = np.maximum(1e-9, np.broadcast_to(floor, solved.shape))[solved]
            assert np.all(_relative(native.x[solved], ref.x[solved]) <= tol), label
            accepted[start_name] = np.mean(ref.iterations < cold.iterations)
        # each kind of start exercised: some warm starts taken, some refused
        assert accepted["own"] >= 0.25, (name, accepted)
        assert accepted["another's"] < accepted["own"], (name, accepted)


def test_gradients_agree():
    data = testing.planted_qps(34, 1, 6, 8, "generic")
    P, q, A, l, u = (jnp.asarray(v[0]) for v in data[:5])
    w = jnp.linspace(-1.0, 1.0, q.shape[0])

    def grads(backend):
        def loss(P, q, A, l, u):
            solution = qp.solve(P, q, A, l, u, backend=backend)
            return jnp.dot(w, solution.x) + jnp.sum(solution.y**2)

        return jax.jit(jax.grad(loss, argnums=(0, 1, 2, 3, 4)))(P, q, A, l, u)

    for ref, native in zip(grads("jax"), grads("native"), strict=True):
        scale = 1.0 + np.abs(np.where(np.isfinite(ref), ref, 0.0)).max()
        np.testing.assert_allclose(native, ref, atol=1e-9 * scale)


def test_backend_choice_is_validated():
    args = (jnp.ones(2), jnp.ones(2), jnp.ones((1, 2)), jnp.zeros(1), jnp.ones(1))
    with pytest.raises(ConfigError, match="backend"):
        qp.solve(*args, backend="osqp")
    with pytest.raises(ConfigError, match="backend"), qp.using_backend("fast"):
        pass
    with qp.using_backend("jax"):
        assert qp.backend_in_effect() == "jax"
    # the environment variable, read where nothing else chose, in a fresh process
    code = "from jaxwbc.control import qp; print(qp.backend_in_effect())"
    env = {**os.environ, "JAXWBC_QP_BACKEND": "gpu"}
    run = subprocess.run([sys.executable, "-c", code], env=env, capture_output=True, text=True)
    assert run.returncode != 0 and "JAXWBC_QP_BACKEND" in run.stderr
    env["JAXWBC_QP_BACKEND"] = "jax"
    run = subprocess.run([sys.executable, "-c", code], env=env, capture_output=True, text=True)
    assert run.stdout.strip() == "jax", run.stderr
