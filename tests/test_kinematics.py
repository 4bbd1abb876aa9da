"""Whole-body kinematics against finite differences through the integrators, against
MuJoCo's own kinematics on the shipped model, and under jit / vmap / float32."""

from __future__ import annotations

import dataclasses

import jax
import jax.numpy as jnp
import mujoco
import numpy as np
import pytest
from defaults import ROBOT

from jaxwbc import ConfigError
from jaxwbc.control import kinematics as K
from jaxwbc.control.robot import Robot
from jaxwbc.selfcheck import finite_difference_twist, random_states
from jaxwbc.sim import model as sim_model

N_CONFIGS = 200


@jax.jit
def _twists(base, q_arm, qdot):
    analytic = jax.vmap(lambda b, q, qd: K.jacobian(ROBOT, b, q) @ qd)(base, q_arm, qdot)
    numeric = jax.vmap(lambda b, q, qd: finite_difference_twist(ROBOT, b, q, qd))(base, q_arm, qdot)
    return analytic, numeric


def test_jacobian_matches_finite_differences_through_integrators():
    base, q_arm, qdot = random_states(0)
    analytic, numeric = _twists(base, q_arm, qdot)
    error = np.linalg.norm(analytic - numeric, axis=1) / np.linalg.norm(analytic, axis=1)
    assert error.max() <= 1e-6, error.max()


def test_io_sfl_offset_does_not_change_the_tool_twist():
    base, q_arm, qdot = random_states(1)
    offsets = jnp.asarray(np.random.default_rng(1).uniform(-1.0, 1.0, N_CONFIGS))

    def twist(b, base_pose, q, qd):
        robot = dataclasses.replace(ROBOT, io_sfl_offset=b)
        return K.jacobian(robot, base_pose, q) @ qd

    reference = jax.vmap(lambda *args: twist(ROBOT.io_sfl_offset, *args))(base, q_arm, qdot)
    shifted = jax.vmap(twist)(offsets, base, q_arm, qdot)
    np.testing.assert_allclose(shifted, reference, rtol=0, atol=1e-12)
    # ...while J_B itself moves with b: the offset cancels only through the world-frame H.
    shifted_robot = dataclasses.replace(ROBOT, io_sfl_offset=offsets[0])
    J_B_ref = K.io_sfl_jacobian(ROBOT, base[0])
    J_B_shift = K.io_sfl_jacobian(shifted_robot, base[0])
    assert np.abs(np.asarray(J_B_ref - J_B_shift)).max() > 1e-3


def test_point_jacobian_matches_finite_differences():
    base, q_arm, qdot = random_states(2, n=50)
    point = jnp.asarray([0.05, -0.02, 1.7])  # on the plank, 1.7 m from the grasp

    def position(b, q):
        p, R = K.tool_pose(ROBOT, b, q)
        return p + R @ point

    def check(b, q, qd, h=1e-5):
        numeric = (
            position(K.integrate_base(ROBOT, b, qd[:2], h), q + h * qd[2:])
            - position(K.integrate_base(ROBOT, b, qd[:2], -h), q - h * qd[2:])
        ) / (2 * h)
        return K.point_jacobian(ROBOT, b, q, point) @ qd, numeric

    analytic, numeric = jax.jit(jax.vmap(check))(base, q_arm, qdot)
    error = np.linalg.norm(analytic - numeric, axis=1) / np.linalg.norm(analytic, axis=1)
    assert error.max() <= 1e-6, error.max()


def test_arm_only_zeroes_exactly_the_wheel_columns():
    base, q_arm, _ = random_states(3, n=1)
    J = K.jacobian(ROBOT, base[0], q_arm[0])
    J_lim = K.arm_only(J)
    assert np.all(np.asarray(J_lim[:, :2]) == 0.0)
    np.testing.assert_array_equal(J_lim[:, 2:], J[:, 2:])


# --- MuJoCo's own kinematics on the shipped model ------------------------------------


