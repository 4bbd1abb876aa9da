"""Control barrier function (CBF) rows: plank-obstacle safety, workspace cylinders,
joint position limits.

Every task returns the same small contract, `Rows`: a block of constraint rows on the
joint velocities qdot (8,), each relaxed by its own slack delta,

    lower <= normal . qdot + delta <= upper,

with the barrier value h and the slack weight of each row; the controller stacks the
blocks into the QP. A CBF h(q, t) >= 0 is kept invariant by asking

    dh/dt = (dh/dq) qdot + dh/dt|_q >= -gamma h     (linear class-K function gamma h),

i.e. normal = dh/dq, lower = -gamma h - dh/dt|_q, upper = +inf. A masked row has
lower = -inf, upper = +inf and a zero normal: it constrains nothing, and its slack,
being free and penalised, is 0, so it costs nothing.
"""

from __future__ import annotations

from typing import NamedTuple

import jax
import jax.numpy as jnp
import numpy as np

from jaxwbc.control import kinematics, linalg
from jaxwbc.control.fields import ParamGroup, flag, group, param
from jaxwbc.control.robot import N_JOINTS, N_WHEELS


@group
class BarrierParams(ParamGroup):
    """CBF gains gamma (1/s) of the class-K functions gamma h, slack weights l_m (larger
    is stiffer: the priorities), the safety distance, the workspace radii, the joint
    ranges, and which barriers are in force.

    Defaults: gains 2/s (safety) and 5/s (cylinders, joints); slack weights 1e4 (safety,
    joints) and 1e3 (cylinders): safety first; D_min = 0.3 m (the paper); R1 = 0.35 m,
    R2 = 1.1 m (UR10e reach 1.3 m); UR10e joint ranges (+-2 pi, elbow +-pi).
    """

    gain_safety: jax.Array = param(2.0, unit="1/s", gt=0, doc="plank-obstacle CBF gain")
    gain_inner_cylinder: jax.Array = param(5.0, unit="1/s", gt=0, doc="R1 cylinder CBF gain")
    gain_outer_cylinder: jax.Array = param(5.0, unit="1/s", gt=0, doc="R2 cylinder CBF gain")
    gain_joint_limits: jax.Array = param(5.0, unit="1/s", gt=0, doc="joint-limit CBF gain")
    weight_safety: jax.Array = param(1e4, gt=0, doc="slack weight of the safety rows")
    weight_inner_cylinder: jax.Array = param(1e3, gt=0, doc="slack weight of the R1 row")
    weight_outer_cylinder: jax.Array = param(1e3, gt=0, doc="slack weight of the R2 row")
    weight_joint_limits: jax.Array = param(1e4, gt=0, doc="slack weight of the joint rows")
    safety_distance: jax.Array = param(
        0.3, unit="m", gt=0, doc="D_min, least plank-obstacle distance"
    )
    inner_radius: jax.Array = param(0.35, unit="m", gt=0, doc="R1: the tool stays outside it")
    outer_radius: jax.Array = param(
        1.1, unit="m", gt="inner_radius", doc="R2 > R1: the tool stays inside it"
    )
    joint_position_min: jax.Array = param(
        [-2 * np.pi, -2 * np.pi, -np.pi, -2 * np.pi, -2 * np.pi, -2 * np.pi],
        shape=(N_JOINTS,), unit="rad", doc="lower joint limits",
    )  # fmt: skip
    joint_position_max: jax.Array = param(
        [2 * np.pi, 2 * np.pi, np.pi, 2 * np.pi, 2 * np.pi, 2 * np.pi],
        shape=(N_JOINTS,), unit="rad", gt="joint_position_min", doc="upper joint limits",
    )  # fmt: skip
    enable_safety: bool = flag(True, "the plank-obstacle rows are in force")
    enable_inner_cylinder: bool = flag(True, "the R1 row is in force")
    enable_outer_cylinder: bool = flag(True, "the R2 row is in force")
    enable_joint_limits: bool = flag(True, "the joint-limit rows are in force")
    safety_arm_only: bool = flag(
        False, "the paper's arm-only safety row instead of the full-Jacobian one"
    )


class Rows(NamedTuple):
    """A block of k slack-relaxed constraint rows on qdot."""

    normal: jax.Array  # (k, N_QDOT) dh/dq for each row
    lower: jax.Array  # (k,) lower bound on normal . qdot + delta, -inf if none
    upper: jax.Array  # (k,) upper bound, +inf if none
    value: jax.Array  # (k,) barrier value h (m^2 for distances, rad for joints)
    weight: jax.Array  # (k,) slack weight l_m in the cost l_m delta^2
    mask: jax.Array  # (k,) bool: the row is in force


