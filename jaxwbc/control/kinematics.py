"""Whole-body kinematics: UR10e forward kinematics, the differential-drive base with its
IO-SFL point, and the augmented Jacobian J_m = [H J_B, J_A] of the paper.

Joint-space velocity ordering everywhere: qdot = (w_l, w_r, qd_1, ..., qd_6) — left and
right wheel speeds (rad/s), then the six arm joint speeds (rad/s).

Wheel convention (the project's, in every module): forward speed v = r (w_r + w_l) / 2
and yaw rate w = r (w_r - w_l) / L, yaw counter-clockwise positive. The paper's base Jacobian
(eq. jac_diff_drive) has yaw row (r/L, -r/L), i.e. w = r (w_l - w_r) / L: with the
paper's numbering the left wheel turns the base clockwise. Its IO-SFL Jacobian J_B is
consistent with its own sign; ours is the same matrix with the wheel labels swapped,
which is what a counter-clockwise yaw demands.

Twists are (linear velocity of the tool point, angular velocity), both in the world
frame, so that they pair with a wrench (force, torque about the tool point) measured
in the world frame.

All functions are pure JAX, shape-static, and work in float32 and float64.
"""

from __future__ import annotations

from typing import NamedTuple

import jax
import jax.numpy as jnp
import numpy as np

from jaxwbc.control.linalg import mm
from jaxwbc.control.robot import Robot

# Below this smallest singular value (in the mixed units of J_m) the pseudo-inverse is
# damped. It is also the bound: ||damped_pinv(J)||_2 <= 1 / PINV_THRESHOLD.
PINV_THRESHOLD = 0.05


def rot_z(angle: jax.Array) -> jax.Array:
    """(3, 3) rotation by `angle` about z."""
    c, s = jnp.cos(angle), jnp.sin(angle)
    zero, one = jnp.zeros_like(c), jnp.ones_like(c)
    return jnp.stack(
        [jnp.stack([c, -s, zero]), jnp.stack([s, c, zero]), jnp.stack([zero, zero, one])]
    )


def skew(v: jax.Array) -> jax.Array:
    """(3, 3) matrix [v]x with [v]x u = v x u."""
    zero = jnp.zeros_like(v[0])
    return jnp.stack(
        [
            jnp.stack([zero, -v[2], v[1]]),
            jnp.stack([v[2], zero, -v[0]]),
            jnp.stack([-v[1], v[0], zero]),
        ]
    )


def _dh(theta: jax.Array, d: jax.Array, a: jax.Array, alpha: jax.Array) -> jax.Array:
    """Standard DH link transform Rot_z(theta) Trans_z(d) Trans_x(a) Rot_x(alpha)."""
    ct, st = jnp.cos(theta), jnp.sin(theta)
    ca, sa = jnp.cos(alpha), jnp.sin(alpha)
    zero, one = jnp.zeros_like(ct), jnp.ones_like(ct)
    return jnp.stack(
        [
            jnp.stack([ct, -st * ca, st * sa, a * ct]),
            jnp.stack([st, ct * ca, -ct * sa, a * st]),
            jnp.stack([zero, sa, ca, d + zero]),
            jnp.stack([zero, zero, zero, one]),
        ]
    )


def arm_frames(robot: Robot, q_arm: jax.Array) -> jax.Array:
    """(7, 4, 4) DH frames 0..6 of the arm in the arm base frame (frame 0 is identity)."""
    links = jax.vmap(_dh)(q_arm, robot.dh_d, robot.dh_a, robot.dh_alpha)
    frames = [jnp.asarray(np.eye(4, dtype=links.dtype))]
    for link in links:
        frames.append(mm(frames[-1], link))
    return jnp.stack(frames)


def arm_fk(robot: Robot, q_arm: jax.Array) -> jax.Array:
    """(4, 4) flange pose (DH frame 6) in the arm base frame, standard UR DH."""
    return arm_frames(robot, q_arm)[-1]


def _jacobian_from_frames(frames: jax.Array, p: jax.Array) -> jax.Array:
    """(6, 6): column i is (z_{i-1} x (p - o_{i-1}), z_{i-1}), revolute joint about z_{i-1}."""
    axes = frames[:-1, :3, 2]
    linear = jnp.cross(axes, p[None, :] - frames[:-1, :3, 3])
    return jnp.concatenate([linear.T, axes.T], axis=0)


