"""The real robot: a `UrArm` and a `MirBase` joined into one `RobotInterface`.

Wiring (a sketch; the transport is the user's, e.g. rclpy):

    from jaxwbc.deploy.hardware import HardwareRobot
    from jaxwbc.deploy.mir import MirBase
    from jaxwbc.deploy.ur import UrArm

    def make_robot():                     # jaxwbc run --robot mymodule:make_robot
        base = MirBase(send_velocity=publish_cmd_vel)
        subscribe_pose(lambda x, y, heading: base.update_pose(x, y, heading))
        return HardwareRobot(UrArm("192.168.12.20"), base)
"""

from __future__ import annotations

import math
import time

import numpy as np

from jaxwbc.control.robot import Robot
from jaxwbc.deploy.interface import CommunicationError, Reading, RobotCommand
from jaxwbc.deploy.mir import MirBase
from jaxwbc.deploy.ur import UrArm, wrench_to_world


class HardwareRobot:
    """The UR10e on the MiR100 (see the module docstring); obstacles are fixed points."""

    def __init__(self, arm: UrArm, base: MirBase, geometry: Robot | None = None,
                 obstacles=None, max_obstacles: int = 4, tcp_in_flange=None):  # fmt: skip
        self.arm, self.base = arm, base
        self.geometry = geometry or Robot.mir100_ur10e()
        points = np.zeros((0, 3)) if obstacles is None else np.asarray(obstacles, np.float64)
        self.obstacles = np.zeros((max_obstacles, 3))
        self.obstacles[: len(points)] = points
        self.obstacle_mask = np.arange(max_obstacles) < len(points)
        self.tcp_in_flange = tcp_in_flange

    def start(self) -> None:
        q, ur_wrench, _ = self.arm.read()
        wrench_to_world(self.geometry, np.zeros(3), q, ur_wrench, self.tcp_in_flange)  # compile
        deadline = time.perf_counter() + 5.0
        while not np.isfinite(self.base.pose()[1]):
            if time.perf_counter() > deadline:
                raise CommunicationError("no base pose within 5 s: is the pose transport bound?")
            time.sleep(0.01)

    def read(self) -> Reading:
        try:
            q, ur_wrench, arm_stamp = self.arm.read()
        except RuntimeError as error:  # ur_rtde raises RuntimeError on a lost connection
            raise CommunicationError(f"UR10e: {error}") from error
        pose, pose_stamp = self.base.pose()
        wrench = wrench_to_world(self.geometry, pose, q, ur_wrench, self.tcp_in_flange)
        # both drives must have applied a command for it to count (nan: not yet)
        stamps = (self.arm.command_stamp, self.base.command_stamp)
        acknowledged = float("nan") if any(map(math.isnan, stamps)) else min(stamps)
        return Reading(
            wrench=wrench, base_pose=pose, q_arm=q,
            stamps={"wrench": arm_stamp, "joints": arm_stamp, "base": pose_stamp},
            command_stamp=acknowledged, obstacles=self.obstacles,
            obstacle_velocities=np.zeros_like(self.obstacles), obstacle_mask=self.obstacle_mask,
        )  # fmt: skip

    def send(self, command: RobotCommand, stamp: float) -> None:
        try:
            self.base.send(command.wheel_speeds, stamp)
            if not self.arm.send(command.joint_speeds, stamp):
                raise CommunicationError("UR10e: speedJ was refused")
        except RuntimeError as error:
            raise CommunicationError(f"send: {error}") from error

    def stop(self) -> None:
        self._each("stop", (self.base.stop, self.arm.stop))

    def close(self) -> None:
        self._each("close", (self.base.stop, self.arm.close))

    def events(self) -> list[tuple[float, str]]:
        return []  # the drives' own faults reach the loop as failed reads and sends

    @staticmethod
    def _each(what: str, actions) -> None:
        """Attempt every action, whatever the others do; one CommunicationError for all."""
        errors = []
        for action in actions:
            try:
                action()
            except Exception as error:  # ur_rtde raises RuntimeError, a transport anything
                errors.append(f"{type(error).__name__}: {error}")
        if errors:
            raise CommunicationError(f"{what}: " + "; ".join(errors))
