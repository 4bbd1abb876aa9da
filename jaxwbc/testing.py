"""Fixtures shared by the tests and the benchmarks: QP instance generators (for
`benchmarks/qp.py`) and a small sweep spec (`small_sweep_spec`).

Pure numpy, deterministic from a seed. Two families:

- `planted_qps`: random QPs in OSQP form whose KKT point is chosen first (x*, the
  active set and its multipliers) and the data derived from it, so the exact solution
  is known. Degenerate kinds are mixed in: weakly active rows (active, zero
  multiplier), nearly parallel active rows, +-inf bounds, equality rows, masked rows.
- `controller_qps`: instances of jaxwbc's controller QP: x = (qdot (8,), delta
  (n_cbf,)), P = diag(2 W, 2 lam), q = (-2 W qdot_adm, 0), rows a_m'qdot + delta_m >= b_m
  (CBF, with slack), c'qdot >= b_t (energy tank, hard, b_t <= 0) and the velocity box
  on qdot. Kinds: "nominal", "slack" (a CBF row that cannot be met inside the box, so
  its slack is positive and its multiplier ~ 2 lam delta ~ 1e4..1e5), "tank" (the
  admittance velocity would drain the tank: the tank row binds), "masked" (some CBF
  rows switched off as l = -inf, u = +inf).
- `dense_qps`: general dense positive-definite QPs with two-sided inequality rows at the
  sizes of differential IK (n joints, m rows), conditioning of P from 1 to 1e10, the
  active set planted and the reference solved from the stored data (`kkt_reference`).
"""

from __future__ import annotations

from typing import NamedTuple

import numpy as np

__all__ = [
    "CONTROLLER_KINDS",
    "DENSE_SIZES",
    "PLANTED_KINDS",
    "QDOT_MAX",
    "ControllerQPs",
    "DenseQPs",
    "PlantedQPs",
    "controller_qps",
    "dense_qps",
    "float64_floor",
    "kkt_reference",
    "planted_qps",
    "small_sweep_spec",
    "stacked_form",
]


def small_sweep_spec(*, duration: float, settings: int, chunk: int, fixed: bool = True) -> str:
    """A sweep spec over alpha_a and eta on the straight carry, small enough for a test."""
    text = (
        f'scenario = "straight"\nduration = {duration}\nsettings = {settings}\n'
        f"chunk = {chunk}\nseed = 3\n"
        "[vary.alpha_a]\nlow = 0.0\nhigh = 20.0\n"
        '[vary.eta]\nlow = 0.05\nhigh = 2.0\nscale = "log"\n'
    )
    return text + ("[fixed]\ntank_energy_init = 2.0\n" if fixed else "")


PLANTED_KINDS = ("generic", "weak", "parallel", "inf", "equality", "dense")
CONTROLLER_KINDS = ("nominal", "slack", "tank", "masked")
QDOT_MAX = np.array([10.0, 10.0, 2.0, 2.0, 2.0, 2.0, 2.0, 2.0])
"""Velocity box of the controller QP: wheels (rad/s), then the six arm joints (rad/s)."""


class PlantedQPs(NamedTuple):
    """A batch of QPs with known solution; leading axis = instance."""

    P: np.ndarray  # (b, n) diagonal, or (b, n, n) dense for kind "dense"
    q: np.ndarray  # (b, n)
    A: np.ndarray  # (b, m, n)
    l: np.ndarray  # (b, m), -inf allowed
    u: np.ndarray  # (b, m), +inf allowed
    x: np.ndarray  # (b, n) the planted minimiser
    y: np.ndarray  # (b, m) planted multipliers (OSQP sign: P x + q + A'y = 0)
    kind: np.ndarray  # (b,) int index into PLANTED_KINDS