def _tool_in_arm(robot: Robot, flange: jax.Array) -> tuple[jax.Array, jax.Array]:
    rotation = flange[:3, :3]
    return mm(rotation, robot.p_flange_tool) + flange[:3, 3], mm(rotation, robot.R_flange_tool)


def base_rotation(base_pose: jax.Array) -> jax.Array:
    """(3, 3) R_world_base for base_pose = (x, y, theta)."""
    return rot_z(base_pose[2])


def _arm_base_in_world(robot: Robot, base_pose: jax.Array) -> tuple[jax.Array, jax.Array]:
    R_world_base = base_rotation(base_pose)
    p_world_base = jnp.stack([base_pose[0], base_pose[1], jnp.zeros_like(base_pose[0])])
    R_world_arm = mm(R_world_base, rot_z(robot.yaw_base_arm))
    p_world_arm = p_world_base + mm(R_world_base, robot.p_base_arm)
    return p_world_arm, R_world_arm


def tool_pose(robot: Robot, base_pose: jax.Array, q_arm: jax.Array) -> tuple[jax.Array, jax.Array]:
    """Tool frame in the world: (p_world_tool (3,), R_world_tool (3, 3))."""
    p_world_arm, R_world_arm = _arm_base_in_world(robot, base_pose)
    p_arm_tool, R_arm_tool = _tool_in_arm(robot, arm_fk(robot, q_arm))
    return p_world_arm + mm(R_world_arm, p_arm_tool), mm(R_world_arm, R_arm_tool)


def io_sfl_point(robot: Robot, base_pose: jax.Array) -> jax.Array:
    """(3,) world position of the IO-SFL point B, b ahead of the wheel axis, on the floor."""
    theta = base_pose[2]
    b = robot.io_sfl_offset
    return jnp.stack(
        [base_pose[0] + b * jnp.cos(theta), base_pose[1] + b * jnp.sin(theta), jnp.zeros_like(b)]
    )


def io_sfl_jacobian(robot: Robot, base_pose: jax.Array) -> jax.Array:
    """(6, 2) J_B: wheel speeds (w_l, w_r) to the twist of the IO-SFL point B in the world.

    v_B = v (cos theta, sin theta) + w b (-sin theta, cos theta), yaw rate w; rows 2-4
    (z, roll, pitch) are zero for a planar base.
    """
    r, L, b = robot.wheel_radius, robot.wheel_separation, robot.io_sfl_offset
    c, s = jnp.cos(base_pose[2]), jnp.sin(base_pose[2])
    zero = jnp.zeros_like(c)
    # d(v, w)/d(w_l, w_r) = [[r/2, r/2], [-r/L, r/L]]
    vx_left, vx_right = r * c / 2 + b * r * s / L, r * c / 2 - b * r * s / L
    vy_left, vy_right = r * s / 2 - b * r * c / L, r * s / 2 + b * r * c / L
    return jnp.stack(
        [
            jnp.stack([vx_left, vx_right]),
            jnp.stack([vy_left, vy_right]),
            jnp.stack([zero, zero]),
            jnp.stack([zero, zero]),
            jnp.stack([zero, zero]),
            jnp.stack([-r / L + zero, r / L + zero]),
        ]
    )


def transport_map(p_world_from: jax.Array, p_world_to: jax.Array) -> jax.Array:
    """(6, 6) H: planar twist of a point B on the base to the twist of a point E.

    v_E = v_B + w_z e_z x (p_E - p_B). The offset p_E - p_B is in the world frame: the
    paper writes H with the tool's coordinates in the frame of B, which is the same
    only when the base heading is zero (the base frame and the world then coincide
    in orientation). The rigid-body law needs the world-frame offset, and with it the
    choice of b drops out of J_m qdot (the tests check both).
    """
    offset = p_world_to - p_world_from
    dtype = offset.dtype
    # numpy constants, not .at[].set: a scatter's indices are computed at run time,
    # outside the step's one in-line kernel (`live.in_line`)
    return (
        jnp.asarray(_H_IDENTITY.astype(dtype))
        - offset[1] * jnp.asarray(_H_X_FROM_YAW.astype(dtype))
        + offset[0] * jnp.asarray(_H_Y_FROM_YAW.astype(dtype))
    )


