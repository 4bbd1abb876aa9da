"""Small dense convex QP solver: exact dual active set (Goldfarb–Idnani), in JAX.

Solves, in OSQP form,

    min_x  1/2 x' P x + q' x   s.t.   l <= A x <= u,   lb <= x <= ub,

with P positive definite, A of shape (m, n), +-inf bounds allowed (a row with
l = -inf and u = +inf is masked: it never becomes active) and equality rows given as
l = u. The box `lb <= x <= ub` is optional; it is the same as stacking identity rows
under A, but for a diagonal P it costs nothing per row (its normals are unit vectors).

API (all array arguments may carry leading batch axes only through `jax.vmap`):

    solve(P, q, A, l, u, lb=None, ub=None, *, warm_start=None, options=Options())
        -> Solution(x, y, y_box, active, active_box, status, iterations)

- `P` of shape (n,) means the diagonal matrix diag(P): the fast path. `P` of shape
  (n, n) is a dense symmetric positive-definite matrix (only its symmetric part is
  used); it is reduced to the diagonal case by a Cholesky factor, and the box then
  becomes ordinary rows.
- `y` (m,) and `y_box` (n,) are the multipliers with OSQP's sign convention:
  P x + q + A' y + y_box = 0, y_i < 0 where row i is active at its lower bound, > 0
  at its upper bound. `active` / `active_box` (int32) hold -1 (lower), +1 (upper) or 0.
- `warm_start` is a previous `Solution` of a problem of the same shape: its active set
  is factored once and used as the starting working set when that is dual feasible;
  otherwise the solve starts cold. A wrong warm start costs iterations, never accuracy.
- `options` is a frozen, hashable `Options`; it is a static argument (part of the
  compiled function's identity).
- The solve is differentiable (`jax.grad`, `jax.vjp`) with respect to P (full or
  diagonal), q, A, l, u, lb, ub by implicit differentiation of the KKT system of the
  final active set: one linear solve, never through the iterations.

Algorithm. With P = L L' (L = diag(sqrt(P)) in the diagonal case) the substitution
z = L' x turns the problem into the projection of z0 = -L^{-1} q onto the polytope
{l <= C z <= u, lb' <= z <= ub'}, C = A L^{-T}. The Goldfarb–Idnani dual method starts
from z0 (the unconstrained minimiser; with a box, from its clip, which is exact because
the box normals are orthonormal), and at every iteration either adds the most violated
row (violation over row norm) to the working set with a full primal step, or takes a
partial step and drops the working-set row whose multiplier reaches zero first; a row
that is linearly dependent on the working set is traded in by dual steps only. The
invariant is z = z0 + C' lam + lam_box with dual-feasible multipliers. Box rows of the
working set fix coordinates; the general rows restricted to the free coordinates, Ĉ,
enter through M = (Ĉ Ĉ')^{-1}, kept as a (K, K) matrix over K = min(m, n) slots, and
each of the four moves (add/drop a row, fix/free a coordinate) is one symmetric
rank-one update of M (bordering, Schur downdate, Sherman–Morrison). With m <= n slot s
is row s; with m > n (IK-sized problems: at most n rows can be independent) an added
row takes the first empty slot and its normal is copied into the slot, so M is (n, n)
instead of (m, m). One iteration is O(m n + K n + K^2) work with fixed shapes and no
factorisation (measured on dense QPs at (n, m) = (6, 24) / (18, 48), batch 240: 4x /
2.6x faster than the (m, m) form; the controller QP, m = 9 <= n, is unchanged).

Updating an inverse drifts where the working set is ill-conditioned (a dense P of
condition 1e10 with nearly n active rows: a scaled Gram matrix of ~1e12; slack rows
of the controller QP in float32). Two refinements keep it exact. Each step refines
its dual direction once against the Gram matrix itself, ru += M (Ĉ n_p - Ĉ Ĉ' ru)
(two more matrix-vector products), so that the primal direction stays orthogonal to
the working set; without it 2-3% of the dense QPs at cond 1e10 ended on a wrong
working set (off by up to ~1e-3) and ~1% of the float32 controller QPs were
INACCURATE. And a final iterative refinement of the working-set system
(y += M (b_S - C_S z), a step kept only where it does not grow the residual) removes
what drift is left, so in float64 the result is exact to ~1e-10 whatever the size of
the multipliers (slack-dominated rows of the controller QP have multipliers ~1e5,
where first-order methods fail), and at cond(P) = 1e10 it is as close as one float64
solve of the right KKT system gets (`testing.float64_floor`, ~1e-8..1e-7).

Under `jax.vmap`, a plain batched while loop would run every instance for as many
iterations as the slowest needs (~3x the mean here). A custom vmap rule instead runs
`Options.lanes` instances at a time and refills a lane from the queue as soon as its
instance stops, so a batch costs about its total iteration count (see `_iterate_many`).

Status codes are module constants (`SOLVED`, `MAX_ITER`, `PRIMAL_INFEASIBLE`,
`NON_FINITE`, `INACCURATE`). On an infeasible problem the solver stops when a violated row can be
neither reached nor traded against a working-set row (the certificate of
Goldfarb–Idnani), or immediately if some l > u, and returns the last (finite) iterate.
On non-finite input (NaN/inf in P, q or A; NaN in a bound; l = +inf or u = -inf;
P not positive definite) it returns x = 0, y = 0, status NON_FINITE, and zero
gradients, with no NaN anywhere.

Examples:
    >>> import jax.numpy as jnp
    >>> from jaxwbc.control import qp
    >>> sol = qp.solve(jnp.array([2.0, 2.0]), jnp.array([-2.0, -2.0]),
    ...                jnp.array([[1.0, 1.0]]), jnp.array([-jnp.inf]), jnp.array([1.0]))
    >>> [round(float(v), 6) for v in sol.x], int(sol.status)
    ([0.5, 0.5], 0)
"""

from __future__ import annotations

import contextlib
import contextvars
import dataclasses
import functools
import os
import sys
from typing import NamedTuple

import jax
import jax.numpy as jnp
import numpy as np
from jax import lax

from jaxwbc.control import linalg, qp_native
from jaxwbc.errors import ConfigError

__all__ = [
    "INACCURATE",
    "MAX_ITER",
    "NON_FINITE",
    "PRIMAL_INFEASIBLE",
    "SOLVED",
    "Options",
    "Solution",
    "backend_in_effect",
    "solve",
    "using_backend",
]

