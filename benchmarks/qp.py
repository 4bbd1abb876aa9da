"""QP benchmark: jaxwbc's solver against DAQP, quadprog, OSQP and proxsuite, in one run.

    python benchmarks/qp.py [--quick] [--count 4096] [--n-cbf 8] [--dense-count 512]

Two instance sets. First, controller QPs (`jaxwbc.testing.controller_qps`: nominal,
slack-dominated, tank-active and masked kinds in equal parts), solved by

- DAQP (C, dual active set with LDL' updates; Arnström, Bemporad & Axehill 2022):
  `daqp.solve` once per QP from Python, the box passed as DAQP's simple bounds, cold
  (what a Python user calls; its own reported setup + solve time is printed too);
- quadprog (C/Fortran Goldfarb–Idnani): `quadprog.solve_qp` once per QP, box as rows;
- OSQP (C, Python API): one problem set up once, then `update` + `solve` per instance,
  warm-started from the previous solution, polishing on, eps_abs = eps_rel = 1e-3
  (OSQP's default) and 1e-6;
- proxsuite dense (C++): `update` + `solve` per instance, eps_abs 1e-9, warm-started
  with the previous result and cold (the instances are independent draws, so the
  previous result is a poor guess);
- jaxwbc `qp.solve`: jitted at batch 1 (latency: one call per instance, dispatch
  included), and `jit(vmap(solve))` at batch 1024 and 4096 (throughput), in float64
  and float32.

Second, dense QPs at differential-IK sizes (`jaxwbc.testing.dense_qps`: dense P with
condition number 1..1e10, two-sided rows, (n, m) in DENSE_SIZES), solved by DAQP,
quadprog and jaxwbc (proxsuite at eps_abs 1e-9 did not finish 24 of the smallest in two
minutes, so it is left out) (batch 1 and vmap; max_iter 500, since up to
n - 1 rows are active and the iteration count exceeds the default 100 on the largest).
Their reference is the generator's: the KKT system of the planted active set solved
from the stored data with extended-precision refinement and checked (feasibility,
multiplier signs, stationarity to 1e-12 relative).

Controller-QP errors are against a tight reference (`polished_reference`: proxsuite,
then an exact KKT solve on its active set, verified). "exact" counts the
instances with |x - x_ref|_inf <= tol (1 + |x_ref|_inf), tol = 1e-6 for float64 rows
and the C solvers, 1e-4 for float32 rows. The last column is DAQP's time per QP
divided by this row's (> 1: faster than DAQP called one QP at a time).
Timings are the minimum over repeats of time.perf_counter around calls that end in
block_until_ready, after a warm-up call. The C solvers run on one core (they are
sequential); jaxwbc's batched rows use the XLA CPU thread pool (both cores).

The arithmetic limit printed under each table is the floating-point work of jaxwbc's
own algorithm per QP (`flops_per_qp`, at the measured mean iteration count) divided by
the float64 rate of a large matrix product on this machine (numpy, all cores): the time
a perfectly vectorised implementation of this method would need.
"""

from __future__ import annotations

import argparse
import contextlib
import functools
import os
import platform
import time

from jaxwbc import runtime

runtime.configure()

import daqp  # noqa: E402
import jax  # noqa: E402
import jax.numpy as jnp  # noqa: E402
import numpy as np  # noqa: E402
import osqp  # noqa: E402
import proxsuite  # noqa: E402
import quadprog  # noqa: E402
import scipy.sparse as sparse  # noqa: E402

from jaxwbc import testing  # noqa: E402
from jaxwbc.control import qp, qp_native  # noqa: E402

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


DAQP_INF = 1e30  # DAQP's own "infinite" bound


def daqp_solve(problems, box=None):
    """DAQP, one `daqp.solve` per QP (the box, if given, as DAQP's simple bounds).

    Returns (x, wall time of the calls, DAQP's own setup + solve time summed).
    """
    args = []
    for i, (P, q, A, l, u) in enumerate(problems):
        lo, hi = l, u
        if box is not None:
            lo, hi = np.concatenate([box[0][i], l]), np.concatenate([box[1][i], u])
        lo = np.ascontiguousarray(np.clip(lo, -DAQP_INF, DAQP_INF))
        hi = np.ascontiguousarray(np.clip(hi, -DAQP_INF, DAQP_INF))
        args.append((np.ascontiguousarray(P), q, np.ascontiguousarray(A), hi, lo))
    xs = np.zeros((len(problems), problems[0][1].shape[0]))
    own = 0.0
    start = time.perf_counter()
    for i, a in enumerate(args):
        xs[i], _, _, info = daqp.solve(*a)
        own += info["setup_time"] + info["solve_time"]
    return xs, time.perf_counter() - start, own