_H_IDENTITY = np.diag([1.0, 1.0, 0.0, 0.0, 0.0, 1.0])  # v_x, v_y, w_z carried over
_H_X_FROM_YAW = np.zeros((6, 6))
_H_X_FROM_YAW[0, 5] = 1.0
_H_Y_FROM_YAW = np.zeros((6, 6))
_H_Y_FROM_YAW[1, 5] = 1.0


class WholeBody(NamedTuple):
    """Everything a control step needs from the kinematics, from one pass of the FK."""

    p_world_tool: jax.Array  # (3,) m
    R_world_tool: jax.Array  # (3, 3)
    jacobian: jax.Array  # (6, 8) J_m: tool twist (world) from (w_l, w_r, qd_1..qd_6)
    p_arm_tool: jax.Array  # (3,) m, tool point in the arm base frame
    jacobian_arm: jax.Array  # (6, 6) arm Jacobian of the tool point, arm base frame


def whole_body(robot: Robot, base_pose: jax.Array, q_arm: jax.Array) -> WholeBody:
    """Tool pose and the augmented Jacobian J_m = [H J_B, J_A], sharing one FK pass.

    J_m rows: tool-point linear velocity, then angular velocity, world frame. Columns:
    (w_l, w_r, qd_1..qd_6). J_A is the arm's geometric Jacobian of the tool point
    rotated into the world: because both rows are world-frame vectors about the tool
    point, the paper's adjoint maps reduce to the rotation R_world_arm on each block.
    """
    p_world_arm, R_world_arm = _arm_base_in_world(robot, base_pose)
    frames = arm_frames(robot, q_arm)
    p_arm_tool, R_arm_tool = _tool_in_arm(robot, frames[-1])
    J_arm = _jacobian_from_frames(frames, p_arm_tool)
    J_A = jnp.concatenate([mm(R_world_arm, J_arm[:3]), mm(R_world_arm, J_arm[3:])], axis=0)
    p_world_tool = p_world_arm + mm(R_world_arm, p_arm_tool)
    H = transport_map(io_sfl_point(robot, base_pose), p_world_tool)
    J_m = jnp.concatenate([mm(H, io_sfl_jacobian(robot, base_pose)), J_A], axis=1)
    return WholeBody(p_world_tool, mm(R_world_arm, R_arm_tool), J_m, p_arm_tool, J_arm)


def jacobian(robot: Robot, base_pose: jax.Array, q_arm: jax.Array) -> jax.Array:
    """(6, 8) augmented Jacobian J_m = [H J_B, J_A] of the tool (see `whole_body`)."""
    return whole_body(robot, base_pose, q_arm).jacobian


def offset_point_jacobian(J: jax.Array, offset_world: jax.Array) -> jax.Array:
    """(3, n) linear-velocity Jacobian of the point p_tool + offset_world, from J_m.

    v = v_tool + omega x offset = v_tool - [offset]x omega.
    """
    return J[:3] - mm(skew(offset_world), J[3:])


def far_end_offset(robot: Robot, R_world_tool: jax.Array) -> jax.Array:
    """(3,) the plank's far end's offset from the tool, world frame."""
    return R_world_tool @ (robot.plank_length * robot.plank_axis_tool)


def far_end(robot: Robot, base_pose: jax.Array, q_arm: jax.Array) -> tuple[WholeBody, jax.Array]:
    """(whole-body kinematics, the plank's far end's offset from the tool, world frame)."""
    kin = whole_body(robot, base_pose, q_arm)
    return kin, far_end_offset(robot, kin.R_world_tool)


def point_speeds(robot: Robot, base_pose: jax.Array, q_arm: jax.Array, qdot: jax.Array):
    """(2,) m/s: the tool point's and the plank's far end's speeds under `qdot` (N_QDOT,),
    what a speed guard bounds beside the drives' own limits."""
    kin, offset = far_end(robot, base_pose, q_arm)
    v_tool = kin.jacobian[:3] @ qdot
    v_end = offset_point_jacobian(kin.jacobian, offset) @ qdot
    return jnp.stack([jnp.linalg.norm(v_tool), jnp.linalg.norm(v_end)])