def test_shipped_model_is_generated_from_the_robot():
    with open(sim_model.asset_path()) as f:
        shipped = f.read()
    assert shipped == sim_model.mjcf(ROBOT)


@pytest.fixture(scope="module")
def mujoco_reference():
    """Flange pose in the arm base frame, tool pose and site Jacobians from MuJoCo C."""
    model = sim_model.load_model()
    data = mujoco.MjData(model)
    base, q_arm, _ = random_states(4)
    flange_poses, tool_positions, tool_rotations, jacobians = [], [], [], []
    for b, q in zip(np.asarray(base), np.asarray(q_arm), strict=True):
        data.qpos[:] = [*b, *q]
        mujoco.mj_kinematics(model, data)
        mujoco.mj_comPos(model, data)
        R0 = data.body("arm_base").xmat.reshape(3, 3)
        p0 = data.body("arm_base").xpos
        flange = np.eye(4)
        flange[:3, :3] = R0.T @ data.site("flange").xmat.reshape(3, 3)
        flange[:3, 3] = R0.T @ (data.site("flange").xpos - p0)
        flange_poses.append(flange)
        tool_positions.append(data.site("tool").xpos.copy())
        tool_rotations.append(data.site("tool").xmat.reshape(3, 3).copy())
        jacp, jacr = np.zeros((3, model.nv)), np.zeros((3, model.nv))
        mujoco.mj_jacSite(model, data, jacp, jacr, model.site("tool").id)
        jacobians.append(np.vstack([jacp, jacr]))
    return (
        base,
        q_arm,
        tuple(map(np.array, (flange_poses, tool_positions, tool_rotations, jacobians))),
    )


def test_arm_fk_matches_mujoco(mujoco_reference):
    _, q_arm, (flange_poses, _, _, _) = mujoco_reference
    fk = jax.vmap(lambda q: K.arm_fk(ROBOT, q))(q_arm)
    assert np.abs(np.asarray(fk) - flange_poses).max() <= 1e-9


def test_tool_pose_matches_mujoco(mujoco_reference):
    base, q_arm, (_, positions, rotations, _) = mujoco_reference
    p, R = jax.vmap(lambda b, q: K.tool_pose(ROBOT, b, q))(base, q_arm)
    assert np.abs(np.asarray(p) - positions).max() <= 1e-9
    assert np.abs(np.asarray(R) - rotations).max() <= 1e-9


def test_jacobian_matches_mujoco_site_jacobian(mujoco_reference):
    base, q_arm, (_, _, _, mj_jacobians) = mujoco_reference
    J = np.asarray(jax.vmap(lambda b, q: K.jacobian(ROBOT, b, q))(base, q_arm))
    # Arm columns: MuJoCo's dofs 3..8 are the six arm joints.
    assert np.abs(J[:, :, 2:] - mj_jacobians[:, :, 3:]).max() <= 1e-9
    # Base columns: MuJoCo's planar dofs (x, y, yaw) composed with the wheel map.
    r, L = float(ROBOT.wheel_radius), float(ROBOT.wheel_separation)
    theta = np.asarray(base[:, 2])
    dpose_dwheels = np.stack(
        [
            np.stack([r * np.cos(theta) / 2, r * np.cos(theta) / 2], axis=-1),
            np.stack([r * np.sin(theta) / 2, r * np.sin(theta) / 2], axis=-1),
            np.stack([-r / L + 0 * theta, r / L + 0 * theta], axis=-1),
        ],
        axis=1,
    )
    base_columns = mj_jacobians[:, :, :3] @ dpose_dwheels
    assert np.abs(J[:, :, :2] - base_columns).max() <= 1e-9


# --- pseudo-inverse --------------------------------------------------------------------


