"""The whole-body QP of one control step: its cost, its speed box, its rows.

    min  ||qdot - qdot_adm||_W^2 + sum_m l_m delta_m^2
    s.t. lower <= normal . qdot + delta <= upper      (the CBF rows, one slack each)
         (dt J_m^T F_e) . qdot >= eps - T              (the tank row, hard)
         |qdot| <= (wheel_speed_max, joint_speed_max)  (the box)

The variables are x = (qdot (N_QDOT,), delta (k,)); P = diag(2 W, 2 l), q = (-2 W
qdot_adm, 0). W (`qdot_weight`) both sets the cost and shares the motion between base
and arm in qdot_adm, the W-weighted damped pseudo-inverse of J_m applied to the
admittance velocity: argmin ||qdot||_W subject to J_m qdot = xd_a. With W = I it is the
paper's plain J_m^+ xd_a; the plain pseudo-inverse favours the arm about 250-fold (a
wheel rad/s moves the tool by r = 0.0625 m/s, an arm rad/s by about 1 m/s), so the
default weights the wheels by r^2 / 2 to let the base carry the load.
"""

from __future__ import annotations

from typing import NamedTuple

import jax
import jax.numpy as jnp
import numpy as np

from jaxwbc.control import kinematics, qp
from jaxwbc.control.barriers import Rows
from jaxwbc.control.fields import ParamGroup, group, param
from jaxwbc.control.robot import N_JOINTS, N_QDOT, N_WHEELS

OPTIONS = qp.Options(max_iter=60)
"""The solver's options for the controller QP (it needs <= 25 add/drop steps)."""


@group
class MotionParams(ParamGroup):
    """The QP's cost weights and speed limits.

    Defaults: UR10e speed limits (2.09 rad/s base and shoulder, 3.14 rad/s the others);
    wheels 24 rad/s (MiR100 top speed 1.5 m/s at r = 0.0625 m); wheels weighted 0.002
    (module docstring).
    """

    joint_speed_max: jax.Array = param(
        [2.0944, 2.0944, 3.1416, 3.1416, 3.1416, 3.1416], shape=(N_JOINTS,), unit="rad/s",
        gt=0, doc="the box on the arm joint speeds",
    )  # fmt: skip
    wheel_speed_max: jax.Array = param(24.0, unit="rad/s", gt=0, doc="the box on the wheels")
    qdot_weight: jax.Array = param(
        [0.002, 0.002, 1.0, 1.0, 1.0, 1.0, 1.0, 1.0], shape=(N_QDOT,), gt=0,
        doc="W of the cost ||qdot - qdot_adm||_W^2 (wheels, then joints)",
    )  # fmt: skip


class Problem(NamedTuple):
    """The QP in `qp.solve`'s form (n = N_QDOT + k variables, k + 1 rows)."""

    P: jax.Array  # (n,) diagonal of the cost's Hessian
    q: jax.Array  # (n,)
    A: jax.Array  # (k + 1, n) the CBF rows with their slacks, then the tank row
    lower: jax.Array  # (k + 1,)
    upper: jax.Array  # (k + 1,)
    box: jax.Array  # (n,) |x| <= box (infinite on the slacks)


def size(rows: int) -> tuple[int, int]:
    """(variables, general rows) of the QP with `rows` CBF rows."""
    return N_QDOT + rows, rows + 1


def admittance_qdot(params: MotionParams, J: jax.Array, velocity: jax.Array) -> jax.Array:
    """qdot_adm (N_QDOT,): the W-weighted damped pseudo-inverse of J applied to `velocity`."""
    weight = jnp.asarray(params.qdot_weight, J.dtype)
    scale = jax.lax.rsqrt(weight)
    return scale * kinematics.damped_least_squares(J * scale[None, :], velocity)


def speed_max(params: MotionParams, dtype) -> jax.Array:
    """(N_QDOT,) the box on |qdot|: wheels, then joints."""
    return jnp.concatenate(
        [jnp.broadcast_to(params.wheel_speed_max, (N_WHEELS,)), params.joint_speed_max]
    ).astype(dtype)


def speed_limited_scale(params: MotionParams, qdot_adm: jax.Array) -> jax.Array:
    """s in (0, 1]: the largest scaling of qdot_adm that keeps it in the box.

    Where a drive's bound binds, the controller scales the admittance velocity (and so
    qdot_adm, linear in it) by s before the QP. Without it the box would clip the
    binding drives alone: with the base at its top speed the wheels' difference, the
    steering, is clipped away and the arm swings to steer in its place, pushing the
    plank sideways. Scaled, the motion keeps its direction at a feasible speed, and the
    admittance holds that speed as its own, so it does not wind up beyond what the
    drives deliver. The admittance's kinetic energy 1/2 xd^T M xd becomes s^2 times
    itself: the scaling only takes energy out of the virtual dynamics.
    """
    ratio = jnp.max(jnp.abs(qdot_adm) / speed_max(params, qdot_adm.dtype))
    over = ratio > 1.0
    return jnp.where(over, 1.0 / jnp.where(over, ratio, 1.0), 1.0).astype(qdot_adm.dtype)


def assemble(
    params: MotionParams, rows: Rows, tank_normal, tank_lower, qdot_adm: jax.Array
) -> Problem:
    """The QP of the module docstring from the stacked CBF rows and the tank row."""
    dtype = qdot_adm.dtype
    k = rows.lower.shape[0]
    weight = jnp.asarray(params.qdot_weight, dtype)
    inf = jnp.asarray(jnp.inf, dtype)
    A = jnp.concatenate(
        [
            jnp.concatenate([rows.normal, jnp.asarray(np.eye(k, dtype=dtype))], axis=1),
            jnp.concatenate([tank_normal, jnp.zeros((k,), dtype)])[None, :],
        ]
    )
    return Problem(
        P=2 * jnp.concatenate([weight, jnp.asarray(rows.weight, dtype)]),
        q=jnp.concatenate([-2 * weight * qdot_adm, jnp.zeros((k,), dtype)]),
        A=A,
        lower=jnp.concatenate([rows.lower, tank_lower[None]]),
        upper=jnp.concatenate([rows.upper, inf[None]]),
        box=jnp.concatenate([speed_max(params, dtype), jnp.full((k,), inf)]),
    )


def solve(problem: Problem, warm_start: qp.Solution) -> qp.Solution:
    return qp.solve(
        problem.P, problem.q, problem.A, problem.lower, problem.upper, -problem.box,
        problem.box, warm_start=warm_start, options=OPTIONS,
    )  # fmt: skip


def empty_solution(rows: int, dtype) -> qp.Solution:
    """A cold-start `qp.Solution` of the right size (the state before the first step)."""
    n, m = size(rows)
    return qp.Solution(
        x=jnp.zeros((n,), dtype),
        y=jnp.zeros((m,), dtype),
        y_box=jnp.zeros((n,), dtype),
        active=jnp.zeros((m,), jnp.int32),
        active_box=jnp.zeros((n,), jnp.int32),
        status=jnp.asarray(qp.SOLVED, jnp.int32),
        iterations=jnp.asarray(0, jnp.int32),
    )