def point_jacobian(
    robot: Robot, base_pose: jax.Array, q_arm: jax.Array, p_tool_point: jax.Array
) -> jax.Array:
    """(3, 8) linear-velocity Jacobian of a point fixed to the tool, e.g. on the plank.

    `p_tool_point` is the point in the tool frame: p = p_tool + R_world_tool p_tool_point.
    """
    kin = whole_body(robot, base_pose, q_arm)
    return offset_point_jacobian(kin.jacobian, mm(kin.R_world_tool, p_tool_point))


def arm_only(J: jax.Array) -> jax.Array:
    """J_lim: the Jacobian restricted to the arm (the two wheel columns set to zero)."""
    return J.at[..., :2].set(0.0)


def _cholesky(G: jax.Array) -> list[list[jax.Array]]:
    """Lower Cholesky factor of a small SPD matrix, unrolled into scalar operations.

    The matrices here are 6x6: unrolled, the factorisation is a few hundred scalar
    operations that XLA fuses, and under `vmap` each is one vector operation over the
    batch, where LAPACK would loop over tiny matrices one call at a time. Pivots are
    floored at the smallest normal number so that rounding cannot produce a NaN.
    """
    m = G.shape[0]
    tiny = jnp.finfo(G.dtype).tiny
    L = [[None] * m for _ in range(m)]
    for j in range(m):
        pivot = G[j, j] - sum((L[j][k] ** 2 for k in range(j)), jnp.zeros((), G.dtype))
        L[j][j] = jnp.sqrt(jnp.maximum(pivot, tiny))
        for i in range(j + 1, m):
            dot = sum((L[i][k] * L[j][k] for k in range(j)), jnp.zeros((), G.dtype))
            L[i][j] = (G[i, j] - dot) / L[j][j]
    return L


def _cholesky_solve(L: list[list[jax.Array]], B: jax.Array) -> jax.Array:
    """(L L^T)^{-1} B for B of shape (m,) or (m, k), by forward and back substitution."""
    m = len(L)
    y = []
    for i in range(m):
        y.append((B[i] - sum((L[i][k] * y[k] for k in range(i)), jnp.zeros_like(B[i]))) / L[i][i])
    x = [None] * m
    for i in reversed(range(m)):
        rest = sum((L[k][i] * x[k] for k in range(i + 1, m)), jnp.zeros_like(B[i]))
        x[i] = (y[i] - rest) / L[i][i]
    return jnp.stack(x)


def smallest_eigenvalue(G: jax.Array, shift: jax.Array, iterations: int = 4) -> jax.Array:
    """Upper bound of lambda_min of a small SPD matrix, tight after a few iterations.

    Shifted inverse iteration on G + shift I from the all-ones vector, then the
    Rayleigh quotient x'Gx / x'x, which is never below lambda_min. The error contracts
    by (lambda_1 + shift) / (lambda_2 + shift) per iteration: near a singularity of
    J_m (lambda_1 ~ 0, lambda_2 ~ 0.1, shift = threshold^2) by about 40 per iteration.
    """
    m = G.shape[0]
    L = _cholesky(G + shift * jnp.asarray(np.eye(m, dtype=G.dtype)))
    x = jnp.ones((m,), G.dtype)
    for _ in range(iterations):
        x = _cholesky_solve(L, x)
        x = x / jnp.sqrt(jnp.sum(x * x))
    return jnp.sum(x * mm(G, x))


def rotation_vector(R: jax.Array) -> jax.Array:
    """(3,) the axis-angle vector of a rotation matrix (angles below pi), smooth at 0."""
    w = 0.5 * jnp.stack([R[2, 1] - R[1, 2], R[0, 2] - R[2, 0], R[1, 0] - R[0, 1]])
    sin = jnp.sqrt(jnp.sum(w * w) + jnp.finfo(w.dtype).tiny)
    cos = 0.5 * (R[0, 0] + R[1, 1] + R[2, 2] - 1.0)
    angle = jnp.arctan2(sin, cos)
    return w * jnp.where(sin > 1e-6, angle / sin, 1.0 + angle * angle / 6)


def displacement(p_before, R_before, p_after, R_after) -> jax.Array:
    """(6,) the tool's displacement between two poses: the translation of the tool point
    and the rotation vector of R_after R_before^T (world frame)."""
    return jnp.concatenate([p_after - p_before, rotation_vector(R_after @ R_before.T)])


