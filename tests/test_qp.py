"""The QP solver against planted KKT points, a reference solver and finite differences.

Float64 tolerances are the issue's (1e-8 on planted solutions and KKT residuals, 1e-7
against the reference on controller QPs). Float32 tolerances are what the solver
reaches (see docs/benchmarks.md): 1e-4 relative on planted QPs without nearly
parallel rows; on controller QPs all solved, 1e-5 median, 99% within 1e-4 and the
slack-dominated worst within 1e-3. Dense IK-sized QPs
(`testing.dense_qps`, m > n: the slotted working set): 1e-8 relative against the
verified reference up to cond(P) = 1e8; at 1e10, within 20 times the error of one
float64 solve of the right KKT system (`testing.float64_floor`, up to ~1e-7 there).
"""

import functools

import jax
import jax.numpy as jnp
import numpy as np
import proxsuite
import pytest
from jax.test_util import check_grads

from jaxwbc import ConfigError, testing
from jaxwbc.control import qp

N_PER_KIND = 220  # 5 diagonal kinds -> 1100 instances in one vmapped solve, +220 dense
PLANTED_SHAPE = (12, 16)
# One compiled single-instance solve shared by the tests (eager calls retrace the loop).
SOLVE = jax.jit(qp.solve, static_argnames=("options",))


@functools.cache
def _batched(opts=qp.Options()):  # noqa: B008 (frozen)
    return jax.jit(jax.vmap(functools.partial(qp.solve, options=opts)))


def _planted(kinds, seed=0):
    parts = [
        testing.planted_qps(seed + i, N_PER_KIND, *PLANTED_SHAPE, k) for i, k in enumerate(kinds)
    ]
    return testing.PlantedQPs(*(np.concatenate(f) for f in zip(*parts, strict=True)))


def kkt_residual(P, q, A, l, u, x, y, lb=None, ub=None, y_box=None):
    """Relative KKT residual of (x, y) in OSQP sign convention, per instance (numpy)."""
    Pm = P if P.ndim == 3 else np.einsum("bi,ij->bij", P, np.eye(P.shape[-1]))
    Px = np.einsum("bij,bj->bi", Pm, x)
    Ax = np.einsum("bij,bj->bi", A, x)
    Aty = np.einsum("bij,bi->bj", A, y)
    grad = Px + q + Aty + (0.0 if y_box is None else y_box)
    scale = 1.0 + np.maximum.reduce([np.abs(Px).max(1), np.abs(q).max(1), np.abs(Aty).max(1)])
    stat = np.abs(grad).max(1) / scale
    rows = [(Ax, l, u, y)] + ([] if lb is None else [(x, lb, ub, y_box)])
    feas, comp = np.zeros(len(x)), np.zeros(len(x))
    for v, lo, hi, mult in rows:
        size = 1.0 + np.abs(v).max(1)
        feas = np.maximum(feas, np.maximum(np.maximum(lo - v, v - hi), 0.0).max(1) / size)
        # y > 0 only where v = u, y < 0 only where v = l (|y| weighted, relative).
        gap_hi = np.where(np.isfinite(hi), hi - v, 1.0)
        gap_lo = np.where(np.isfinite(lo), v - lo, 1.0)
        c = np.maximum(np.maximum(mult, 0) * gap_hi, np.maximum(-mult, 0) * gap_lo)
        comp = np.maximum(comp, c.max(1) / (size * (1.0 + np.abs(mult).max(1))))
    return np.maximum.reduce([stat, feas, comp])


@pytest.fixture(scope="module")
def planted64():
    data = _planted(("generic", "weak", "parallel", "inf", "equality"))
    sol = _batched()(*(jnp.asarray(v) for v in data[:5]))
    return data, jax.tree.map(np.asarray, sol)


@pytest.fixture(scope="module")
def controller():
    data = testing.controller_qps(7, 256, n_cbf=8)
    sol = _batched()(*(jnp.asarray(v) for v in data[:7]))
    return data, jax.tree.map(np.asarray, sol)


def _proxsuite(P, q, A, l, u):
    n, m = q.shape[0], A.shape[0]
    ref = proxsuite.proxqp.dense.QP(n, 0, m)
    ref.settings.eps_abs = 1e-12
    ref.settings.eps_rel = 0.0
    ref.settings.max_iter = 100_000
    big = 1e20
    ref.init(
        P, q, None, None, A, np.where(np.isfinite(l), l, -big), np.where(np.isfinite(u), u, big)
    )
    ref.solve()
    return ref.results.x


