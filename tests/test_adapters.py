"""The hardware adapters (`deploy/ur.py`, `deploy/mir.py`) through their maths: UR's
wrench to the controller's frame and the MiR's wheels and twist against MuJoCo's
kinematics of the shipped model, and the adapters without their extra installed."""

from __future__ import annotations

import math
import re
import sys

import mujoco
import numpy as np
import pytest

import jaxwbc
from jaxwbc.deploy import mir, ur


def test_ur_wrench_to_world_against_mujoco_frames(posed_model):
    robot = jaxwbc.Robot.mir100_ur10e()
    rng = np.random.default_rng(0)
    for _ in range(5):
        base_pose = np.array([*rng.uniform(-2, 2, 2), rng.uniform(-np.pi, np.pi)])
        q_arm = rng.uniform(-np.pi, np.pi, 6)
        model, data = posed_model(base_pose, q_arm)
        arm_base = data.xmat[model.body("arm_base").id].reshape(3, 3)
        p_tool = data.site_xpos[model.site("tool").id]
        R_flange = data.site_xmat[model.site("flange").id].reshape(3, 3)
        tcp = np.array([0.0, 0.05, 0.12])  # a TCP set elsewhere than the grasp point
        p_tcp = data.site_xpos[model.site("flange").id] + R_flange @ tcp
        force, torque = rng.normal(0, 20, 3), rng.normal(0, 5, 3)  # world, about the tool
        # what UR would report: arm-base frame, torque about its TCP
        reading = np.concatenate(
            [arm_base.T @ force, arm_base.T @ (torque + np.cross(p_tool - p_tcp, force))]
        )
        np.testing.assert_allclose(
            ur.wrench_to_world(robot, base_pose, q_arm, reading, tcp),
            np.concatenate([force, torque]), atol=1e-9,
        )  # fmt: skip


def test_mir_wheels_and_twist_against_mujoco_rigid_body_motion(posed_model):
    robot = jaxwbc.Robot.mir100_ur10e()
    rng = np.random.default_rng(1)
    half = float(robot.wheel_separation) / 2
    for _ in range(5):
        wheels = rng.uniform(-10, 10, 2)
        v, omega = mir.twist_from_wheels(robot, wheels)
        np.testing.assert_allclose(mir.wheels_from_twist(robot, v, omega), wheels, atol=1e-12)
        heading = rng.uniform(-np.pi, np.pi)
        model, data = posed_model([0.3, -0.2, heading], np.zeros(6))
        data.qvel[:3] = [v * np.cos(heading), v * np.sin(heading), omega]
        mujoco.mj_forward(model, data)
        twist = np.zeros(6)  # MuJoCo's own velocity of the base body: [angular, linear]
        mujoco.mj_objectVelocity(model, data, mujoco.mjtObj.mjOBJ_BODY, model.body("base").id,
                                 twist, 0)  # fmt: skip
        R = data.xmat[model.body("base").id].reshape(3, 3)
        for side, wheel in ((+1, wheels[0]), (-1, wheels[1])):  # left wheel at +y
            lever = R @ np.array([0.0, side * half, 0.0])
            contact = twist[3:] + np.cross(twist[:3], lever)
            speed = contact @ R[:, 0] / float(robot.wheel_radius)
            assert speed == pytest.approx(wheel, abs=1e-9)


def test_adapters_without_the_extra_say_how_to_install_it(monkeypatch):
    monkeypatch.setitem(sys.modules, "rtde_control", None)  # as if ur_rtde were missing
    with pytest.raises(jaxwbc.UserError, match=re.escape("pip install 'jaxwbc[robot]'")) as error:
        ur.UrArm("192.0.2.1")
    assert "\n" not in str(error.value)


def test_mir_base_holds_the_last_pose_with_its_age():
    sent = []
    base = mir.MirBase(lambda v, w: sent.append((v, w)), axis_offset=0.1)
    assert math.isinf(base.pose()[1])
    base.update_pose(1.0, 2.0, np.pi / 2, stamp=5.0)
    pose, stamp = base.pose()
    np.testing.assert_allclose(pose, [1.0, 2.1, np.pi / 2], atol=1e-12)
    assert stamp == 5.0
    base.send([2.0, 4.0], stamp=6.0)
    assert sent[-1] == pytest.approx((0.0625 * 3.0, 0.0625 * 2.0 / 0.4452))
    assert base.command_stamp == 6.0