SOLVED = 0
"""Every row holds to tolerance and every working-set multiplier has the right sign."""
MAX_ITER = 1
"""`Options.max_iter` add/drop steps were taken; x is the last (dual-feasible) iterate."""
PRIMAL_INFEASIBLE = 2
"""No x satisfies the rows (some l > u, or a violated row cannot be reached)."""
NON_FINITE = 3
"""Non-finite or invalid input (see the module docstring); x = 0, y = 0."""
INACCURATE = 4
"""The method stopped as solved, but the returned point violates a row by more than
1e3 times the tolerance: the working set was too ill-conditioned for the precision
(not seen in the tests since each step refines its direction; before, in float32 on
slack-dominated controller QPs and in float64 on dense QPs at cond(P) = 1e10)."""

_RUNNING = -1
_STEPS_PER_REFILL = 3
_LANE_BYTES = 1 << 20
"""Cache budget of the lanes' rows and iterates under `vmap`. Measured on the dense
(33, 108) QPs, batch 128: 16 lanes (~0.7 MiB) 1271 us/QP, 64 lanes 2024, 256 lanes 2982;
(18, 48): 16 lanes 193, 256 lanes 357. The controller QP (~4 KiB a lane) keeps 256."""


@dataclasses.dataclass(frozen=True)
class Options:
    """Static solver options (hashable: a jit static argument).

    Attributes:
        max_iter: most add/drop steps. The controller QP needs <= 25; an add per row of
            the final working set plus the drops on the way is the usual count.
        tol: primal feasibility tolerance on a row, relative: row i counts as violated
            when its violation exceeds tol * (|bound_i| + ||a_i||_{P^-1} * (1 + |z|_inf))
            in the scaled space. None means 1e-13 in float64 and 1e-6 in float32.
        dependence_tol: a row whose normal, projected on the null space of the working
            set, keeps less than this fraction of its squared norm counts as linearly
            dependent on the working set (nearly parallel rows down to an angle of
            ~sqrt(dependence_tol) are still added). None means 1e-13 (float64) and
            1e-6 (float32).
        refine_steps: iterative-refinement steps on the final working-set system; None
            means 2 in float64 (enough for ~1e-12) and 5 in float32.
        lanes: under `jax.vmap`, the most instances iterated at once (see
            `_iterate_many`); fewer are used where the lanes' data would exceed
            `_LANE_BYTES` (large m and n), so that it stays in cache.
    """

    max_iter: int = 100
    lanes: int = 256
    tol: float | None = None
    dependence_tol: float | None = None
    refine_steps: int | None = None

    def __post_init__(self):
        if not isinstance(self.max_iter, int) or self.max_iter < 1:
            raise ConfigError("Options.max_iter", self.max_iter, "an int >= 1")
        if self.tol is not None and not 0.0 < self.tol < 1.0:
            raise ConfigError("Options.tol", self.tol, "None or in (0, 1)")
        if self.dependence_tol is not None and not 0.0 < self.dependence_tol < 1.0:
            raise ConfigError("Options.dependence_tol", self.dependence_tol, "None or in (0, 1)")
        if not isinstance(self.lanes, int) or self.lanes < 1:
            raise ConfigError("Options.lanes", self.lanes, "an int >= 1")
        if self.refine_steps is not None and (
            not isinstance(self.refine_steps, int) or self.refine_steps < 0
        ):
            raise ConfigError("Options.refine_steps", self.refine_steps, "an int >= 0")

    def refinement(self, dtype) -> int:
        """The number of refinement steps in effect for `dtype`."""
        if self.refine_steps is not None:
            return self.refine_steps
        return 2 if jnp.dtype(dtype) == jnp.float64 else 5

    def tolerances(self, dtype) -> tuple[float, float]:
        """The (tol, dependence_tol) pair in effect for `dtype`."""
        f64 = jnp.dtype(dtype) == jnp.float64
        tol = self.tol if self.tol is not None else (1e-13 if f64 else 1e-6)
        dep = self.dependence_tol
        dep = dep if dep is not None else (1e-13 if f64 else 1e-6)
        return tol, dep


class Solution(NamedTuple):
    """Result of `solve` (a pytree; batched by `vmap` like its inputs).

    P x + q + A' y + y_box = 0 at a solved point (OSQP sign convention).
    """

    x: jax.Array  # (n,) float: the minimiser (0 on NON_FINITE)
    y: jax.Array  # (m,) float: row multipliers, < 0 lower-active, > 0 upper-active
    y_box: jax.Array  # (n,) float: box multipliers (0 when no box is given)
    active: jax.Array  # (m,) int32: -1 active at l, +1 active at u, 0 inactive
    active_box: jax.Array  # (n,) int32: the same for lb <= x <= ub
    status: jax.Array  # () int32: SOLVED, MAX_ITER, PRIMAL_INFEASIBLE, NON_FINITE, INACCURATE
    iterations: jax.Array  # () int32: add/drop steps taken


class _State(NamedTuple):
    """Goldfarb–Idnani iterate in the scaled space z = L' x.

    m general rows, nb = n box rows (unit normals) or 0, and K = min(m, n) slots: at most
    K general rows of the working set are independent, so they are held in slots. With
    m <= n slot s is row s (and the slot normals are C itself); with m > n ("slotted")
    an added row takes the first empty slot s, `srow[s]` says which row it is and `N[s]`
    holds its normal, so M is (n, n) instead of (m, m). The normals restricted to the
    free (non-box-active) columns are Ĉ, and M = (Ĉ Ĉ')^{-1} over the slots, zero on the
    rows and columns of empty slots. z = z0 + N' lam[:K] + lam[K:] holds throughout, with
    z_F at the box bounds.
    """

    z: jax.Array  # (n,) float: current primal point
    lam: jax.Array  # (K + nb,) float: unsigned multipliers of the slots, then of the box rows
    M: jax.Array  # (K, K) float: (Ĉ Ĉ')^{-1} on the occupied slots, 0 elsewhere
    N: jax.Array  # (K, n) float if slotted: the slots' rows of C (0 if empty); else (0, n)
    srow: jax.Array  # (K,) int32 if slotted: row held by each slot, -1 if empty; else (0,)
    sact: jax.Array  # (K + nb,) int32 if slotted: side of each slot's row, then of each
    #                  box row; else (0,), the entries being the rows (`act`)
    act: jax.Array  # (m + nb,) int32: -1 active at the lower bound, +1 at the upper, 0 not
    p: jax.Array  # () int32: row being added, -1 when a new one is to be chosen
    p_sgn: jax.Array  # () float: +1 adds l <= c'z, -1 adds c'z <= u
    y_p: jax.Array  # () float: (signed) multiplier gathered by the row being added
    it: jax.Array  # () int32: add/drop steps taken
    status: jax.Array  # () int32: _RUNNING until one of the module status codes