def test_planted_float64_exact(planted64):
    data, sol = planted64
    assert len(data.x) >= 1000
    assert np.all(sol.status == qp.SOLVED)
    err = np.abs(sol.x - data.x).max(1)
    assert err.max() <= 1e-8, (err.max(), testing.PLANTED_KINDS[data.kind[err.argmax()]])
    res = kkt_residual(data.P, data.q, data.A, data.l, data.u, sol.x, sol.y)
    assert res.max() <= 1e-8
    # Where the planted multipliers are unique (no weakly active rows), they are found.
    strict = data.kind != testing.PLANTED_KINDS.index("weak")
    assert np.abs(sol.y - data.y)[strict].max() <= 1e-6


def test_planted_dense_P_exact():
    data = testing.planted_qps(11, N_PER_KIND, *PLANTED_SHAPE, "dense")
    sol = jax.tree.map(np.asarray, _batched()(*(jnp.asarray(v) for v in data[:5])))
    assert np.all(sol.status == qp.SOLVED)
    assert np.abs(sol.x - data.x).max() <= 1e-8
    assert kkt_residual(data.P, data.q, data.A, data.l, data.u, sol.x, sol.y).max() <= 1e-8


def test_planted_float32(planted64):
    data, _ = planted64
    keep = data.kind != testing.PLANTED_KINDS.index("parallel")
    args = [jnp.asarray(v[keep], jnp.float32) for v in data[:5]]
    sol = jax.tree.map(np.asarray, _batched()(*args))
    assert sol.x.dtype == np.float32
    assert np.mean(sol.status == qp.SOLVED) >= 0.99
    ok = sol.status == qp.SOLVED
    rel = np.abs(sol.x - data.x[keep]).max(1) / (1.0 + np.abs(data.x[keep]).max(1))
    assert rel[ok].max() <= 1e-4
    assert np.all(np.isfinite(sol.x))


def test_controller_against_proxsuite(controller):
    data, sol = controller
    assert np.all(sol.status == qp.SOLVED)
    errs = []
    for i in range(len(data.q)):
        dense = testing.stacked_form(*(v[i] for v in data[:7]))
        errs.append(np.abs(_proxsuite(*dense) - sol.x[i]).max())
    assert max(errs) <= 1e-7
    res = kkt_residual(*data[:5], sol.x, sol.y, data.lb, data.ub, sol.y_box)
    assert res.max() <= 1e-9
    # The slack-dominated kind really is: multipliers of order 1e4 and more.
    slack = data.kind == testing.CONTROLLER_KINDS.index("slack")
    assert np.median(np.abs(sol.y[slack]).max(1)) > 1e3
    tank = data.kind == testing.CONTROLLER_KINDS.index("tank")
    assert np.mean(sol.active[tank, -1] != 0) > 0.5


def test_controller_float32(controller):
    data, sol = controller
    args = [jnp.asarray(v, jnp.float32) for v in data[:7]]
    sol32 = jax.tree.map(np.asarray, _batched()(*args))
    # With slack-dominated rows (multipliers ~1e5) the working-set Gram matrix is
    # ill-conditioned for float32; refining each step's direction against it keeps the
    # working set right (without: ~1% INACCURATE and errors up to ~2 on 4096 QPs).
    assert np.all(sol32.status == qp.SOLVED)
    rel = np.abs(sol32.x - sol.x).max(1) / (1.0 + np.abs(sol.x).max(1))
    assert np.median(rel) <= 1e-5
    assert np.mean(rel <= 1e-4) >= 0.99
    assert rel.max() <= 1e-3
    assert np.all(np.isfinite(sol32.x))


DENSE_OPTIONS = qp.Options(max_iter=300)


@pytest.fixture(scope="module")
def dense():
    """Dense QPs at the two smaller IK sizes (slotted: m > n), with their references."""
    out = []
    for n, m in testing.DENSE_SIZES[:2]:
        data = testing.dense_qps(5, 60, n, m)
        assert data.verified.all()
        sol = _batched(DENSE_OPTIONS)(*(jnp.asarray(v) for v in data[:5]))
        out.append((data, jax.tree.map(np.asarray, sol)))
    return out