def test_damped_pinv_is_exact_away_from_singularities():
    base, q_arm, _ = random_states(5)
    J = jax.vmap(lambda b, q: K.jacobian(ROBOT, b, q))(base, q_arm)
    sigma_min = np.linalg.svd(np.asarray(J), compute_uv=False)[:, -1]
    regular = sigma_min >= K.PINV_THRESHOLD
    assert regular.sum() >= 100  # most random configurations are regular
    pinv = np.asarray(jax.vmap(K.damped_pinv)(J))
    x = np.random.default_rng(5).normal(size=(N_CONFIGS, 6))
    reproduced = np.einsum("bij,bjk,bk->bi", np.asarray(J), pinv, x)
    np.testing.assert_allclose(reproduced[regular], x[regular], atol=1e-9)
    np.testing.assert_allclose(pinv[regular], np.linalg.pinv(np.asarray(J)[regular]), atol=1e-9)


def test_damped_pinv_is_bounded_near_singularities():
    rng = np.random.default_rng(6)
    bound = 1.0 / K.PINV_THRESHOLD
    # The stretched arm (q = 0) is singular; so are synthetic J with tiny singular values.
    J_stretched = K.jacobian(ROBOT, jnp.zeros(3), jnp.zeros(6))
    matrices = [np.asarray(J_stretched)]
    for smallest in [0.0, 1e-12, 1e-6, 1e-3, 0.02, 0.049, 0.051, 0.2]:
        U, _ = np.linalg.qr(rng.normal(size=(6, 6)))
        V, _ = np.linalg.qr(rng.normal(size=(8, 8)))
        sigma = np.array([2.0, 1.5, 1.0, 0.5, 0.3, smallest])
        matrices.append(U @ np.diag(sigma) @ V[:6])
    pinv = np.asarray(jax.vmap(K.damped_pinv)(jnp.asarray(np.array(matrices))))
    assert np.all(np.isfinite(pinv))
    norms = np.linalg.norm(pinv, ord=2, axis=(1, 2))
    assert norms.max() <= bound * (1 + 1e-9), norms


def test_damped_least_squares_applies_the_damped_pinv():
    """J^T (J J^T + lambda^2 I)^-1 v solved for v equals the pseudo-inverse applied to v:
    the Moore-Penrose solution (numpy's SVD) where J is regular, and damped_pinv(J) v
    (bounded, tested above) near and at singularities, where lambda > 0."""
    rng = np.random.default_rng(8)
    base, q_arm, _ = random_states(9)
    J = np.asarray(jax.vmap(lambda b, q: K.jacobian(ROBOT, b, q))(base, q_arm))
    regular = np.linalg.svd(J, compute_uv=False)[:, -1] >= K.PINV_THRESHOLD
    singular = [np.asarray(K.jacobian(ROBOT, jnp.zeros(3), jnp.zeros(6)))]
    for smallest in [0.0, 1e-6, 0.02]:
        U, _ = np.linalg.qr(rng.normal(size=(6, 6)))
        V, _ = np.linalg.qr(rng.normal(size=(8, 8)))
        singular.append(U @ np.diag([2.0, 1.5, 1.0, 0.5, 0.3, smallest]) @ V[:6])
    J = np.concatenate([J, np.array(singular)])
    v = rng.normal(size=(J.shape[0], 6))
    solved = np.asarray(jax.vmap(K.damped_least_squares)(jnp.asarray(J), jnp.asarray(v)))
    applied = np.einsum("bij,bj->bi", np.asarray(jax.vmap(K.damped_pinv)(jnp.asarray(J))), v)
    np.testing.assert_allclose(solved, applied, rtol=0, atol=1e-11)
    moore_penrose = np.einsum(
        "bij,bj->bi", np.linalg.pinv(J[: regular.size][regular]), v[: regular.size][regular]
    )
    np.testing.assert_allclose(solved[: regular.size][regular], moore_penrose, rtol=0, atol=1e-9)
    assert (
        np.abs(solved[regular.size :]).max()
        <= np.abs(v[regular.size :]).sum(axis=1).max() / K.PINV_THRESHOLD
    )


# --- base integration ------------------------------------------------------------------


