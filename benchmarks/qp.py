"""Controller-QP benchmark: jaxwbc's solver against OSQP and proxsuite, in one run.

    python benchmarks/qp.py [--quick] [--count 4096] [--n-cbf 8]

One set of controller-QP instances (`jaxwbc.testing.controller_qps`: nominal,
slack-dominated, tank-active and masked kinds in equal parts) is solved by

- OSQP (C, Python API): one problem set up once, then `update` + `solve` per instance,
  warm-started from the previous solution, polishing on, eps_abs = eps_rel = 1e-3
  (OSQP's default) and 1e-6;
- proxsuite dense (C++): `update` + `solve` per instance, eps_abs 1e-9, warm-started
  with the previous result and cold (the instances are independent draws, so the
  previous result is a poor guess);
- jaxwbc `qp.solve`: jitted at batch 1 (latency: one call per instance, dispatch
  included), and `jit(vmap(solve))` at batch 1024 and 4096 (throughput), in float64
  and float32.

Errors are against a tight reference (`polished_reference`: proxsuite, then an exact
KKT solve on its active set, verified). "exact" counts the
instances with |x - x_ref|_inf <= tol (1 + |x_ref|_inf), tol = 1e-6 for float64 rows
and the C solvers, 1e-4 for float32 rows. The ratio is the best C
solver's time per QP divided by this row's (> 1: faster than the best C solver).
Timings are the minimum over repeats of time.perf_counter around calls that end in
block_until_ready, after a warm-up call.
"""

from __future__ import annotations

import argparse
import contextlib
import os
import platform
import time

from jaxwbc import runtime

runtime.configure()

import jax  # noqa: E402
import jax.numpy as jnp  # noqa: E402
import numpy as np  # noqa: E402
import osqp  # noqa: E402
import proxsuite  # noqa: E402
import scipy.sparse as sparse  # noqa: E402

from jaxwbc import testing  # noqa: E402
from jaxwbc.control import qp  # noqa: E402

jax.config.update("jax_enable_x64", True)

# An infinite bound for the C solvers. proxsuite slows down markedly with 1e20; no row
# of these instances can come near 1e6 (|A x| < 100 inside the box), so this is the
# same problem.
BIG = 1e6


def stacked(data):
    """Every instance in plain OSQP form (dense P, box rows under A)."""
    return [testing.stacked_form(*(v[i] for v in data[:7])) for i in range(len(data.q))]


def finite(v):
    return np.clip(v, -BIG, BIG)


def polished_reference(problems):
    """Tight reference: proxsuite (cold, eps_abs 1e-9), then an exact KKT polish.

    The rows within 1e-6 of a bound at proxsuite's point form the active set; the
    equality-constrained QP on it is solved exactly (numpy), and the polished point is
    kept where it is feasible to 1e-9 with multipliers of the right sign (KKT checked
    independently of every solver in the table). Returns (x, fraction verified).
    """
    x0, _ = proxsuite_solve(problems, 1e-9, warm=False)
    xs = np.array(x0)
    verified = np.zeros(len(problems), bool)
    for i, (P, q, A, l, u) in enumerate(problems):
        # The active set is read off proxsuite's point at a few distances; the first
        # one whose exact KKT point verifies is kept.
        for near in (1e-6, 1e-7, 1e-8, 1e-5, 1e-4):
            x = _kkt_polish(P, q, A, l, u, x0[i], near)
            if x is not None:
                xs[i], verified[i] = x, True
                break
    return xs, verified.mean()


def _kkt_polish(P, q, A, l, u, x0, near):
    ax = A @ x0
    lo = np.isfinite(l) & (np.abs(ax - l) <= near * (1 + np.abs(l)))
    hi = np.isfinite(u) & (np.abs(ax - u) <= near * (1 + np.abs(u))) & ~lo
    act = lo | hi
    A_s = A[act]
    b_s = np.where(lo, l, u)[act]
    n, k = q.shape[0], A_s.shape[0]
    K = np.block([[P, A_s.T], [A_s, np.zeros((k, k))]])
    rhs = np.concatenate([-q, b_s])
    try:
        sol = np.linalg.solve(K, rhs)
        sol += np.linalg.solve(K, rhs - K @ sol)  # one refinement step (K is ill-conditioned)
    except np.linalg.LinAlgError:
        sol = np.linalg.lstsq(K, rhs, rcond=None)[0]
    x, y = sol[:n], sol[n:]
    ax = A @ x
    slack = 1e-9 * (1 + np.abs(ax))
    feas = np.all(ax >= l - slack) and np.all(ax <= u + slack)
    y_tol = 1e-9 * (1 + np.abs(y).max(initial=0.0))
    signs = np.all(np.where(lo[act], y <= y_tol, y >= -y_tol) | (l[act] == u[act]))
    grad = np.abs(P @ x + q + A_s.T @ y).max()
    stat = grad <= 1e-9 * (1 + np.abs(q).max() + np.abs(y).max(initial=0.0))
    return x if (feas and signs and stat) else None