def test_dense_ik_sized_against_reference(dense):
    for data, sol in dense:
        rel = np.abs(sol.x - data.x).max(1) / (1.0 + np.abs(data.x).max(1))
        assert np.all(sol.status == qp.SOLVED)
        ok = data.cond <= 1e8
        assert rel[ok].max() <= 1e-8, rel[ok].max()
        # cond(P) = 1e10: one float64 solve of the right KKT system is itself off by up
        # to ~1e-7 (`data.floor`); the solver must reach that floor, within a factor of
        # 20 (two backward-stable paths differ by a small factor), on every instance.
        allowed = np.maximum(1e-8, 20.0 * data.floor)
        assert np.all(rel <= allowed), (rel / allowed).max()
        assert np.median(rel[~ok]) <= 1e-8
        res = kkt_residual(data.P, data.q, data.A, data.l, data.u, sol.x, sol.y)
        assert res.max() <= 1e-8


def test_dense_batch1_vmap_and_warm_start_agree(dense):
    data, sol = dense[1]
    solve = jax.jit(functools.partial(qp.solve, options=DENSE_OPTIONS))
    for i in (0, 1, 2):
        one = [jnp.asarray(v[i]) for v in data[:5]]
        single = solve(*one)
        np.testing.assert_allclose(single.x, sol.x[i], atol=1e-12)
        np.testing.assert_array_equal(single.active, sol.active[i])
        warm = solve(*one, warm_start=single)
        assert int(warm.status) == qp.SOLVED
        assert int(warm.iterations) == 0
        np.testing.assert_allclose(warm.x, sol.x[i], atol=1e-9 * (1 + np.abs(sol.x[i]).max()))


def test_dense_gradients_match_finite_differences(dense):
    data, sol = dense[0]
    # A well-conditioned instance (cond(P) = 1) with several active rows.
    i = int(np.argmax((data.cond == 1.0) * (sol.active != 0).sum(1)))
    assert (sol.active[i] != 0).sum() >= 2
    P, q, A, l, u = (jnp.asarray(v[i]) for v in data[:5])
    w = jnp.linspace(-1.0, 1.0, q.shape[0])

    @jax.jit
    def loss(P, q, A, l, u):
        return jnp.dot(w, qp.solve(P, q, A, l, u, options=DENSE_OPTIONS).x)

    finite_l = jnp.where(jnp.isfinite(l), l, 0.0)
    finite_u = jnp.where(jnp.isfinite(u), u, 0.0)

    def bounded(P, q, A, fl, fu):
        return loss(P, q, A, jnp.where(jnp.isfinite(l), fl, l), jnp.where(jnp.isfinite(u), fu, u))

    check_grads(bounded, (P, q, A, finite_l, finite_u), order=1, modes=["rev"], eps=1e-6)


def test_box_equals_stacked_rows(controller):
    data, sol = controller
    i = 1
    P, q, A, l, u = testing.stacked_form(*(v[i] for v in data[:7]))
    stacked = SOLVE(jnp.asarray(np.diag(P)), *(jnp.asarray(v) for v in (q, A, l, u)))
    dense = SOLVE(
        *(jnp.asarray(v) for v in (P, q, data.A[i], data.l[i], data.u[i])),
        jnp.asarray(data.lb[i]),
        jnp.asarray(data.ub[i]),
    )
    for s in (stacked, dense):
        assert int(s.status) == qp.SOLVED
        np.testing.assert_allclose(s.x, sol.x[i], atol=1e-10)
    np.testing.assert_allclose(
        dense.y_box, sol.y_box[i], atol=1e-6 * (1 + np.abs(sol.y_box[i]).max())
    )


def test_jit_vmap_plain_agree_and_no_recompile(controller):
    data, sol = controller
    args = [jnp.asarray(v[:8]) for v in data[:7]]
    jitted = jax.jit(lambda *a: qp.solve(*a))
    for i in range(8):
        one = [a[i] for a in args]
        jit = jitted(*one)
        if i < 2:
            plain = qp.solve(*one)
            np.testing.assert_allclose(plain.x, sol.x[i], atol=1e-12)
        np.testing.assert_allclose(jit.x, sol.x[i], atol=1e-12)
        np.testing.assert_array_equal(jit.active_box, sol.active_box[i])
    assert jitted._cache_size() == 1
    batched = _batched()
    before = batched._cache_size()
    batched(*(jnp.asarray(v) for v in data[:7]))
    assert batched._cache_size() == before
    # Small lane counts (more refills than lanes) give the same answers.
    few = _batched(qp.Options(lanes=3))(*args)
    np.testing.assert_allclose(few.x, sol.x[:8], atol=1e-12)