class _Rows(NamedTuple):
    """The constraint rows in the scaled space: m general rows, then nb unit rows."""

    C: jax.Array  # (m, n) float: general rows, A L^{-T}
    lo: jax.Array  # (m + nb,) float: lower bounds (scaled for the unit rows)
    hi: jax.Array  # (m + nb,) float: upper bounds
    norm: jax.Array  # (m + nb,) float: row norms (1 for unit rows)
    thr_lo: jax.Array  # (m + nb,) float: violation threshold of the lower bound
    thr_hi: jax.Array  # (m + nb,) float: violation threshold of the upper bound
    fixed: jax.Array  # (m + nb,) bool: l == u, never dropped


def _slots(m: int, n: int) -> int:
    return min(m, n)


def _normals(rows: _Rows, st: _State):
    """The slots' rows of C: C itself unless slotted (m > n)."""
    return st.N if st.N.shape[0] else rows.C


def _entries(st: _State):
    """Side of each working-set entry (slots, then box rows): `act` unless slotted."""
    return st.sact if st.N.shape[0] else st.act


def _occupied(st: _State, m: int):
    """(K,) bool: the occupied slots."""
    return st.srow >= 0 if st.N.shape[0] else st.act[:m] != 0


def _slot_gather(v, srow, fill):
    """v[srow] for the occupied slots, `fill` for the empty ones."""
    return jnp.where(srow >= 0, v[jnp.clip(srow, 0, v.shape[0] - 1)], fill)


def _entry_fixed(rows: _Rows, srow, m, nb):
    """`rows.fixed` of the working-set entries (slots, then box rows)."""
    fixed = _slot_gather(rows.fixed[:m], srow, False)
    return jnp.concatenate([fixed, rows.fixed[m:]]) if nb else fixed


def _step(rows: _Rows, z0, *, nb, dep_tol, max_iter, st: _State) -> _State:
    """One Goldfarb–Idnani iteration: choose a row if needed, then one add or one drop."""
    dtype = z0.dtype
    C = rows.C
    m, n = C.shape
    K = st.M.shape[0]
    inf = jnp.asarray(jnp.inf, dtype)
    on = st.act != 0
    fix = on[m:].astype(dtype) if nb else None
    free = 1.0 - fix if nb else 1.0
    occ = _occupied(st, m)
    slotted = st.N.shape[0] > 0
    N = _normals(rows, st)
    sgn = -_entries(st).astype(dtype)

    # Choose the most violated row (violation over row norm, so scaling a row does not
    # change the order); rows in the working set are excluded so rounding noise on them
    # cannot re-add a dependent row.
    w = linalg.mm(C, st.z)
    w = jnp.concatenate([w, st.z]) if nb else w
    v_lo = jnp.where(rows.lo - w > rows.thr_lo, (rows.lo - w) / rows.norm, 0.0)
    v_hi = jnp.where(w - rows.hi > rows.thr_hi, (w - rows.hi) / rows.norm, 0.0)
    viol = jnp.where(on, 0.0, jnp.maximum(v_lo, v_hi))
    p_new = jnp.argmax(viol).astype(jnp.int32)
    found = viol[p_new] > 0.0
    # Stopped instances (and idle lanes of `_iterate_many`) are left unchanged.
    live = (st.status == _RUNNING) & (st.it < max_iter)
    need_new = st.p < 0
    p = jnp.where(need_new, p_new, st.p)
    p_sgn = jnp.where(need_new, jnp.where(v_lo[p_new] >= v_hi[p_new], 1.0, -1.0), st.p_sgn)
    p_sgn = p_sgn.astype(dtype)
    y_p = jnp.where(need_new, 0.0, st.y_p)
    solved = live & need_new & ~found

    # Primal direction d (n_p projected on the null space of the working set) and
    # dual direction ru (unsigned): the free part goes through M, the fixed columns
    # take what is left of n_p.
    c_p = C[jnp.clip(p, 0, m - 1)]
    if nb:
        c_p = jnp.where(p < m, c_p, (jnp.arange(n) == p - m).astype(dtype))
    n_p = p_sgn * c_p
    b_p = jnp.where(p_sgn > 0, rows.lo[p], -rows.hi[p])
    Nn = linalg.mm(N, n_p * free)
    ru_g = linalg.mm(st.M, Nn)
    # One refinement step against the Gram matrix itself, not only its updated inverse:
    # where the working set is ill-conditioned the rank-one updates of M drift, and
    # without it d would not stay orthogonal to the working set, its rows would wander
    # off their bounds and the loop could stop on a wrong working set.
    ru_g = ru_g + linalg.mm(st.M, Nn - linalg.mm(N, linalg.mm(ru_g, N) * free))
    ct_r = linalg.mm(ru_g, N)
    d = (n_p - ct_r) * free
    ru = jnp.concatenate([ru_g, fix * (n_p - ct_r)]) if nb else ru_g
    s = linalg.dot(d, d)
    # A general row needs an empty slot; K independent general rows leave none (and no
    # row is independent of them then), so this only guards against rounding.
    independent = s > dep_tol * rows.norm[p] ** 2
    if slotted:
        independent = independent & (jnp.any(~occ) | (p >= m))
    slack = linalg.dot(n_p, st.z) - b_p
    t2 = jnp.where(independent, -slack / jnp.where(independent, s, 1.0), inf)
    # Partial step: the first inequality multiplier (signed, >= 0) to reach zero.
    r = sgn * ru
    y = sgn * st.lam
    fixed = _entry_fixed(rows, st.srow, m, nb) if slotted else rows.fixed
    droppable = (r > 0.0) & (sgn != 0.0) & ~fixed
    ratios = jnp.where(droppable, jnp.maximum(y, 0.0) / jnp.where(droppable, r, 1.0), inf)
    k = jnp.argmin(ratios).astype(jnp.int32)
    t1 = ratios[k]
    t = jnp.minimum(t1, t2)
    infeasible = live & ~solved & ~jnp.isfinite(t)
    move = live & ~solved & ~infeasible
    add = move & (t2 <= t1)
    drop = move & ~add
    t = jnp.where(move, t, 0.0)

    z = st.z + jnp.where(independent, t, 0.0) * d
    y_p = y_p + t
    # The entry (slot or box row) that changes: an added general row takes the first
    # empty slot.
    add_g = add & (p < m)
    s_new = jnp.argmax(~occ).astype(jnp.int32) if slotted else p
    target = jnp.where(add, jnp.where(p < m, s_new, K + p - m), k)
    hit = jnp.arange(K + nb) == target
    lam = st.lam - t * ru
    lam = jnp.where(hit & add, p_sgn * y_p, jnp.where(hit & drop, 0.0, lam))

    # Every case is one symmetric rank-one change of M = (Ĉ Ĉ')^{-1}:
    #   add row p:     bordering, v = ru_g - sgn_p e_s (s its new slot), coefficient 1/s;
    #   add box j:     column j leaves Ĉ (Sherman–Morrison), v = ru_g, coefficient 1/s;
    #   drop slot k:   Schur downdate, v = M e_k, coefficient -1/M_kk;
    #   drop box j:    column j joins Ĉ, v = M ĉ_j, coefficient -1/(1 + ĉ_j' M ĉ_j).
    e_k = jnp.arange(K) == target
    m_col = st.M[jnp.clip(k, 0, K - 1)]
    v_add = ru_g - p_sgn * (e_k & (p < m)).astype(dtype)
    coef_add = 1.0 / jnp.where(add, s, 1.0)
    if nb:
        c_hat = N[:, jnp.clip(k - K, 0, n - 1)]
        m_c = linalg.mm(st.M, c_hat)
        box_drop = k >= K
        v_drop = jnp.where(box_drop, m_c, m_col)
        den = jnp.where(box_drop, 1.0 + linalg.dot(c_hat, m_c), m_col[jnp.clip(k, 0, K - 1)])
    else:
        v_drop = m_col
        den = m_col[k]
    coef_drop = -1.0 / jnp.where(drop, den, 1.0)
    v = jnp.where(add, v_add, v_drop)
    coef = jnp.where(add, coef_add, jnp.where(drop, coef_drop, 0.0))
    gone = e_k & drop
    keep = 1.0 - gone.astype(dtype)
    M = (st.M + coef * v[:, None] * v[None, :]) * keep[:, None] * keep[None, :]
    into = e_k & add_g
    new_side = jnp.where(add, -p_sgn, 0.0).astype(jnp.int32)
    N, srow, sact = st.N, st.srow, st.sact
    if slotted:
        N = jnp.where(into[:, None], c_p[None, :], st.N) * keep[:, None]
        srow = jnp.where(into, p, jnp.where(gone, -1, st.srow)).astype(jnp.int32)
        sact = jnp.where(hit & move, new_side, st.sact)
        row = jnp.where(add, p, jnp.where(k < K, st.srow[jnp.clip(k, 0, K - 1)], m + k - K))
        hit = jnp.arange(m + nb) == row
    act = jnp.where(hit & move, new_side, st.act)
    status = jnp.where(solved, SOLVED, jnp.where(infeasible, PRIMAL_INFEASIBLE, st.status))
    return _State(
        z=z,
        lam=lam,
        M=M,
        N=N,
        srow=srow,
        sact=sact,
        act=act,
        p=jnp.where(live, jnp.where(add, -1, p), st.p).astype(jnp.int32),
        p_sgn=jnp.where(live, p_sgn, st.p_sgn),
        y_p=jnp.where(live & ~add, y_p, 0.0).astype(dtype),
        it=st.it + move.astype(jnp.int32),
        status=status.astype(jnp.int32),
    )


