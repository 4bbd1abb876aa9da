"""Self-check of the installed kinematics against independent references.

`jaxwbc check` runs it on a fresh install: the augmented Jacobian against central finite
differences of `tool_pose` along the integrated motion (base by exact unicycle
integration, arm by q + dt qdot), and forward kinematics and Jacobian columns against
MuJoCo's C implementation on the shipped model.
"""

from __future__ import annotations

import dataclasses

import jax
import jax.numpy as jnp
import numpy as np

from jaxwbc.control import kinematics as K
from jaxwbc.control.robot import Robot

# Float64 acceptance levels: what the tests demand too.
FINITE_DIFFERENCE_TOLERANCE = 1e-6  # relative, the difference step is 1e-5
MUJOCO_TOLERANCE = 1e-9  # absolute, m and dimensionless


def random_states(seed: int, n: int = 200):
    """Random base poses (n, 3), arm configurations (n, 6) and joint velocities (n, 8)."""
    rng = np.random.default_rng(seed)
    base = np.column_stack(
        [rng.uniform(-5, 5, n), rng.uniform(-5, 5, n), rng.uniform(-np.pi, np.pi, n)]
    )
    q_arm = rng.uniform(-np.pi, np.pi, (n, 6))
    qdot = np.column_stack([rng.uniform(-10, 10, (n, 2)), rng.uniform(-2, 2, (n, 6))])
    return jnp.asarray(base), jnp.asarray(q_arm), jnp.asarray(qdot)


def finite_difference_twist(robot, base_pose, q_arm, qdot, h=1e-5):
    """Tool twist (6,) from central differences of `tool_pose` along the integrated motion."""

    def moved(sign):
        base = K.integrate_base(robot, base_pose, qdot[:2], sign * h)
        return K.tool_pose(robot, base, q_arm + sign * h * qdot[2:])

    p_plus, R_plus = moved(1.0)
    p_minus, R_minus = moved(-1.0)
    linear = (p_plus - p_minus) / (2 * h)
    # R+ R-^T = exp(2h [w]x) to first order, so its skew part over 2h is w; the
    # sin(angle) ~ angle error is O((h |w|)^2), far below the tolerance.
    relative = R_plus @ R_minus.T
    skew_part = (relative - relative.T) / 2
    angular = jnp.stack([skew_part[2, 1], skew_part[0, 2], skew_part[1, 0]]) / (2 * h)
    return jnp.concatenate([linear, angular])


def jacobian_error(robot: Robot, base, q_arm, qdot) -> np.ndarray:
    """Per-sample relative error ||J qdot - finite differences|| / ||J qdot||."""

    def one(b, q, qd):
        return K.jacobian(robot, b, q) @ qd, finite_difference_twist(robot, b, q, qd)

    analytic, numeric = jax.jit(jax.vmap(one))(base, q_arm, qdot)
    return np.linalg.norm(analytic - numeric, axis=1) / np.linalg.norm(analytic, axis=1)


def mujoco_errors(robot: Robot, base, q_arm) -> dict[str, float]:
    """Largest differences to MuJoCo C (mj_kinematics, mj_jacSite) on the shipped model."""
    import mujoco

    from jaxwbc.sim import model as sim_model

    mj_model = sim_model.load_model()
    data = mujoco.MjData(mj_model)
    tool = mj_model.site("tool").id
    p, R = jax.vmap(lambda b, q: K.tool_pose(robot, b, q))(base, q_arm)
    J = jax.vmap(lambda b, q: K.jacobian(robot, b, q))(base, q_arm)
    position, rotation, arm_columns = 0.0, 0.0, 0.0
    for i, (b, q) in enumerate(zip(np.asarray(base), np.asarray(q_arm), strict=True)):
        data.qpos[:] = [*b, *q]
        mujoco.mj_kinematics(mj_model, data)
        mujoco.mj_comPos(mj_model, data)
        jacp, jacr = np.zeros((3, mj_model.nv)), np.zeros((3, mj_model.nv))
        mujoco.mj_jacSite(mj_model, data, jacp, jacr, tool)
        position = max(position, np.abs(data.site_xpos[tool] - p[i]).max())
        rotation = max(rotation, np.abs(data.site_xmat[tool].reshape(3, 3) - R[i]).max())
        arm_columns = max(arm_columns, np.abs(np.vstack([jacp, jacr])[:, 3:] - J[i][:, 2:]).max())
    return {"tool position": position, "tool rotation": rotation, "arm columns": arm_columns}


def run(n: int = 200, seed: int = 0) -> bool:
    """Print the figures and return whether every check passed (needs jax_enable_x64)."""
    if jnp.asarray(1.0).dtype != jnp.float64:
        raise RuntimeError("the kinematics self-check runs in float64: enable jax_enable_x64")
    robot = Robot.mir100_ur10e(jnp.float64)
    base, q_arm, qdot = random_states(seed, n)
    fd = jacobian_error(robot, base, q_arm, qdot).max()
    ok = fd <= FINITE_DIFFERENCE_TOLERANCE
    print(f"J_m vs finite differences, {n} configurations: max relative error {fd:.2e}")
    shifted = dataclasses.replace(robot, io_sfl_offset=jnp.asarray(-0.7))
    offset_effect = np.abs(
        np.asarray(
            jax.vmap(lambda b, q, qd: K.jacobian(robot, b, q) @ qd)(base, q_arm, qdot)
            - jax.vmap(lambda b, q, qd: K.jacobian(shifted, b, q) @ qd)(base, q_arm, qdot)
        )
    ).max()
    ok &= offset_effect <= 1e-12
    print(f"IO-SFL offset b = 0.3 m vs -0.7 m: max change of J_m qdot {offset_effect:.2e}")
    for name, error in mujoco_errors(robot, base, q_arm).items():
        ok &= error <= MUJOCO_TOLERANCE
        print(f"{name} vs MuJoCo, {n} configurations: max abs error {error:.2e}")
    print("kinematics self-check:", "passed" if ok else "FAILED")
    return bool(ok)
