"""The UR10e through ur_rtde (`pip install 'jaxwbc[robot]'`), and its wrench in our frames.

`UrArm` reads the joints (`RTDEReceiveInterface.getActualQ`) and the wrench
(`getActualTCPForce`) and commands joint speeds (`RTDEControlInterface.speedJ`), with
`speedStop` as the drives' own stop. ur_rtde is imported when a `UrArm` is made, so the
rest of jaxwbc runs without it.

The wrench. UR reports the external wrench at the TCP, expressed in the arm's base
frame (the frame of its DH parameters: DH frame 0, which the controller's `Robot` also
uses), with the payload's weight removed when the payload is set in the robot's
installation. The controller wants the wrench the load puts on the robot at its tool
point, in the world frame: `wrench_to_world` rotates force and torque by the arm base's
world orientation (base heading + `yaw_base_arm`) and moves the torque from the TCP to
the tool point (tau_tool = tau_tcp + (p_tcp - p_tool) x F), which is zero when the UR's
TCP is set at the grasp point (recommended). Zeroing: with the plank held still in the
gripper and nobody touching it, `UrArm.zero_sensor()` (`zeroFtSensor`) makes the
reading the person's pull alone (the plank's weight then never enters the admittance);
do it at every start, before the person takes the far end.

Not run against a UR10e (there is none here): the frames are tested against MuJoCo's
kinematics of the shipped model, the sign convention (positive force along a push) is
UR's documented one and must be checked on the robot (README: hardware checklist).
"""

from __future__ import annotations

import time

import numpy as np

from jaxwbc.control.robot import Robot
from jaxwbc.errors import UserError

INSTALL_HINT = "the UR10e adapter needs ur_rtde: pip install 'jaxwbc[robot]'"


def import_rtde():
    """(rtde_control, rtde_receive), or a one-line error saying how to install them."""
    try:
        import rtde_control
        import rtde_receive
    except ImportError:
        raise UserError(INSTALL_HINT) from None
    return rtde_control, rtde_receive


def wrench_to_world(robot: Robot, base_pose, q_arm, ur_wrench, tcp_in_flange=None) -> np.ndarray:
    """(6,) the controller's wrench (world frame, about the tool point) from UR's reading.

    Args:
        ur_wrench: (6,) `getActualTCPForce`: N in the arm base frame, N m about the TCP.
        tcp_in_flange: (3,) m, the TCP set in the UR's installation, in the flange frame
            (None: the controller's tool point, `robot.p_flange_tool`).
    """
    from jaxwbc.control import kinematics

    # the arm base is the base frame turned by yaw_base_arm: a rotation about z by both
    R_world_arm = np.asarray(kinematics.rot_z(base_pose[2] + robot.yaw_base_arm))
    p_tool, R_world_tool = (np.asarray(a) for a in kinematics.tool_pose(robot, base_pose, q_arm))
    R_world_flange = R_world_tool @ np.asarray(robot.R_flange_tool).T
    tcp = np.asarray(robot.p_flange_tool) if tcp_in_flange is None else np.asarray(tcp_in_flange)
    p_tcp = p_tool + R_world_flange @ (tcp - np.asarray(robot.p_flange_tool))
    ur_wrench = np.asarray(ur_wrench, dtype=np.float64)
    force = R_world_arm @ ur_wrench[:3]
    torque = R_world_arm @ ur_wrench[3:] + np.cross(p_tcp - p_tool, force)
    return np.concatenate([force, torque])


class UrArm:
    """One UR10e over RTDE (see the module docstring).

    Args:
        host: the robot's address.
        rate: RTDE frequency, Hz (the control loop's).
        acceleration: rad/s^2 of `speedJ` (the leading axis's).
        stop_deceleration: rad/s^2 of `speedStop`.
    """

    def __init__(self, host: str, *, rate: float = 500.0, acceleration: float = 4.0,
                 stop_deceleration: float = 4.0):  # fmt: skip
        rtde_control, rtde_receive = import_rtde()
        self.receive = rtde_receive.RTDEReceiveInterface(host, rate)
        self.control = rtde_control.RTDEControlInterface(host, rate)
        self.period = 1.0 / rate
        self.acceleration = acceleration
        self.stop_deceleration = stop_deceleration
        self.command_stamp = float("nan")

    def read(self) -> tuple[np.ndarray, np.ndarray, float]:
        """(q (6,) rad, UR wrench (6,), perf_counter s of receipt)."""
        q = np.asarray(self.receive.getActualQ(), dtype=np.float64)
        wrench = np.asarray(self.receive.getActualTCPForce(), dtype=np.float64)
        return q, wrench, time.perf_counter()

    def send(self, joint_speeds, stamp: float) -> bool:
        """speedJ for two periods (the arm stops by itself if the next command is late)."""
        ok = bool(self.control.speedJ(list(map(float, joint_speeds)), self.acceleration,
                                      2 * self.period))  # fmt: skip
        if ok:
            self.command_stamp = stamp
        return ok

    def stop(self) -> None:
        self.control.speedStop(self.stop_deceleration)

    def zero_sensor(self) -> None:
        """Zero the F/T sensor (the plank held, nobody touching it)."""
        self.control.zeroFtSensor()

    def close(self) -> None:
        self.stop()
        self.control.stopScript()
        self.control.disconnect()
        self.receive.disconnect()