def proxsuite_solve(problems, eps_abs, warm):
    n, m = problems[0][0].shape[0], problems[0][2].shape[0]
    solver = proxsuite.proxqp.dense.QP(n, 0, m)
    solver.settings.eps_abs = eps_abs
    solver.settings.eps_rel = 0.0
    solver.settings.max_iter = 100_000
    solver.settings.verbose = False
    if warm:
        solver.settings.initial_guess = (
            proxsuite.proxqp.InitialGuess.WARM_START_WITH_PREVIOUS_RESULT
        )
    P, q, A, l, u = problems[0]
    solver.init(P, q, None, None, A, finite(l), finite(u))
    xs = np.zeros((len(problems), n))
    start = time.perf_counter()
    for i, (P, q, A, l, u) in enumerate(problems):
        solver.update(P, q, None, None, A, finite(l), finite(u))
        solver.solve()
        xs[i] = solver.results.x
    return xs, time.perf_counter() - start


@contextlib.contextmanager
def quiet_stdout():
    """Silence OSQP's C-level prints ("Polishing not needed ...")."""
    saved = os.dup(1)
    with open(os.devnull, "w") as null:
        os.dup2(null.fileno(), 1)
        try:
            yield
        finally:
            os.dup2(saved, 1)
            os.close(saved)


def osqp_solve(problems, eps):
    P0, q0, A0, l0, u0 = problems[0]
    # Fixed sparsity: the structural pattern of the controller QP (some random entries
    # could round to zero, so the pattern is taken from the union over instances).
    a_mask = np.any([np.abs(p[2]) > 0 for p in problems], axis=0)
    p_mask = np.triu(np.any([np.abs(p[0]) > 0 for p in problems], axis=0))
    P_pat = sparse.csc_matrix(p_mask.astype(float))
    A_pat = sparse.csc_matrix(a_mask.astype(float))
    p_rows, p_cols = P_pat.nonzero()
    a_rows, a_cols = A_pat.nonzero()
    # CSC order of the stored entries.
    p_order = np.lexsort((p_rows, p_cols))
    a_order = np.lexsort((a_rows, a_cols))
    p_idx = (p_rows[p_order], p_cols[p_order])
    a_idx = (a_rows[a_order], a_cols[a_order])

    def csc(M, pattern, idx):
        out = pattern.copy()
        out.data = M[idx].astype(float)
        return out

    solver = osqp.OSQP()
    solver.setup(
        csc(P0, P_pat, p_idx),
        q0,
        csc(A0, A_pat, a_idx),
        finite(l0),
        finite(u0),
        verbose=False,
        polishing=True,
        warm_starting=True,
        eps_abs=eps,
        eps_rel=eps,
        max_iter=10_000,
    )
    n = q0.shape[0]
    xs = np.zeros((len(problems), n))
    start = time.perf_counter()
    for i, (P, q, A, l, u) in enumerate(problems):
        solver.update(q=q, l=finite(l), u=finite(u), Px=P[p_idx], Ax=A[a_idx])
        xs[i] = solver.solve().x
    return xs, time.perf_counter() - start


def osqp_quiet(problems, eps):
    with quiet_stdout():
        return osqp_solve(problems, eps)


def best_of(fn, repeats):
    fn()  # warm-up (compiles)
    best = np.inf
    for _ in range(repeats):
        start = time.perf_counter()
        fn()
        best = min(best, time.perf_counter() - start)
    return best