def test_vmap_of_grad_nested_vmap_and_shared_args(controller):
    data, sol = controller
    args = [jnp.asarray(v[:4]) for v in data[:7]]

    def loss(P, q, *rest):
        return jnp.sum(qp.solve(P, q, *rest).x ** 2)

    grad = jax.grad(loss, argnums=(0, 1))
    batched = jax.jit(jax.vmap(grad))(*args)
    single = jax.jit(grad)
    for i in range(4):
        one = single(*[a[i] for a in args])
        np.testing.assert_allclose(batched[0][i], one[0], atol=1e-12)
        np.testing.assert_allclose(batched[1][i], one[1], atol=1e-12)
    nested = jax.jit(jax.vmap(jax.vmap(qp.solve)))(*[a.reshape(2, 2, *a.shape[1:]) for a in args])
    np.testing.assert_allclose(nested.x.reshape(4, -1), sol.x[:4], atol=1e-12)
    # An unbatched argument (one P for the whole batch) is broadcast to the lanes.
    shared = jax.jit(jax.vmap(qp.solve, in_axes=(None, 0, 0, 0, 0, 0, 0)))(args[0][0], *args[1:])
    np.testing.assert_allclose(shared.x[0], sol.x[0], atol=1e-12)


def test_warm_start(controller):
    data, sol = controller
    args = [jnp.asarray(v) for v in data[:7]]
    solve = SOLVE
    for i in (0, 1, 2, 3):
        one = [a[i] for a in args]
        cold = solve(*one)
        # Warm-started from its own solution (slot = row here: m <= n), the same problem
        # starts on its optimal working set and takes no iteration.
        same = solve(*one, warm_start=cold)
        assert np.any(np.asarray(cold.active) != 0) and int(same.iterations) == 0
        np.testing.assert_allclose(same.x, cold.x, atol=1e-10)
        # Next control step: slightly different admittance velocity.
        q2 = one[1] * 1.01
        cold2 = solve(one[0], q2, *one[2:])
        warm2 = solve(one[0], q2, *one[2:], warm_start=cold)
        assert int(warm2.status) == qp.SOLVED
        np.testing.assert_allclose(warm2.x, cold2.x, atol=1e-10)
        assert int(warm2.iterations) <= int(cold2.iterations)
        # A wrong warm start (another instance's active set) costs steps, not accuracy.
        other = solve(*[a[(i + 5) % len(data.q)] for a in args])
        wrong = solve(*one, warm_start=other)
        np.testing.assert_allclose(wrong.x, sol.x[i], atol=1e-10)


def _stable_instance(seed):
    """A planted QP whose active set survives small perturbations (no weak rows)."""
    d = testing.planted_qps(seed, 1, 6, 8, "generic")
    y = d.y[0]
    assert np.all((y == 0) | (np.abs(y) > 0.1))
    return [jnp.asarray(v[0]) for v in d[:5]]


@pytest.mark.parametrize("seed", [3, 4])
def test_gradients_match_finite_differences(seed):
    P, q, A, l, u = _stable_instance(seed)
    w_x = jnp.linspace(-1.0, 1.0, q.shape[0])
    w_y = jnp.linspace(0.5, -0.5, l.shape[0])

    def loss(P, q, A, l, u):
        s = qp.solve(P, q, A, l, u)
        return jnp.dot(w_x, s.x) + jnp.dot(w_y, s.y)

    loss = jax.jit(loss)
    grads = jax.jit(jax.grad(loss, argnums=(0, 1, 2, 3, 4)))(P, q, A, l, u)
    args = [P, q, A, l, u]
    h = 1e-6
    for k, g in enumerate(grads):
        fd = np.zeros(args[k].shape)
        for idx in np.ndindex(args[k].shape):
            if not np.isfinite(args[k][idx]):
                continue
            plus, minus = list(args), list(args)
            plus[k] = args[k].at[idx].add(h)
            minus[k] = args[k].at[idx].add(-h)
            fd[idx] = (loss(*plus) - loss(*minus)) / (2 * h)
        np.testing.assert_allclose(g, fd, atol=1e-6, rtol=1e-5)
    check_grads(lambda q, A: loss(P, q, A, l, u), (q, A), order=1, modes=["rev"])