def _refine(rows: _Rows, z0, *, st: _State, nb, steps: int) -> _State:
    """Iterative refinement of lam on the working-set system (removes update drift).

    z_F sits on the box bounds, z_free = z0 + (N' lam)_free, and each step solves
    Ĉ Ĉ' dlam = b_S - N z with the maintained inverse.
    """
    dtype = z0.dtype
    m = rows.C.shape[0]
    K = st.M.shape[0]
    fix = (st.act[m:] != 0).astype(dtype) if nb else None
    occ = _occupied(st, m).astype(dtype)
    b = jnp.where(st.act < 0, rows.lo, jnp.where(st.act > 0, rows.hi, 0.0))
    N = _normals(rows, st)
    b_s = _slot_gather(b[:m], st.srow, 0.0) if st.N.shape[0] else b[:m]
    lam = st.lam[:K]

    def primal(lam):
        z = z0 + linalg.mm(lam, N)
        return z * (1.0 - fix) + b[m:] * fix if nb else z

    def residual(lam):
        return (b_s - linalg.mm(N, primal(lam))) * occ

    # A step is kept only where it shrinks the residual: with a working set close to
    # dependent (float32, slack-dominated rows) the maintained inverse can be too
    # inaccurate for the iteration to contract.
    # Below the rounding floor of the residual a step still improves lam along the
    # nearly dependent directions of the working set, so it is kept there too.
    eps = jnp.finfo(dtype).eps
    floor = 16 * eps * (1.0 + jnp.max(jnp.abs(b)) + jnp.max(rows.norm) * jnp.max(jnp.abs(z0)))
    res = residual(lam)
    for _ in range(steps):
        cand = lam + linalg.mm(st.M, res)
        res_c = residual(cand)
        better = jnp.max(jnp.abs(res_c)) <= jnp.maximum(jnp.max(jnp.abs(res)), floor)
        lam = jnp.where(better, cand, lam)
        res = jnp.where(better, res_c, res)
    z = primal(lam)
    if nb:
        lam = jnp.concatenate([lam, fix * (z - z0 - linalg.mm(lam, N))])
    # Final check of every row at the returned point: a violation 1e3 times the
    # selection threshold means the working-set system was too ill-conditioned for
    # this precision.
    w = linalg.mm(rows.C, z)
    w = jnp.concatenate([w, z]) if nb else w
    off = jnp.any((rows.lo - w > 1e3 * rows.thr_lo) | (w - rows.hi > 1e3 * rows.thr_hi))
    status = jnp.where((st.status == SOLVED) & off, INACCURATE, st.status)
    return st._replace(z=z, lam=lam, status=status)


def _cold_state(rows: _Rows, z0, nb):
    """Empty working set; with a box (diagonal P), start on the box clip of z0.

    The box normals are orthonormal in the scaled space, so adding every box row that
    z0 violates is exact Goldfarb–Idnani (no drop can occur between them); it saves one
    iteration per clipped coordinate.
    """
    dtype = z0.dtype
    m, n = rows.C.shape
    K = _slots(m, n)
    z = z0
    lam = jnp.zeros((K + nb,), dtype)
    act = jnp.zeros((m + nb,), jnp.int32)
    slotted = K < m
    sact = jnp.zeros((K + nb if slotted else 0,), jnp.int32)
    if nb:
        lo, hi = rows.lo[m:], rows.hi[m:]
        z = jnp.clip(z0, lo, jnp.maximum(lo, hi))
        side = jnp.where(z0 < lo, -1, jnp.where(z0 > hi, 1, 0)).astype(jnp.int32)
        act = act.at[m:].set(side)
        sact = sact.at[K:].set(side) if slotted else sact
        lam = lam.at[K:].set(z - z0)
    return _State(
        z=z,
        lam=lam,
        M=jnp.zeros((K, K), dtype),
        N=jnp.zeros((K if slotted else 0, n), dtype),
        srow=jnp.full((K if slotted else 0,), -1, jnp.int32),
        sact=sact,
        act=act,
        p=jnp.asarray(-1, jnp.int32),
        p_sgn=jnp.asarray(1.0, dtype),
        y_p=jnp.asarray(0.0, dtype),
        it=jnp.asarray(0, jnp.int32),
        status=jnp.asarray(_RUNNING, jnp.int32),
    )