def damped_pinv(J: jax.Array, threshold: float | jax.Array = PINV_THRESHOLD) -> jax.Array:
    """(n, m) damped pseudo-inverse J^T (J J^T + lambda^2 I)^-1 of a wide (m, n) J.

    lambda^2 = max(0, threshold^2 - s), with s the Rayleigh-quotient estimate of
    sigma_min^2 (`smallest_eigenvalue`), which is never below the true sigma_min^2.
    Away from singularities (sigma_min >= threshold) lambda = 0 exactly and this is the
    exact Moore-Penrose pseudo-inverse; near them every singular value sigma of J gives
    sigma / (sigma^2 + lambda^2) <= 1 / threshold (up to the estimate's convergence,
    tested to 1e-9), so the output stays bounded.

    The damping factor is held constant for differentiation (stop_gradient): gradients
    are exact wherever lambda = 0, and drop only d(lambda)/dJ inside the damped region,
    where eigenvalue derivatives of a near-degenerate J J^T are ill-conditioned.
    """
    return _cholesky_solve(_damped_gram_factor(J, threshold), J).T


def damped_least_squares(
    J: jax.Array, target: jax.Array, threshold: float | jax.Array = PINV_THRESHOLD
) -> jax.Array:
    """(n,) `damped_pinv(J, threshold) @ target`, as J^T (J J^T + lambda^2 I)^-1 target.

    The same map with the system solved for the one right-hand side: the (m,) vector
    instead of the (m, n) J. Under `vmap` XLA fuses the product into a single kernel
    and recomputes its operands once for each output element, so solving for J (about
    1.3 us per environment at batch 512, a tenth of the closed loop's step) cost n
    times more than solving for `target`.
    """
    return mm(_cholesky_solve(_damped_gram_factor(J, threshold), target), J)


def _damped_gram_factor(J: jax.Array, threshold) -> list[list[jax.Array]]:
    """The Cholesky factor of J J^T + lambda^2 I (lambda as in `damped_pinv`)."""
    gram = mm(J, J.T)
    threshold_sq = jnp.asarray(threshold, gram.dtype) ** 2
    sigma_min_sq = smallest_eigenvalue(jax.lax.stop_gradient(gram), threshold_sq)
    damping = jax.lax.stop_gradient(jnp.maximum(threshold_sq - sigma_min_sq, 0.0))
    regularised = gram + damping * jnp.asarray(np.eye(gram.shape[0], dtype=gram.dtype))
    return _cholesky(regularised)


def unicycle_from_wheels(radius, separation, left, right):
    """(v m/s, w rad/s) of a differential drive from its wheel speeds (rad/s).

    Plain arithmetic on its arguments, so that the compiled step (jax arrays) and the
    loop's thread (host floats, where each jax scalar operation would cost a dispatch)
    share the one formula.
    """
    return radius * (right + left) / 2, radius * (right - left) / separation


def wheels_from_unicycle(radius, separation, v, omega):
    """(left, right) rad/s of a differential drive from (v m/s, w rad/s): the inverse."""
    return (v - omega * separation / 2) / radius, (v + omega * separation / 2) / radius


def unicycle_velocity(robot: Robot, wheel_speeds: jax.Array) -> tuple[jax.Array, jax.Array]:
    """Forward speed v (m/s) and yaw rate w (rad/s) of the base from (w_l, w_r) (rad/s)."""
    return unicycle_from_wheels(
        robot.wheel_radius, robot.wheel_separation, wheel_speeds[0], wheel_speeds[1]
    )


def integrate_base(
    robot: Robot, base_pose: jax.Array, wheel_speeds: jax.Array, dt: float | jax.Array
) -> jax.Array:
    """Exact unicycle integration of the base pose over dt at constant wheel speeds.

    With constant (v, w) the wheel-axis mid-point moves on an arc: the displacement is
    v dt sinc(w dt / 2) along the mean heading theta + w dt / 2. jnp.sinc is smooth at 0,
    so straight-line motion and its gradients need no special case.
    """
    v, w = unicycle_velocity(robot, wheel_speeds)
    dtheta = w * dt
    mean_heading = base_pose[2] + dtheta / 2
    chord = v * dt * jnp.sinc(dtheta / (2 * jnp.pi))
    return jnp.stack(
        [
            base_pose[0] + chord * jnp.cos(mean_heading),
            base_pose[1] + chord * jnp.sin(mean_heading),
            base_pose[2] + dtheta,
        ]
    )