def jax_rows(data, dtype, repeats, latency_count):
    args = [jnp.asarray(v, dtype) for v in data[:7]]
    count = len(data.q)
    rows = []
    single = jax.jit(qp.solve)
    instances = [[a[i] for a in args] for i in range(min(latency_count, count))]

    def run_single():
        for one in instances:
            out = single(*one)
        jax.block_until_ready(out)

    t = best_of(run_single, repeats) / len(instances)
    xs = np.stack([np.asarray(single(*one).x) for one in instances])
    rows.append((f"jaxwbc jit, batch 1 ({jnp.dtype(dtype).name})", t, xs, slice(0, len(instances))))
    batched = jax.jit(jax.vmap(qp.solve))
    for batch in (1024, 4096):
        if batch > count:
            continue
        part = [a[:batch] for a in args]
        t = best_of(lambda part=part: jax.block_until_ready(batched(*part)), repeats) / batch
        sol = batched(*part)
        status = np.asarray(sol.status)
        name = f"jaxwbc vmap, batch {batch} ({jnp.dtype(dtype).name})"
        rows.append((name, t, np.asarray(sol.x), slice(0, batch), status))
    return rows


def main():
    parser = argparse.ArgumentParser(description=__doc__.split("\n")[0])
    parser.add_argument("--quick", action="store_true", help="1024 instances, fewer repeats")
    parser.add_argument("--count", type=int, default=4096)
    parser.add_argument("--n-cbf", type=int, default=8)
    parser.add_argument("--seed", type=int, default=0)
    args = parser.parse_args()
    count = 1024 if args.quick else args.count
    repeats = 2 if args.quick else 5

    data = testing.controller_qps(args.seed, count, n_cbf=args.n_cbf)
    problems = stacked(data)
    x_ref, verified = polished_reference(problems)
    ref_scale = 1.0 + np.abs(x_ref).max(1)

    rows = []
    times = {}
    for name, fn in (
        ("OSQP (C), warm, polished, eps 1e-3", lambda: osqp_quiet(problems, 1e-3)),
        ("OSQP (C), warm, polished, eps 1e-6", lambda: osqp_quiet(problems, 1e-6)),
        ("proxsuite dense (C++), warm", lambda: proxsuite_solve(problems, 1e-9, True)),
        ("proxsuite dense (C++), cold", lambda: proxsuite_solve(problems, 1e-9, False)),
    ):
        best = (np.inf, None)
        for _ in range(max(1, repeats // 2)):
            xs, t = fn()
            best = min(best, (t, xs), key=lambda b: b[0])
        times[name] = best[0] / count
        rows.append((name, best[0] / count, best[1], slice(0, count)))
    best_c = min(times.values())
    for dtype in (jnp.float64, jnp.float32):
        rows += jax_rows(data, dtype, repeats, latency_count=min(count, 512))

    kind = data.kind
    n_slack = int(np.sum(kind == testing.CONTROLLER_KINDS.index("slack")))
    n_tank = int(np.sum(kind == testing.CONTROLLER_KINDS.index("tank")))
    n = data.q.shape[1]
    m = data.A.shape[1] + 8
    print(
        f"{count} controller QPs (n = {n}, m = {m}: {args.n_cbf} CBF rows + tank + 8 box; "
        f"{n_slack} slack-dominated, {n_tank} tank-active), {platform.processor() or 'cpu'}, "
        f"jax {jax.__version__}; reference KKT-verified on {100 * verified:.1f}%\n"
    )
    print("| solver | us / QP | QPs / s | max err vs ref | exact | best C / this |")
    print("|---|---:|---:|---:|---:|---:|")
    for row in rows:
        name, t, xs, sel = row[:4]
        err = np.abs(np.asarray(xs, np.float64) - x_ref[sel]).max(1)
        tol = 1e-4 if "float32" in name else 1e-6
        exact = np.mean(err <= tol * ref_scale[sel])
        print(
            f"| {name} | {t * 1e6:.1f} | {1.0 / t:,.0f} | {err.max():.1e} | "
            f"{100 * exact:.1f}% | {best_c / t:.2f} |"
        )
    statuses = [r[4] for r in rows if len(r) > 4]
    solved = np.mean(np.concatenate(statuses) == qp.SOLVED)
    print(f"\njaxwbc status SOLVED on {100 * solved:.1f}% of the batched solves.")


if __name__ == "__main__":
    main()