def _warm_state(rows: _Rows, z0, nb, act0, dep_tol):
    """Working set from a previous active set, if it factors and is dual feasible."""
    dtype = z0.dtype
    C = rows.C
    m, n = C.shape
    K = _slots(m, n)
    cold = _cold_state(rows, z0, nb)
    # A row cannot be active on a side whose bound is now infinite.
    act0 = act0.astype(jnp.int32)
    act0 = jnp.where(
        ((act0 < 0) & jnp.isfinite(rows.lo)) | ((act0 > 0) & jnp.isfinite(rows.hi)), act0, 0
    )
    on_g = act0[:m] != 0
    if K < m:  # slotted: the active general rows fill the first slots in row order
        rank = jnp.cumsum(on_g) - 1
        onehot = on_g[:, None] & (rank[:, None] == np.arange(K)[None, :])  # (m, K)
        occ = jnp.any(onehot, axis=0)
        srow = jnp.where(occ, jnp.argmax(onehot, axis=0), -1).astype(jnp.int32)
        N_s = jnp.where(occ[:, None], C[jnp.clip(srow, 0, m - 1)], 0.0)
        s_side = _slot_gather(act0[:m], srow, 0)
        fixed_s = _entry_fixed(rows, srow, m, nb)
        norm_s = _slot_gather(rows.norm[:m], srow, 1.0)
    else:  # slot = row: the same values without the gathers
        occ = on_g
        N_s = jnp.where(on_g[:, None], C, 0.0)
        s_side = act0[:m]  # zero where the slot is empty
        fixed_s = rows.fixed  # read below only where the entry is occupied
        norm_s = jnp.where(on_g, rows.norm[:m], 1.0)
    sact = jnp.concatenate([s_side, act0[m:]]) if nb else s_side
    fix = (act0[m:] != 0).astype(dtype) if nb else None
    N_free = N_s * (1.0 - fix)[None, :] if nb else N_s
    occ_f = occ.astype(dtype)
    mask = occ_f[:, None] * occ_f[None, :]
    # multiply-and-sum, not `@`: batched, these two tiny dots were a sixth of the closed
    # loop's time on the kinematic plant (`linalg`)
    G = linalg.mm(N_free, N_free.T) * mask + np.eye(K, dtype=dtype) * (1.0 - occ_f)[:, None]
    # unrolled, not LAPACK: no custom call in the step (`linalg`)
    L = linalg.cholesky(G)
    L_inv = linalg.lower_triangular_inverse(L)
    M = linalg.mm(L_inv.T, L_inv) * mask
    if K < m:
        warm = cold._replace(M=M, N=N_s, srow=srow, sact=sact, act=act0)
    else:
        warm = cold._replace(M=M, act=act0)
    st = _refine(rows, z0, st=warm, nb=nb, steps=2)
    pivots = jnp.sum(L * np.eye(K, dtype=dtype), axis=1) ** 2  # no index arrays
    n_active = jnp.sum(act0 != 0)
    ok = (
        jnp.all(jnp.isfinite(M))
        & jnp.all(jnp.isfinite(st.lam))
        & jnp.all(pivots > dep_tol * norm_s**2)
        & jnp.all((-sact * st.lam >= 0.0) | fixed_s | (sact == 0))
        & (n_active <= n)
        & (jnp.sum(on_g) <= K)
    )
    return jax.tree.map(lambda w, c: jnp.where(ok, w, c), st, cold)


def _iterate(rows: _Rows, z0, nb, options: Options, st: _State) -> _State:
    """Goldfarb–Idnani iterations of one problem until it stops, then refinement."""
    _, dep_tol = options.tolerances(z0.dtype)

    def cond(s):
        return (s.status == _RUNNING) & (s.it < options.max_iter)

    st = lax.while_loop(
        cond, lambda s: _step(rows, z0, nb=nb, dep_tol=dep_tol, max_iter=options.max_iter, st=s), st
    )
    st = st._replace(status=jnp.where(st.status == _RUNNING, MAX_ITER, st.status))
    return _refine(rows, z0, st=st, nb=nb, steps=options.refinement(z0.dtype))