def planted_qps(seed: int, batch: int, n: int, m: int, kind: str) -> PlantedQPs:
    """`batch` QPs of size (n, m) whose KKT point is planted.

    Up to min(n, m) - 1 rows are active at x*, with multipliers of magnitude 0.1..10 and
    a random side; the inactive rows have bounds 0.1..1 away from A x* (or infinite).

    Kinds: "generic" (diagonal P), "weak" (a third of the active rows have a zero
    multiplier), "parallel" (two active rows at an angle ~1e-3 rad), "inf" (every
    inactive bound infinite, a quarter of the rows masked), "equality" (a third of the
    active rows are equalities l = u), "dense" (dense positive-definite P).
    """
    if kind not in PLANTED_KINDS:
        raise ValueError(f"kind={kind!r}: one of {PLANTED_KINDS}")
    rng = np.random.default_rng(seed)
    dense = kind == "dense"
    out = {k: [] for k in ("P", "q", "A", "l", "u", "x", "y")}
    for _ in range(batch):
        p_diag = 10.0 ** rng.uniform(-1, 1, n)
        if dense:
            Q = np.linalg.qr(rng.standard_normal((n, n)))[0]
            P = Q @ np.diag(p_diag) @ Q.T
            P = 0.5 * (P + P.T)
        else:
            P = p_diag
        A = rng.standard_normal((m, n)) * 10.0 ** rng.uniform(-0.5, 0.5, (m, 1))
        n_act = rng.integers(0, min(n, m))
        act = rng.permutation(m)[:n_act]
        if kind == "parallel" and n_act >= 2:
            A[act[1]] = A[act[0]] + 1e-3 * np.linalg.norm(A[act[0]]) * rng.standard_normal(n) / n
        x = rng.uniform(-1, 1, n)
        ax = A @ x
        y = np.zeros(m)
        side = rng.choice([-1.0, 1.0], n_act)
        y[act] = side * 10.0 ** rng.uniform(-1, 1, n_act)
        if kind == "weak":
            y[act[: n_act // 3 + (n_act > 0)]] = 0.0
        eq = np.zeros(m, bool)
        if kind == "equality":
            eq[act[: n_act // 3 + (n_act > 0)]] = True
        gap_lo = rng.uniform(0.1, 1.0, m)
        gap_hi = rng.uniform(0.1, 1.0, m)
        lo = ax - gap_lo
        hi = ax + gap_hi
        if kind == "inf":
            # Inactive rows one-sided (the other side infinite), a quarter masked.
            one_sided = rng.random(m) < 0.5
            lo[one_sided] = -np.inf
            hi[~one_sided] = np.inf
            masked = rng.random(m) < 0.25
            lo[masked] = -np.inf
            hi[masked] = np.inf
        else:
            lo[rng.random(m) < 0.2] = -np.inf
            hi[rng.random(m) < 0.2] = np.inf
        # The active side is the one the multiplier's sign (or, for y = 0, a coin) picks.
        lower = np.where(y[act] != 0, y[act] < 0, side < 0)
        lo[act] = np.where(lower, ax[act], lo[act])
        hi[act] = np.where(lower, hi[act], ax[act])
        lo[eq] = ax[eq]
        hi[eq] = ax[eq]
        Pm = P if dense else np.diag(P)
        q = -Pm @ x - A.T @ y
        for k, v in zip(("P", "q", "A", "l", "u", "x", "y"), (P, q, A, lo, hi, x, y), strict=True):
            out[k].append(v)
    arr = {k: np.stack(v) for k, v in out.items()}
    return PlantedQPs(**arr, kind=np.full(batch, PLANTED_KINDS.index(kind)))


class ControllerQPs(NamedTuple):
    """A batch of controller QPs in the solver's form (diagonal P, separate box)."""

    P: np.ndarray  # (b, n) diagonal: (2 W (8,), 2 lam (n_cbf,))
    q: np.ndarray  # (b, n)
    A: np.ndarray  # (b, n_cbf + 1, n): CBF rows [a_m, e_m], then the tank row [c, 0]
    l: np.ndarray  # (b, n_cbf + 1): b_m, then b_t (-inf for masked CBF rows)
    u: np.ndarray  # (b, n_cbf + 1): +inf
    lb: np.ndarray  # (b, n): -QDOT_MAX on qdot, -inf on the slacks
    ub: np.ndarray  # (b, n): +QDOT_MAX on qdot, +inf on the slacks
    kind: np.ndarray  # (b,) int index into CONTROLLER_KINDS


def controller_qps(
    seed: int, batch: int, n_cbf: int = 8, kinds: tuple[str, ...] = CONTROLLER_KINDS
) -> ControllerQPs:
    """`batch` controller QPs, the kinds cycled in order (see the module docstring).

    Jacobians are random 6 x 8 with O(1) entries, CBF normals a_m = J' g_m with a random
    direction g_m, tank normal c = dt J' F (dt = 0.01 s, |F| ~ 10..60 N), W in 1..10,
    lam in 1e2..1e4, qdot_adm drawn around the box (sometimes outside it).
    """
    for k in kinds:
        if k not in CONTROLLER_KINDS:
            raise ValueError(f"kind={k!r}: one of {CONTROLLER_KINDS}")
    rng = np.random.default_rng(seed)
    nq = QDOT_MAX.shape[0]
    n = nq + n_cbf
    out = {k: [] for k in ("P", "q", "A", "l", "u", "lb", "ub")}
    kind_idx = []
    for i in range(batch):
        kind = kinds[i % len(kinds)]
        kind_idx.append(CONTROLLER_KINDS.index(kind))
        W = rng.uniform(1.0, 10.0, nq)
        lam = 10.0 ** rng.uniform(2.0, 4.0, n_cbf)
        J = rng.uniform(-1.0, 1.0, (6, nq)) * np.array([0.1, 0.1, 1, 1, 1, 1, 1, 1])
        J[:, :2] *= 3.0
        qdot_adm = rng.uniform(-1.2, 1.2, nq) * QDOT_MAX
        G = rng.standard_normal((n_cbf, 6))
        G /= np.linalg.norm(G, axis=1, keepdims=True)
        a = G @ J * rng.uniform(0.5, 2.0, (n_cbf, 1))
        reach = np.abs(a) @ QDOT_MAX  # the largest a'qdot inside the box
        b = a @ qdot_adm + rng.uniform(-1.0, 0.5, n_cbf) * reach
        if kind == "slack":
            k_s = rng.integers(1, 3)
            b[:k_s] = reach[:k_s] * rng.uniform(1.05, 1.5, k_s)
        lo_cbf = b.copy()
        if kind == "masked":
            lo_cbf[rng.random(n_cbf) < 0.5] = -np.inf
        F = rng.standard_normal(6)
        F *= rng.uniform(10.0, 60.0) / np.linalg.norm(F)
        c = 0.01 * J.T @ F
        power = c @ qdot_adm
        if kind == "tank":
            c = -np.sign(power) * c if power != 0 else c
            b_t = -rng.uniform(0.1, 0.9) * abs(c @ qdot_adm)
        else:
            b_t = -rng.uniform(0.0, 2.0) * max(abs(power), 1e-3)
        A = np.zeros((n_cbf + 1, n))
        A[:n_cbf, :nq] = a
        A[:n_cbf, nq:] = np.eye(n_cbf)
        A[n_cbf, :nq] = c
        P = np.concatenate([2.0 * W, 2.0 * lam])
        q = np.concatenate([-2.0 * W * qdot_adm, np.zeros(n_cbf)])
        l = np.concatenate([lo_cbf, [b_t]])
        u = np.full(n_cbf + 1, np.inf)
        lb = np.concatenate([-QDOT_MAX, np.full(n_cbf, -np.inf)])
        ub = np.concatenate([QDOT_MAX, np.full(n_cbf, np.inf)])
        for k, v in zip(
            ("P", "q", "A", "l", "u", "lb", "ub"), (P, q, A, l, u, lb, ub), strict=True
        ):
            out[k].append(v)
    arr = {k: np.stack(v) for k, v in out.items()}
    return ControllerQPs(**arr, kind=np.array(kind_idx))


def stacked_form(P, q, A, l, u, lb, ub):
    """One instance in plain OSQP form: dense P, box rows with a finite bound under A.

    Returns:
        (P (n, n), q (n,), A (m', n), l (m',), u (m',)) with the box rows whose bounds
        are not both infinite appended as identity rows.
    """
    n = q.shape[0]
    P = np.diag(P) if P.ndim == 1 else P
    boxed = np.isfinite(lb) | np.isfinite(ub)
    A = np.concatenate([A, np.eye(n)[boxed]])
    return P, q, A, np.concatenate([l, lb[boxed]]), np.concatenate([u, ub[boxed]])


DENSE_SIZES = ((6, 24), (18, 48), (33, 108))
"""(n, m) of the dense set: the differential IK of a 6-joint arm with position, velocity
and acceleration rows, an 18-joint and a 33-joint (humanoid-class) robot."""


class DenseQPs(NamedTuple):
    """A batch of dense QPs with a verified reference; leading axis = instance."""

    P: np.ndarray  # (b, n, n) symmetric positive definite
    q: np.ndarray  # (b, n)
    A: np.ndarray  # (b, m, n)
    l: np.ndarray  # (b, m), -inf allowed
    u: np.ndarray  # (b, m), +inf allowed
    x: np.ndarray  # (b, n) reference minimiser of the stored (rounded) data
    y: np.ndarray  # (b, m) reference multipliers (OSQP sign: P x + q + A'y = 0)
    cond: np.ndarray  # (b,) condition number of P
    verified: np.ndarray  # (b,) bool: the reference passed the KKT check
    floor: np.ndarray  # (b,) relative error of x from one float64 solve of the KKT system


def dense_qps(seed: int, batch: int, n: int, m: int, cond_max: float = 1e10) -> DenseQPs:
    """`batch` dense QPs of size (n, m), the condition number of P log-spaced 1..cond_max.

    P = Q diag(e) Q' with e log-spaced from 1 to cond (cond cycling through
    logspace(0, log10 cond_max, 6) over the instances), rows of A Gaussian with norms
    spread over a decade, up to min(n, m) - 1 rows planted active (either side,
    multipliers 0.1..10 times |P|^(1/2)), the inactive rows with gaps 0.1..1 from the
    planted point and a fifth of the bounds infinite. The planted point solves the data
    only up to the rounding of q, so the reference is recomputed from the stored data
    on the planted active set (`kkt_reference`) and verified.
    """
    rng = np.random.default_rng(seed)
    conds = np.logspace(0.0, np.log10(cond_max), 6)
    out = {k: [] for k in ("P", "q", "A", "l", "u")}
    cond_of = np.empty(batch)
    active = []
    for i in range(batch):
        cond = conds[i % len(conds)]
        Q = np.linalg.qr(rng.standard_normal((n, n)))[0]
        P = (Q * np.logspace(0.0, np.log10(cond), n)[rng.permutation(n)]) @ Q.T
        P = 0.5 * (P + P.T)
        A = rng.standard_normal((m, n)) * 10.0 ** rng.uniform(-0.5, 0.5, (m, 1))
        n_act = rng.integers(0, min(n, m))
        act = rng.permutation(m)[:n_act]
        x = rng.uniform(-1.0, 1.0, n)
        ax = A @ x
        y = np.zeros(m)
        y[act] = rng.choice([-1.0, 1.0], n_act) * 10.0 ** rng.uniform(-1, 1, n_act)
        y *= np.sqrt(cond)
        lo = ax - rng.uniform(0.1, 1.0, m)
        hi = ax + rng.uniform(0.1, 1.0, m)
        lo[rng.random(m) < 0.2] = -np.inf
        hi[rng.random(m) < 0.2] = np.inf
        lo[act] = np.where(y[act] < 0, ax[act], lo[act])
        hi[act] = np.where(y[act] < 0, hi[act], ax[act])
        q = -P @ x - A.T @ y
        for k, v in zip(("P", "q", "A", "l", "u"), (P, q, A, lo, hi), strict=True):
            out[k].append(v)
        cond_of[i] = cond
        active.append(np.where(y < 0, -1, np.where(y > 0, 1, 0)))
    arr = {k: np.stack(v) for k, v in out.items()}
    refs = [kkt_reference(*(arr[k][i] for k in out), active[i]) for i in range(batch)]
    x_ref, y_ref, ok = (np.stack(v) for v in zip(*refs, strict=True))
    floor = np.array(
        [float64_floor(*(arr[k][i] for k in out), active[i], x_ref[i]) for i in range(batch)]
    )
    return DenseQPs(**arr, x=x_ref, y=y_ref, cond=cond_of, verified=ok, floor=floor)


def float64_floor(P, q, A, l, u, active, x_ref) -> float:
    """What float64 reaches on one QP: the error of one float64 LU solve of its KKT system.

    The system of the right active set, solved once (backward stable, no refinement),
    is off from the extended-precision reference by about cond * 1e-16: at cond(P) =
    1e10 that is above 1e-8 for some instances, for any float64 solver (DAQP included).
    Returns |x - x_ref|_inf / (1 + |x_ref|_inf).
    """
    K, rhs = _kkt_system(P, q, A, l, u, active)
    x = np.linalg.solve(K, rhs)[: q.shape[0]]
    return float(np.abs(x - x_ref).max() / (1.0 + np.abs(x_ref).max()))


def _kkt_system(P, q, A, l, u, active):
    """[[P, A_S'], [A_S, 0]] and (-q, b_S) of the active set S, b_S its active bounds."""
    on = active != 0
    A_s = A[on]
    k = A_s.shape[0]
    K = np.block([[P, A_s.T], [A_s, np.zeros((k, k))]])
    return K, np.concatenate([-q, np.where(active < 0, l, u)[on]])


def kkt_reference(P, q, A, l, u, active, tol: float = 1e-12):
    """The exact KKT point of one QP on a given active set, checked.

    Solves [[P, A_S'], [A_S, 0]] (x, y_S) = (-q, b_S) by LU in float64 with iterative
    refinement whose residuals are computed in extended precision (np.longdouble), so
    the result is the solution of the stored data to about float64 rounding whenever
    cond(K) * 1e-16 < 1. Then checks, in extended precision: every row within
    tol (1 + |A x|) of its bounds, every multiplier on the side of its bound, and
    stationarity |P x + q + A'y| <= tol (|P| |x| + |q| + |A'| |y|) (a backward-error test).

    Args:
        P, q, A, l, u: one QP in OSQP form (float64, P dense).
        active: (m,) int: -1 active at l, +1 at u, 0 inactive.
        tol: relative tolerance of the check.

    Returns:
        (x (n,), y (m,), verified (bool)).
    """
    ext = np.longdouble
    n = q.shape[0]
    on = active != 0
    K, rhs = _kkt_system(P, q, A, l, u, active)
    K_ext, rhs_ext = K.astype(ext), rhs.astype(ext)
    sol = np.linalg.solve(K, rhs).astype(ext)
    for _ in range(4):
        res = rhs_ext - K_ext @ sol
        sol = sol + np.linalg.solve(K, res.astype(np.float64)).astype(ext)
    x, y_s = sol[:n], sol[n:]
    y = np.zeros(A.shape[0], ext)
    y[on] = y_s
    ax = A.astype(ext) @ x
    slack = tol * (1 + np.abs(ax))
    feasible = np.all(ax >= l - slack) and np.all(ax <= u + slack)
    signs = np.all(np.where(active < 0, y <= 0, y >= 0) | (l == u))
    grad = P.astype(ext) @ x + q + A.T.astype(ext) @ y
    scale = np.abs(P) @ np.abs(x) + np.abs(q) + np.abs(A.T) @ np.abs(y)
    stationary = np.all(np.abs(grad) <= tol * scale)
    return x.astype(np.float64), y.astype(np.float64), bool(feasible and signs and stationary)