def quadprog_solve(problems):
    """quadprog (Goldfarb–Idnani), one `solve_qp` per QP; two-sided rows as two rows."""
    args = []
    for P, q, A, l, u in problems:
        eq = np.isfinite(l) & (l == u)
        lo = np.isfinite(l) & ~eq
        hi = np.isfinite(u) & ~eq
        C = np.concatenate([A[eq], A[lo], -A[hi]]).T
        b = np.concatenate([l[eq], l[lo], -u[hi]])
        args.append((P, -q, np.ascontiguousarray(C), b, int(eq.sum())))
    xs = np.zeros((len(problems), problems[0][1].shape[0]))
    start = time.perf_counter()
    for i, a in enumerate(args):
        try:
            xs[i] = quadprog.solve_qp(*a)[0]
        except ValueError:  # "constraints are inconsistent" / "matrix G is not positive definite"
            xs[i] = np.nan
    return xs, time.perf_counter() - start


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


def jax_rows(data, dtype, repeats, latency_count, options=qp.Options(), batches=(1024, 4096)):  # noqa: B008
    """jaxwbc rows, for each backend built here: jitted at batch 1 (one call per
    instance), and vmapped."""
    args = [jnp.asarray(v, dtype) for v in data]
    count = len(args[1])
    rows = []
    backends = ("native", "jax") if qp_native.available() else ("jax",)
    instances = [[a[i] for a in args] for i in range(min(latency_count, count))]
    for backend in backends:
        solve = functools.partial(qp.solve, options=options, backend=backend)
        single = jax.jit(solve)

        def run_single(single=single):
            for one in instances:
                out = single(*one)
            jax.block_until_ready(out)

        label = f"jaxwbc {backend}"
        t = best_of(run_single, repeats) / len(instances)
        xs = np.stack([np.asarray(single(*one).x) for one in instances])
        name = f"{label} jit, batch 1 ({jnp.dtype(dtype).name})"
        rows.append((name, t, xs, slice(0, len(instances))))
        batched = jax.jit(jax.vmap(solve))
        for batch in batches:
            if batch > count:
                continue
            part = [a[:batch] for a in args]
            run = functools.partial(lambda f, part: jax.block_until_ready(f(*part)), batched, part)
            t = best_of(run, repeats) / batch
            sol = batched(*part)
            status = np.asarray(sol.status)
            name = f"{label} vmap, batch {batch} ({jnp.dtype(dtype).name})"
            its = np.asarray(sol.iterations)
            rows.append((name, t, np.asarray(sol.x), slice(0, batch), status, its))
    return rows


def flops_per_qp(n, m, nb, iterations, dense, refine_steps=2):
    """Floating-point operations of jaxwbc's method on one QP (multiply-adds count 2).

    Setup: the scaling by sqrt(P) (diagonal) or a Cholesky factor (n^3/3, A L^-T, z0,
    and the back-substitution of x); each iteration: the row check C z, the projected
    direction through the (K, K) inverse of the working-set Gram matrix (K = min(m, n)
    slots), its refinement against the Gram matrix and the rank-one update of the
    inverse; the refinement steps and the final row check.
    """
    k = min(m, n)
    setup = n**3 / 3 + m * n**2 + 2 * n**2 if dense else 2 * m * n
    step = 2 * m * n + 8 * k * n + 7 * k**2 + (2 * k**2 if nb else 0) + 6 * n + 3 * (k + nb) + 5 * m
    refine = refine_steps * (4 * k * n + 2 * k**2) + 2 * m * n
    return setup + iterations * step + refine


def machine_flops():
    """Float64 flop rate of a large matrix product (numpy, all cores), best of 3."""
    a = np.random.default_rng(0).standard_normal((1500, 1500))
    best = np.inf
    for _ in range(3):
        start = time.perf_counter()
        a @ a
        best = min(best, time.perf_counter() - start)
    return 2 * 1500**3 / best


def print_table(rows, x_ref, daqp_time):
    ref_scale = 1.0 + np.abs(x_ref).max(1)
    print("| solver | us / QP | QPs / s | max err vs ref | exact | DAQP / this |")
    print("|---|---:|---:|---:|---:|---:|")
    for row in rows:
        name, t, xs, sel = row[:4]
        err = np.abs(np.asarray(xs, np.float64) - x_ref[sel]).max(1)
        err = np.where(np.isnan(err), np.inf, err)
        tol = 1e-4 if "float32" in name else 1e-6
        exact = np.mean(err <= tol * ref_scale[sel])
        print(
            f"| {name} | {t * 1e6:.1f} | {1.0 / t:,.0f} | {err.max():.1e} | "
            f"{100 * exact:.1f}% | {daqp_time / t:.2f} |"
        )


def print_limit(rows, n, m, nb, dense, rate):
    its = [r[5].mean() for r in rows if len(r) > 5 and "float64" in r[0]]
    if not its:
        return
    flops = flops_per_qp(n, m, nb, its[-1], dense)
    batched = min(r[1] for r in rows if len(r) > 5 and "float64" in r[0])
    print(
        f"\nArithmetic limit: {flops / 1e3:.1f} kflop per QP (mean {its[-1]:.1f} iterations) "
        f"at {rate / 1e9:.1f} Gflop/s (large float64 matmul, all cores) = "
        f"{flops / rate * 1e6:.2f} us/QP; best batched jaxwbc float64 row: "
        f"{batched * 1e6:.1f} us/QP "
        f"({batched * rate / flops:.0f}x the limit)."
    )