def _masked(rows: Rows) -> Rows:
    inf = jnp.asarray(jnp.inf, rows.lower.dtype)
    mask = rows.mask
    return rows._replace(
        normal=jnp.where(mask[:, None], rows.normal, 0.0),
        lower=jnp.where(mask, rows.lower, -inf),
        upper=jnp.where(mask, rows.upper, inf),
    )


def stack(*blocks: Rows) -> Rows:
    """Concatenate blocks of rows (masked rows already neutralised) in the given order."""
    return Rows(*(jnp.concatenate(parts) for parts in zip(*map(_masked, blocks), strict=True)))


def closest_on_segment(start: jax.Array, end: jax.Array, point: jax.Array):
    """Closest point of the segment [start, end] to `point`: (parameter s in [0, 1], point)."""
    axis = end - start
    s = jnp.clip(jnp.dot(point - start, axis) / jnp.dot(axis, axis), 0.0, 1.0)
    return s, start + s * axis


def plank_safety(
    params: BarrierParams,
    robot,
    kin: kinematics.WholeBody,
    obstacles: jax.Array,
    obstacle_velocities: jax.Array,
    obstacle_mask: jax.Array,
    wheel_speeds_prev: jax.Array,
) -> tuple[Rows, jax.Array]:
    """Safety rows between the plank capsule and each obstacle point; and the distances.

    The capsule is the segment from the tool point p_E to the far end
    p_E + length R_world_tool axis, inflated by the plank half-width r_c (two
    hemispheres and a cylinder). For an obstacle x_o with closest segment point x_c,
    d = ||x_o - x_c|| - r_c and the paper's barrier is h = d^2 - D_min^2.

    Sign derivation. Let n = (x_c - x_o) / ||x_c - x_o||, the unit vector from the
    obstacle to the plank. By the envelope theorem (x_c minimises the distance over
    the segment, so moving along the segment changes it only to second order, and at a
    clipped end the constraint s in [0, 1] is what holds s), the distance changes as
        dd/dt = n . (v_c - v_o),    v_c = J_c qdot,
    where J_c is the Jacobian of the plank's material point at x_c. Hence
        dh/dt = 2 d n . J_c qdot - 2 d n . v_o >= -gamma h.
    The paper prints 2 (x_obs - x_c)^T J_lim qdot >= -alpha(h) + delta: its gradient
    points from the plank to the obstacle, which is the direction that *decreases* the
    distance, so it would steer the plank into the obstacle; the row here has the
    opposite (correct) sign, and the slack on the relaxing side.

    Two departures, both inactive wherever the plank is outside the obstacle's
    capsule: h = d |d| - D_min^2 (equal to d^2 - D_min^2 for d >= 0, but monotone, so
    a point that got inside the capsule is pushed out rather than deeper in), with
    gradient 2 |d| n; and n = 0 when the obstacle lies exactly on the axis.

    Which joints act. By default (`params.safety_arm_only = False`) the row has the
    full point Jacobian, the exact dh/dt:
        2 |d| n . J_c qdot >= -gamma h + 2 |d| n . v_o,
    so the QP may slow or steer the base as well as move the arm. The paper uses only
    the arm columns (J_lim), so that the base does not swerve because of the plank;
    `safety_arm_only = True` does that, with the base's motion predicted from the last
    commanded wheel speeds (one control period of lag) and entered in the bound like
    the obstacle's own velocity (in the arm's view the obstacle moves by -J_c,base w):
        2 |d| n . J_c,arm qdot >= -gamma h + 2 |d| n . (v_o - J_c,base w_prev).
    Measured in closed loop, the arm-only row fails whenever the base drives the plank
    towards an obstacle faster than the arm can pull it back: in the `obstacle`
    scenario the arm saturated every joint, the operator's force reached ~1000 N and d
    fell to 0.003 m, against 0.3 m asked. Hence the default.
    """
    start = kin.p_world_tool
    end = start + linalg.mm(kin.R_world_tool, robot.plank_length * robot.plank_axis_tool)

    def one(point, velocity):
        _, closest = closest_on_segment(start, end, point)
        offset = closest - point
        norm = jnp.sqrt(jnp.dot(offset, offset) + jnp.finfo(offset.dtype).tiny)
        n = jnp.where(norm > 1e-12, offset / norm, 0.0)
        d = norm - robot.plank_half_width
        h = d * jnp.abs(d) - params.safety_distance**2
        J_c = kinematics.offset_point_jacobian(kin.jacobian, closest - start)
        gain = 2 * jnp.abs(d)
        if params.safety_arm_only:  # static: the paper's J_lim, base motion as drift
            base_velocity = linalg.mm(J_c[:, :N_WHEELS], wheel_speeds_prev)
            normal = gain * linalg.mm(n, kinematics.arm_only(J_c))
            lower = -params.gain_safety * h + gain * jnp.dot(n, velocity - base_velocity)
        else:
            normal = gain * linalg.mm(n, J_c)
            lower = -params.gain_safety * h + gain * jnp.dot(n, velocity)
        return normal, lower, h, d

    normal, lower, h, distance = jax.vmap(one)(obstacles, obstacle_velocities)
    k = obstacles.shape[0]
    rows = Rows(
        normal=normal,
        lower=lower,
        upper=jnp.full((k,), jnp.inf, lower.dtype),
        value=h,
        weight=jnp.broadcast_to(params.weight_safety, (k,)),
        mask=obstacle_mask & params.enable_safety,
    )
    return rows, distance