def _iterate_many(rows: _Rows, z0, nb, options: Options, st0: _State) -> _State:
    """The same for a batch (leading axis), scheduled on a fixed set of lanes.

    A vmapped while loop runs every instance for as many iterations as the slowest one
    needs (here ~3x the mean). Instead, `options.lanes` instances are iterated at once
    (one vmapped step per loop trip, so the lane state stays in cache); a lane whose
    instance stops writes it out and takes the next one from the queue. The loop then
    costs ~ (sum of iterations) / lanes trips, plus the tail of the last instances.
    """
    _, dep_tol = options.tolerances(z0.dtype)
    batch = z0.shape[0]
    leaves = jax.tree.leaves((rows, z0, st0))
    per_lane = sum(int(np.prod(a.shape[1:])) * a.dtype.itemsize for a in leaves)
    lanes = max(1, min(options.lanes, batch, max(8, _LANE_BYTES // per_lane)))
    step = jax.vmap(functools.partial(_step, nb=nb, dep_tol=dep_tol, max_iter=options.max_iter))

    def take(tree, idx):
        return jax.tree.map(lambda a: a[idx], tree)

    def select(mask, new, old):
        def sel(a, b):
            return jnp.where(mask.reshape(mask.shape + (1,) * (a.ndim - 1)), a, b)

        return jax.tree.map(sel, new, old)

    dtype = z0.dtype
    # The fields that vary per instance (slot fields are empty unless slotted).
    fields = [f for f in ("z", "lam", "M", "N", "srow", "sact", "act") if getattr(st0, f).size]
    widths = [getattr(st0, f)[0].size for f in fields]

    # Finished lanes are written out as one packed float row per lane: one scatter of
    # (lanes, width) costs about half of one scatter per state field.
    def pack(st):
        parts = [getattr(st, f).reshape(-1, w) for f, w in zip(fields, widths, strict=True)]
        parts.append(jnp.stack([st.it, st.status], axis=1))
        return jnp.concatenate([a.astype(dtype) for a in parts], axis=1)

    def unpack(flat):
        parts = jnp.split(flat, np.cumsum(widths), axis=1)
        out = {}
        for f, a in zip(fields, parts, strict=False):
            ref = getattr(st0, f)
            out[f] = a.reshape(ref.shape).astype(ref.dtype)
        ints = parts[-1].astype(jnp.int32)
        return out, ints[:, 0], ints[:, 1]

    class Carry(NamedTuple):
        rows: _Rows  # lanes' problem data, (lanes, ...)
        z0: jax.Array  # (lanes, n) float
        st: _State  # lanes' iterates, (lanes, ...)
        idx: jax.Array  # (lanes,) int32: instance held by each lane, >= batch when idle
        next: jax.Array  # () int32: first instance not yet handed to a lane
        out: jax.Array  # (batch, width) float: finished instances, packed

    def cond(c):
        return jnp.any(c.idx < batch)

    def body(c):
        # A few steps between refills: a lane that stops early idles for at most
        # _STEPS_PER_REFILL - 1 steps, and the write-out/refill cost is shared.
        st = lax.fori_loop(0, _STEPS_PER_REFILL, lambda _, s: step(c.rows, c.z0, st=s), c.st)
        stopped = (st.status != _RUNNING) | (st.it >= options.max_iter)
        done = stopped & (c.idx < batch)
        out = c.out.at[jnp.where(done, c.idx, batch)].set(pack(st), mode="drop")
        new_idx = jnp.where(done, c.next + jnp.cumsum(done) - 1, c.idx).astype(jnp.int32)
        src = jnp.clip(new_idx, 0, batch - 1)
        fresh = take(st0, src)
        # A lane left without work idles as "solved", so the step leaves it alone.
        fresh = fresh._replace(status=jnp.where(new_idx < batch, fresh.status, SOLVED))
        return Carry(
            rows=select(done, take(rows, src), c.rows),
            z0=select(done, take(z0, src), c.z0),
            st=select(done, fresh, st),
            idx=new_idx,
            next=c.next + jnp.sum(done).astype(jnp.int32),
            out=out,
        )

    idx = jnp.arange(lanes, dtype=jnp.int32)
    out = jnp.zeros((batch, sum(widths) + 2), dtype)
    c0 = Carry(take(rows, idx), take(z0, idx), take(st0, idx), idx, jnp.int32(lanes), out)
    parts, it, status = unpack(lax.while_loop(cond, body, c0).out)
    st = st0._replace(**parts, it=it, status=status)
    st = st._replace(status=jnp.where(st.status == _RUNNING, MAX_ITER, st.status))
    refine = functools.partial(_refine, nb=nb, steps=options.refinement(z0.dtype))
    return jax.vmap(refine)(rows, z0, st=st)


@functools.cache
def _kernel(nb: int, options: Options):
    """`_iterate` for one problem, with a vmap rule that calls `_iterate_many`."""

    @jax.custom_batching.custom_vmap
    def kernel(rows, z0, st0):
        return _iterate(rows, z0, nb, options, st0)

    @kernel.def_vmap
    def kernel_vmap(axis_size, in_batched, rows, z0, st0):
        def full(a, batched):
            return a if batched else jnp.broadcast_to(a, (axis_size, *a.shape))

        args = jax.tree.map(full, (rows, z0, st0), tuple(in_batched))
        out = _iterate_many(*args[:2], nb, options, args[2])
        return out, jax.tree.map(lambda _: True, out)

    return kernel


BACKENDS = ("jax", "native")
"""The implementations of the add/drop loop: `jax` (this module; the reference and the
GPU path) and `native` (`qp_native`: C++ behind the XLA FFI, CPU only). They share
everything else, the gradient included, and agree to rounding."""
_BACKEND_ENV = "JAXWBC_QP_BACKEND"
_scoped_backend: contextvars.ContextVar[str | None] = contextvars.ContextVar(
    "jaxwbc_qp_backend", default=None
)
_noted: list[bool] = []


@contextlib.contextmanager
def using_backend(backend: str):
    """Solve with `backend` inside the block where `solve` is given none. The choice is
    made when a function is traced, so a jitted function keeps the backend it was traced
    with; the exported artifact and `jaxwbc.Controller` are traced under
    `using_backend("jax")`, so that their step holds no custom call."""
    _check_backend("backend", backend, BACKENDS)
    token = _scoped_backend.set(backend)
    try:
        yield
    finally:
        _scoped_backend.reset(token)


def _check_backend(field: str, value, allowed) -> None:
    if value not in allowed:
        raise ConfigError(field, value, " or ".join(repr(a) for a in allowed))


def backend_in_effect(backend: str | None = None) -> str:
    """The backend `solve` uses: `backend` if given, else that of `using_backend`, else
    the environment's `JAXWBC_QP_BACKEND` (auto, jax or native; auto if unset). Auto is
    native where the library is built and jax computes on the CPU, else jax, with a
    one-line note where the library is missing."""
    if backend is not None:
        _check_backend("backend", backend, ("auto", *BACKENDS))
    else:  # `using_backend` checked its own value
        backend = _scoped_backend.get()
    if backend is None:
        backend = os.environ.get(_BACKEND_ENV, "auto")
        _check_backend(_BACKEND_ENV, backend, ("auto", *BACKENDS))
    if backend == "auto":
        if jax.default_backend() != "cpu":
            return "jax"
        if not qp_native.available():
            if not _noted:
                _noted.append(True)
                reason = qp_native.unavailable_reason()
                print(f"jaxwbc: the JAX QP is used: {reason}", file=sys.stderr)
            return "jax"
        return "native"
    if backend == "native" and not qp_native.available():
        raise ConfigError("backend", backend, f"'jax' here: {qp_native.unavailable_reason()}")
    return backend


def _gi_solve(rows: _Rows, z0, nb, act0, options: Options, backend: str) -> _State:
    _, dep_tol = options.tolerances(z0.dtype)
    # l > u on a row can never be met; say so before iterating.
    status = jnp.where(jnp.any(rows.lo > rows.hi), PRIMAL_INFEASIBLE, _RUNNING).astype(jnp.int32)
    if backend == "native":  # the warm start too: it factorises only the working set
        steps = options.refinement(z0.dtype)
        cold = _cold_state(rows, z0, nb)
        return qp_native.solve(rows, z0, cold, act0, status, nb, dep_tol, options.max_iter, steps)
    st = _cold_state(rows, z0, nb) if act0 is None else _warm_state(rows, z0, nb, act0, dep_tol)
    return _kernel(nb, options)(rows, z0, st._replace(status=status))


def _bad_input(P, q, A, l, u, lb, ub):
    finite = jnp.all(jnp.isfinite(P)) & jnp.all(jnp.isfinite(q)) & jnp.all(jnp.isfinite(A))
    ok_bounds = True
    for lo, hi in ((l, u), (lb, ub)):
        if lo is not None:
            ok_bounds = ok_bounds & ~jnp.any(jnp.isnan(lo) | jnp.isnan(hi))
            ok_bounds = ok_bounds & ~jnp.any((lo == jnp.inf) | (hi == -jnp.inf))
    pd = jnp.all(P > 0.0) if P.ndim == 1 else jnp.all(jnp.diagonal(P) > 0.0)
    return ~(finite & ok_bounds & pd)


def _sanitize(bad, P, q, A, l, u, lb, ub):
    """Replace the data of a bad problem by a harmless one, so nothing computes NaN."""
    n = q.shape[0]
    eye = jnp.ones((n,), P.dtype) if P.ndim == 1 else jnp.eye(n, dtype=P.dtype)
    P = jnp.where(bad, eye, P)
    q = jnp.where(bad, 0.0, q)
    A = jnp.where(bad, 0.0, A)
    l = jnp.where(bad, -jnp.inf, l)
    u = jnp.where(bad, jnp.inf, u)
    if lb is not None:
        lb = jnp.where(bad, -jnp.inf, lb)
        ub = jnp.where(bad, jnp.inf, ub)
    return P, q, A, l, u, lb, ub


def _row_norms(C):
    norm = jnp.sqrt(linalg.dot(C, C))
    return jnp.where(norm > 0.0, norm, 1.0)


def _forward(P, q, A, l, u, lb, ub, row_state0, options: Options, backend: str) -> Solution:
    dtype = q.dtype
    m, n = A.shape
    has_box = lb is not None
    bad = _bad_input(P, q, A, l, u, lb, ub)
    P, q, A, l, u, lb, ub = _sanitize(bad, P, q, A, l, u, lb, ub)

    if P.ndim == 1:
        sp = jnp.sqrt(P)
        C = A / sp[None, :]
        z0 = -q / sp
        nb = n if has_box else 0
        lo, hi = (jnp.concatenate([l, lb * sp]), jnp.concatenate([u, ub * sp])) if nb else (l, u)
        norm = _row_norms(C)
        norm = jnp.concatenate([norm, jnp.ones((n,), dtype)]) if nb else norm
    else:
        Ps = 0.5 * (P + P.T)
        L = jnp.linalg.cholesky(Ps)
        bad = bad | ~jnp.all(jnp.isfinite(L))
        L = jnp.where(bad, jnp.eye(n, dtype=dtype), L)
        # A L^{-T} as a product with the factor's inverse: batched, jaxlib's triangular
        # solve against the m rows loops over the instances on one thread, where XLA runs
        # the batch's products on all of them (1.5-3x less set-up at n = 33, m = 108).
        # The box's unit rows become L^{-T} itself.
        L_inv = jax.scipy.linalg.solve_triangular(L, jnp.eye(n, dtype=dtype), lower=True)
        C = jnp.concatenate([A @ L_inv.T, L_inv.T]) if has_box else A @ L_inv.T
        z0 = -jax.scipy.linalg.solve_triangular(L, q, lower=True)
        lo, hi = (jnp.concatenate([l, lb]), jnp.concatenate([u, ub])) if has_box else (l, u)
        nb = 0
        norm = _row_norms(C)
        lo = jnp.where(bad, -jnp.inf, lo)
        hi = jnp.where(bad, jnp.inf, hi)
    tol, _ = options.tolerances(dtype)
    # Violation thresholds: relative to the bound and to the size of the iterate the
    # row is evaluated at (|z0| bounds it up to the step lengths of the bounds).
    scale = norm * (1.0 + jnp.max(jnp.abs(z0)))
    thr_lo = tol * (scale + jnp.where(jnp.isfinite(lo), jnp.abs(lo), 0.0))
    thr_hi = tol * (scale + jnp.where(jnp.isfinite(hi), jnp.abs(hi), 0.0))
    rows = _Rows(C=C, lo=lo, hi=hi, norm=norm, thr_lo=thr_lo, thr_hi=thr_hi, fixed=lo == hi)

    st = _gi_solve(rows, z0, nb, row_state0, options, backend)

    # Back to x and to OSQP multipliers: z - z0 = C' lam + lam_box means
    # P x + q = A' lam + sqrt(P) lam_box, so y = -lam and y_box = -sqrt(P) lam_box.
    if P.ndim == 1:
        x = st.z / sp
    else:
        x = jax.scipy.linalg.solve_triangular(L.T, st.z, lower=False)
    # Slots back to rows: row r gathers the multiplier of the slot that holds it.
    K = st.M.shape[0]
    y_rows = -st.lam
    if st.N.shape[0]:
        holds = st.srow[:, None] == jnp.arange(rows.C.shape[0])[None, :]  # (K, m or m + n)
        y_rows = -jnp.concatenate([linalg.mm(st.lam[:K], holds.astype(dtype)), st.lam[K:]])
    if P.ndim == 1 and has_box:
        y_rows = jnp.concatenate([y_rows[:m], y_rows[m:] * sp])
    y, y_box = y_rows[:m], (y_rows[m:] if has_box else jnp.zeros((n,), dtype))
    active = st.act[:m]
    active_box = st.act[m:] if has_box else jnp.zeros((n,), jnp.int32)
    zero = jnp.asarray(0.0, dtype)
    return Solution(
        x=jnp.where(bad, zero, x),
        y=jnp.where(bad, zero, y),
        y_box=jnp.where(bad, zero, y_box),
        active=jnp.where(bad, 0, active),
        active_box=jnp.where(bad, 0, active_box),
        status=jnp.where(bad, NON_FINITE, st.status).astype(jnp.int32),
        iterations=st.it,
    )


@functools.partial(jax.custom_vjp, nondiff_argnums=(8, 9))
def _solve(P, q, A, l, u, lb, ub, row_state0, options, backend):
    return _forward(P, q, A, l, u, lb, ub, row_state0, options, backend)


def _solve_fwd(P, q, A, l, u, lb, ub, row_state0, options, backend):
    sol = _forward(P, q, A, l, u, lb, ub, row_state0, options, backend)
    return sol, (P, A, lb is not None, sol)


def _solve_bwd(options, backend, res, cot):
    """VJP by one solve with the KKT matrix of the final active set.

    With S the active rows (box rows appended as unit rows) and b_S their active
    bounds, the solution satisfies F = [P x + q + A_S' y_S; A_S x - b_S] = 0. For
    cotangents (x̄, ȳ_S), w = K^{-1} (x̄, ȳ_S) with K = [[P, A_S'], [A_S, 0]] gives
    q̄ = -w_x, P̄ = -sym(w_x x'), Ā = -(y w_x' + w_y x'), and b̄_S = w_y, which goes to
    l or u according to the side where the row is active (for l = u rows, the side of
    the multiplier's sign); inactive bounds get zero.
    """
    P, A, has_box, sol = res
    dtype = sol.x.dtype
    m, n = A.shape
    bad = sol.status == NON_FINITE
    A_ext = jnp.concatenate([A, jnp.eye(n, dtype=dtype)]) if has_box else A
    act = jnp.concatenate([sol.active, sol.active_box]) if has_box else sol.active
    y_ext = jnp.concatenate([sol.y, sol.y_box]) if has_box else sol.y
    ybar = jnp.concatenate([cot.y, cot.y_box]) if has_box else cot.y
    on = act != 0
    Pm = jnp.diag(P) if P.ndim == 1 else 0.5 * (P + P.T)
    As = A_ext * on[:, None].astype(dtype)
    r_total = A_ext.shape[0]
    K = jnp.block(
        [[Pm, As.T], [As, jnp.diag(jnp.where(on, 0.0, 1.0).astype(dtype))]],
    )
    K = jnp.where(bad, jnp.eye(n + r_total, dtype=dtype), K)
    rhs = jnp.concatenate([cot.x, jnp.where(on, ybar, 0.0)])
    w = jnp.linalg.solve(K, rhs)
    w = jnp.where(bad | ~jnp.all(jnp.isfinite(w)), 0.0, w)
    w_x, w_y = w[:n], w[n:]
    x = sol.x
    q_bar = -w_x
    if P.ndim == 1:
        P_bar = -w_x * x
    else:
        P_bar = -0.5 * (w_x[:, None] * x[None, :] + x[:, None] * w_x[None, :])
    A_bar = -(y_ext[:, None] * w_x[None, :] + w_y[:, None] * x[None, :])[:m]
    lo_bar = jnp.where(act < 0, w_y, 0.0)
    hi_bar = jnp.where(act > 0, w_y, 0.0)
    zeros = functools.partial(jnp.where, bad, 0.0)
    grads = [zeros(P_bar), zeros(q_bar), zeros(A_bar), zeros(lo_bar[:m]), zeros(hi_bar[:m])]
    if has_box:
        grads += [zeros(lo_bar[m:]), zeros(hi_bar[m:])]
    else:
        grads += [None, None]
    grads.append(None)
    return tuple(grads)


_solve.defvjp(_solve_fwd, _solve_bwd)


def solve(
    P: jax.Array,
    q: jax.Array,
    A: jax.Array,
    l: jax.Array,
    u: jax.Array,
    lb: jax.Array | None = None,
    ub: jax.Array | None = None,
    *,
    warm_start: Solution | None = None,
    options: Options = Options(),  # frozen and hashable: a safe default
    backend: str | None = None,
) -> Solution:
    """Solve min 1/2 x'Px + q'x s.t. l <= Ax <= u, lb <= x <= ub, exactly.

    Args:
        P: (n,) positive diagonal of P (fast path), or (n, n) symmetric positive
            definite matrix.
        q: (n,) linear cost.
        A: (m, n) constraint rows, m >= 1.
        l: (m,) lower bounds, -inf allowed (l = u for an equality row).
        u: (m,) upper bounds, +inf allowed (l = -inf, u = +inf masks a row).
        lb: optional (n,) lower bounds on x, -inf allowed.
        ub: optional (n,) upper bounds on x, +inf allowed (given together with lb).
        warm_start: a previous `Solution` of a problem of the same shapes; its active
            set is the starting working set when it is dual feasible.
        options: static `Options`.
        backend: "jax" or "native" (`BACKENDS`); None means `backend_in_effect()`.

    Returns:
        The `Solution`; `status` says whether it is exact (`SOLVED`).

    Raises:
        ConfigError: for inconsistent shapes or dtypes (checked eagerly).
    """
    q = jnp.asarray(q)
    dtype = q.dtype
    if not jnp.issubdtype(dtype, jnp.floating):
        raise ConfigError("q.dtype", dtype, "a floating dtype (float32 or float64)")
    n = q.shape[-1] if q.ndim else 0
    P, A, l, u = (jnp.asarray(v) for v in (P, A, l, u))
    if q.ndim != 1:
        raise ConfigError("q.shape", q.shape, "(n,); batch with jax.vmap")
    if P.shape not in ((n,), (n, n)):
        raise ConfigError("P.shape", P.shape, f"({n},) for a diagonal or ({n}, {n})")
    if A.ndim != 2 or A.shape[1] != n or A.shape[0] < 1:
        raise ConfigError("A.shape", A.shape, f"(m, {n}) with m >= 1")
    m = A.shape[0]
    for name, v in (("l", l), ("u", u)):
        if v.shape != (m,):
            raise ConfigError(f"{name}.shape", v.shape, f"({m},)")
    if (lb is None) != (ub is None):
        raise ConfigError("lb/ub", (lb is None, ub is None), "both given or both None")
    if lb is not None:
        lb, ub = jnp.asarray(lb), jnp.asarray(ub)
        for name, v in (("lb", lb), ("ub", ub)):
            if v.shape != (n,):
                raise ConfigError(f"{name}.shape", v.shape, f"({n},)")
    arrays = [P, A, l, u] + ([lb, ub] if lb is not None else [])
    for v in arrays:
        if v.dtype != dtype:
            raise ConfigError("dtype", v.dtype, f"all arrays of one dtype ({dtype})")
    if not isinstance(options, Options):
        raise ConfigError("options", options, "an Options instance")
    row_state0 = None
    if warm_start is not None:
        row_state0 = warm_start.active
        if lb is not None:
            row_state0 = jnp.concatenate([row_state0, warm_start.active_box])
        if row_state0.shape != (m + (n if lb is not None else 0),):
            raise ConfigError(
                "warm_start.active", row_state0.shape, "a Solution of the same shapes"
            )
    return _solve(P, q, A, l, u, lb, ub, row_state0, options, backend_in_effect(backend))