def test_integrate_base_matches_fine_rk4_and_is_smooth_when_straight():
    rng = np.random.default_rng(7)
    for _ in range(20):
        pose = rng.uniform(-1, 1, 3)
        wheels = rng.uniform(-10, 10, 2)
        dt = 0.7
        v, w = (float(x) for x in K.unicycle_velocity(ROBOT, jnp.asarray(wheels)))
        state, steps = pose.copy(), 2000

        def f(s, v=v, w=w):
            return np.array([v * np.cos(s[2]), v * np.sin(s[2]), w])

        h = dt / steps
        for _ in range(steps):
            k1 = f(state)
            k2 = f(state + h / 2 * k1)
            k3 = f(state + h / 2 * k2)
            k4 = f(state + h * k3)
            state = state + h / 6 * (k1 + 2 * k2 + 2 * k3 + k4)
        exact = K.integrate_base(ROBOT, jnp.asarray(pose), jnp.asarray(wheels), dt)
        np.testing.assert_allclose(exact, state, atol=1e-10)
    # Equal wheel speeds: a straight line, with finite gradients through sinc at w = 0.
    straight = K.integrate_base(ROBOT, jnp.zeros(3), jnp.array([4.0, 4.0]), 0.5)
    np.testing.assert_allclose(straight, [4.0 * 0.0625 * 0.5, 0.0, 0.0], atol=1e-15)
    grad = jax.jacobian(K.integrate_base, argnums=2)(
        ROBOT, jnp.zeros(3), jnp.array([4.0, 4.0]), 0.5
    )
    assert np.all(np.isfinite(np.asarray(grad)))


# --- transformations and dtypes ------------------------------------------------------


def test_jit_vmap_and_plain_calls_agree_and_do_not_recompile():
    base, q_arm, _ = random_states(8, n=4)
    compiled = jax.jit(K.jacobian)
    plain = np.stack(
        [np.asarray(K.jacobian(ROBOT, b, q)) for b, q in zip(base, q_arm, strict=True)]
    )
    jitted = np.stack([np.asarray(compiled(ROBOT, b, q)) for b, q in zip(base, q_arm, strict=True)])
    batched = np.asarray(jax.vmap(K.jacobian, in_axes=(None, 0, 0))(ROBOT, base, q_arm))
    np.testing.assert_allclose(jitted, plain, atol=1e-13)
    np.testing.assert_allclose(batched, plain, atol=1e-13)
    assert compiled._cache_size() == 1


def test_float32_keeps_its_dtype_and_is_close_to_float64():
    base, q_arm, _ = random_states(9, n=20)
    robot32 = Robot.mir100_ur10e(jnp.float32)
    J32 = jax.vmap(K.jacobian, in_axes=(None, 0, 0))(
        robot32, base.astype(jnp.float32), q_arm.astype(jnp.float32)
    )
    J64 = jax.vmap(K.jacobian, in_axes=(None, 0, 0))(ROBOT, base, q_arm)
    assert J32.dtype == jnp.float32
    np.testing.assert_allclose(J32, J64, atol=2e-5)
    pinv32 = jax.vmap(K.damped_pinv)(J32)
    assert pinv32.dtype == jnp.float32 and np.all(np.isfinite(np.asarray(pinv32)))


@pytest.mark.parametrize(
    ("field", "value"),
    [
        ("wheel_radius", -0.1),
        ("wheel_separation", 0.0),
        ("io_sfl_offset", 0.0),
        ("plank_length", -2.5),
        ("plank_axis_tool", [0.0, 0.0, 2.0]),
        ("dh_d", [0.1, 0.2]),
        ("R_flange_tool", np.diag([1.0, 1.0, -1.0])),
        ("q_home", [np.nan] * 6),
    ],
)
def test_bad_robot_geometry_names_the_field(field, value):
    robot = dataclasses.replace(ROBOT, **{field: jnp.asarray(value)})
    with pytest.raises(ConfigError, match=f"Robot.{field}"):
        robot.validate()