def workspace_cylinders(params: BarrierParams, kin: kinematics.WholeBody) -> Rows:
    """Inner (R1) and outer (R2) vertical cylinders about the arm base axis.

    d1^2 = x^2 + y^2 of the tool point in the arm base frame, whose velocity is the arm
    Jacobian's linear block times the arm joint speeds (the base moves the arm base
    with the tool, so it does not change d1):
        d(d1^2)/dt = 2 (x, y, 0) . J_arm,lin qd_arm =: a . qdot  (wheel entries 0).
    h_cyl1 = d1^2 - R1^2 (tool stays out of the inner cylinder: no self-collision):
        a . qdot >= -gamma_1 h_cyl1;
    h_cyl2 = R2^2 - d1^2 (tool stays inside the outer one: no outreach singularity):
        -a . qdot >= -gamma_2 h_cyl2.
    """
    x, y = kin.p_arm_tool[0], kin.p_arm_tool[1]
    radius_sq = x * x + y * y
    arm_row = 2 * (x * kin.jacobian_arm[0] + y * kin.jacobian_arm[1])
    a = jnp.concatenate([jnp.zeros((N_WHEELS,), arm_row.dtype), arm_row])
    h = jnp.stack([radius_sq - params.inner_radius**2, params.outer_radius**2 - radius_sq])
    gains = jnp.stack([params.gain_inner_cylinder, params.gain_outer_cylinder])
    return Rows(
        normal=jnp.stack([a, -a]),
        lower=-gains * h,
        upper=jnp.full((2,), jnp.inf, h.dtype),
        value=h,
        weight=jnp.stack([params.weight_inner_cylinder, params.weight_outer_cylinder]),
        mask=jnp.stack(
            [jnp.asarray(params.enable_inner_cylinder), jnp.asarray(params.enable_outer_cylinder)]
        ),
    )


def joint_limits(params: BarrierParams, q_arm: jax.Array) -> Rows:
    """One two-sided row per arm joint for its position limits.

    h_lo = q - q_min and h_hi = q_max - q give qd >= -gamma h_lo and qd <= gamma h_hi.
    Both bound the same normal, so they share one row and one free slack:
        -gamma (q - q_min) <= qd + delta <= gamma (q_max - q),
    which equals two one-sided rows with non-negative slacks (only one side can be
    violated at a time, since the interval is non-empty whenever q_min <= q_max). The
    row's `value` is min(h_lo, h_hi), the margin to the nearer limit.
    """
    h_lo = q_arm - params.joint_position_min
    h_hi = params.joint_position_max - q_arm
    # a numpy constant: a computed one is hoisted out of the step's in-line kernel
    normal = jnp.asarray(np.eye(N_JOINTS, N_WHEELS + N_JOINTS, N_WHEELS, dtype=q_arm.dtype))
    return Rows(
        normal=normal,
        lower=-params.gain_joint_limits * h_lo,
        upper=params.gain_joint_limits * h_hi,
        value=jnp.minimum(h_lo, h_hi),
        weight=jnp.broadcast_to(params.weight_joint_limits, (N_JOINTS,)),
        mask=jnp.broadcast_to(jnp.asarray(params.enable_joint_limits), (N_JOINTS,)),
    )