def best_c_rows(fns, repeats, count):
    rows, times = [], {}
    for name, fn in fns:
        best = (None, np.inf, 0.0)
        for _ in range(max(1, repeats // 2)):
            out = fn()
            best = min(best, out, key=lambda b: b[1])
        times[name] = best[1] / count
        rows.append((name, best[1] / count, best[0], slice(0, count)))
        if name.startswith("DAQP"):
            times["DAQP own"] = best[2] / count
    return rows, times


def controller_table(args, repeats, rate):
    count = args.count
    data = testing.controller_qps(args.seed, count, n_cbf=args.n_cbf)
    problems = stacked(data)
    x_ref, verified = polished_reference(problems)
    box = (data.lb, data.ub)
    plain = [(np.diag(data.P[i]), data.q[i], data.A[i], data.l[i], data.u[i]) for i in range(count)]
    rows, times = best_c_rows(
        (
            ("DAQP (C), one daqp.solve per QP", lambda: daqp_solve(plain, box)),
            ("quadprog (C), one solve_qp per QP", lambda: quadprog_solve(problems)),
            ("OSQP (C), warm, polished, eps 1e-3", lambda: (*osqp_quiet(problems, 1e-3), 0)),
            ("OSQP (C), warm, polished, eps 1e-6", lambda: (*osqp_quiet(problems, 1e-6), 0)),
            ("proxsuite dense (C++), warm", lambda: (*proxsuite_solve(problems, 1e-9, True), 0)),
            ("proxsuite dense (C++), cold", lambda: (*proxsuite_solve(problems, 1e-9, False), 0)),
        ),
        repeats,
        count,
    )
    for dtype in (jnp.float64, jnp.float32):
        rows += jax_rows(data[:7], dtype, repeats, latency_count=min(count, 512))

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
    print_table(rows, x_ref, times[rows[0][0]])
    print(
        f"\nDAQP's own setup + solve time: {times['DAQP own'] * 1e6:.1f} us/QP "
        "(the rest of its row is the Python call)."
    )
    statuses = [r[4] for r in rows if len(r) > 4]
    solved = np.mean(np.concatenate(statuses) == qp.SOLVED)
    print(f"jaxwbc status SOLVED on {100 * solved:.1f}% of the batched solves.")
    print_limit(rows, n, data.A.shape[1], n, False, rate)


def dense_table(args, repeats, rate, n, m):
    count = args.dense_count
    data = testing.dense_qps(args.seed, count, n, m)
    problems = [tuple(v[i] for v in data[:5]) for i in range(count)]
    rows, times = best_c_rows(
        (
            ("DAQP (C), one daqp.solve per QP", lambda: daqp_solve(problems)),
            ("quadprog (C), one solve_qp per QP", lambda: quadprog_solve(problems)),
        ),
        repeats,
        count,
    )
    options = qp.Options(max_iter=500)
    rows += jax_rows(
        data[:5], jnp.float64, repeats, min(count, 64), options=options, batches=(count,)
    )
    print(
        f"\n{count} dense QPs, n = {n}, m = {m} (cond(P) 1..1e10, up to {min(n, m) - 1} rows "
        f"active); reference KKT-verified on {100 * data.verified.mean():.1f}%\n"
    )
    print_table(rows, data.x, times[rows[0][0]])
    for row in (r for r in rows if len(r) > 4):
        status = row[4]
        ill = data.cond[: len(status)] >= 1e10
        err = np.abs(row[2] - data.x).max(1) / (1.0 + np.abs(data.x).max(1))
        print(
            f"\n{row[0]}: SOLVED on {100 * np.mean(status == qp.SOLVED):.1f}%; relative error "
            f"max {err.max():.1e} (cond(P) < 1e10: {err[~ill].max():.1e}; = 1e10: "
            f"{err[ill].max():.1e})."
        )
    print(f"DAQP's own setup + solve: {times['DAQP own'] * 1e6:.1f} us/QP.")
    print_limit(rows, n, m, 0, True, rate)


def main():
    parser = argparse.ArgumentParser(description=__doc__.split("\n")[0])
    parser.add_argument("--quick", action="store_true", help="1024 + 128 instances, fewer repeats")
    parser.add_argument("--count", type=int, default=None, help="controller QPs (4096)")
    parser.add_argument("--dense-count", type=int, default=None, help="per size (512)")
    parser.add_argument("--n-cbf", type=int, default=8)
    parser.add_argument("--seed", type=int, default=0)
    parser.add_argument("--only", choices=("controller", "dense"), default=None)
    args = parser.parse_args()
    args.count = args.count or (1024 if args.quick else 4096)
    args.dense_count = args.dense_count or (128 if args.quick else 512)
    repeats = 2 if args.quick else 5
    rate = machine_flops()
    if args.only != "dense":
        controller_table(args, repeats, rate)
    if args.only != "controller":
        for n, m in testing.DENSE_SIZES:
            dense_table(args, repeats, rate, n, m)


if __name__ == "__main__":
    main()
