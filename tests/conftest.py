"""Strict test configuration: CPU flags before jax starts, x64 on, rank promotion raises."""

from jaxwbc import runtime

runtime.configure()

import jax  # noqa: E402
import pytest  # noqa: E402

jax.config.update("jax_enable_x64", True)
jax.config.update("jax_numpy_rank_promotion", "raise")


@pytest.fixture
def posed_model():
    """`pose(base_pose, q_arm) -> (model, data)`: the shipped MuJoCo model at that pose with
    its forward kinematics run, MuJoCo's frames and velocities being the reference."""
    import mujoco

    from jaxwbc.sim import model as model_lib

    def pose(base_pose, q_arm):
        model = model_lib.load_model()
        data = mujoco.MjData(model)
        data.qpos[:3], data.qpos[3:9] = base_pose, q_arm
        mujoco.mj_forward(model, data)
        return model, data

    return pose