def test_gradient_dense_P_and_box(controller):
    data, _ = controller
    i = 0
    P = jnp.diag(jnp.asarray(data.P[i]))
    q, A, l, u, lb, ub = (jnp.asarray(v[i]) for v in data[1:7])
    w = jnp.linspace(-1.0, 1.0, q.shape[0])

    @jax.jit
    def loss(P, q, ub):
        return jnp.dot(w, qp.solve(P, q, A, l, u, lb, ub).x)

    check_grads(loss, (P, q, ub), order=1, modes=["rev"], eps=1e-6)


def test_infeasible_returns_finite_x():
    P = jnp.ones(2)
    q = jnp.array([-1.0, -1.0])
    # x0 + x1 >= 3 while the box keeps each coordinate below 1.
    A = jnp.array([[1.0, 1.0]])
    sol = SOLVE(P, q, A, jnp.array([3.0]), jnp.array([jnp.inf]), -jnp.ones(2), jnp.ones(2))
    assert int(sol.status) == qp.PRIMAL_INFEASIBLE
    assert np.all(np.isfinite(sol.x))
    # l > u on a row.
    sol = SOLVE(P, q, A, jnp.array([1.0]), jnp.array([0.0]))
    assert int(sol.status) == qp.PRIMAL_INFEASIBLE
    assert np.all(np.isfinite(sol.x))


@pytest.mark.parametrize("where", ["q", "A", "l", "P"])
def test_non_finite_input(where):
    P, q, A, l, u = _stable_instance(5)
    bad = {"q": (q, 1, jnp.nan), "A": (A, (0, 0), jnp.inf), "l": (l, 0, jnp.nan), "P": (P, 0, -1.0)}
    arr, idx, val = bad[where]
    args = dict(P=P, q=q, A=A, l=l, u=u)
    args[where] = arr.at[idx].set(val)
    sol = SOLVE(**args)
    assert int(sol.status) == qp.NON_FINITE
    assert np.all(sol.x == 0.0) and np.all(sol.y == 0.0)
    g = jax.jit(jax.grad(lambda q, A: jnp.sum(qp.solve(args["P"], q, A, args["l"], u).x), (0, 1)))(
        args["q"], args["A"]
    )
    assert all(np.all(np.isfinite(v)) for v in g)


def test_masked_rows_and_infinite_bounds():
    P = jnp.array([2.0, 4.0, 1.0])
    q = jnp.array([1.0, -2.0, 3.0])
    A = jnp.ones((4, 3))
    inf = jnp.full(4, jnp.inf)
    sol = SOLVE(P, q, A, -inf, inf, jnp.full(3, -jnp.inf), jnp.full(3, jnp.inf))
    assert int(sol.status) == qp.SOLVED
    np.testing.assert_allclose(sol.x, -q / P, atol=1e-15)
    assert int(sol.iterations) == 0


def test_max_iter_status(controller):
    data, sol = controller
    i = int(np.argmax(sol.iterations))
    one = [jnp.asarray(v[i]) for v in data[:7]]
    short = SOLVE(*one, options=qp.Options(max_iter=1))
    assert int(short.status) == qp.MAX_ITER
    assert np.all(np.isfinite(short.x))


def test_options_and_shapes_validated():
    with pytest.raises(ConfigError, match="max_iter"):
        qp.Options(max_iter=0)
    with pytest.raises(ConfigError, match="tol"):
        qp.Options(tol=2.0)
    with pytest.raises(ConfigError, match=r"A\.shape"):
        qp.solve(jnp.ones(2), jnp.ones(2), jnp.ones((1, 3)), jnp.zeros(1), jnp.ones(1))
    with pytest.raises(ConfigError, match="dtype"):
        qp.solve(jnp.ones(2, jnp.float32), jnp.ones(2), jnp.ones((1, 2)), jnp.zeros(1), jnp.ones(1))
