"""The MiR base: wheel speeds to (v, omega) for the user's transport, and its pose.

A MiR100 takes a twist, not wheel speeds (its ROS 2 interface: `cmd_vel`), and reports
its pose at a lower rate than the control loop. `MirBase` turns each command's wheel
speeds into (v, omega) and hands them to `send_velocity(v, omega)`, a callable the user
binds to their transport (a ROS 2 `geometry_msgs/Twist` publisher on `cmd_vel`, say); the
transport calls `update_pose` whenever a pose arrives, and `pose()` holds the last one
with its time stamp, so the `stale-base` rule sees its age (set `base_max_age` in the
watchdog config to the pose's period plus its jitter, e.g. 0.15 s at 10 Hz).

Use a smooth pose (wheel odometry, or odometry fused with localisation), not the raw
map localisation, which jumps when it corrects. `send_velocity` runs in the loop's
thread at the control rate: make it a non-blocking hand-off (a ROS 2 publish is).

The controller's base frame is the wheel-axis mid-point (`Robot`); a pose source that
reports another point on the heading axis gives its offset as `axis_offset` (m, the
wheel axis ahead of the reported point; negative behind it).
"""

from __future__ import annotations

import threading
import time

import numpy as np

from jaxwbc.control import kinematics
from jaxwbc.control.robot import Robot


def twist_from_wheels(geometry: Robot, wheel_speeds) -> tuple[float, float]:
    """(v m/s, omega rad/s) of a differential drive from (left, right) rad/s, in host
    floats: it runs on the loop's thread every period."""
    left, right = (float(w) for w in wheel_speeds)
    return kinematics.unicycle_from_wheels(
        float(geometry.wheel_radius), float(geometry.wheel_separation), left, right
    )


def wheels_from_twist(geometry: Robot, v: float, omega: float) -> np.ndarray:
    """(left, right) rad/s of a differential drive from (v, omega)."""
    return np.array(
        kinematics.wheels_from_unicycle(
            float(geometry.wheel_radius), float(geometry.wheel_separation), v, omega
        )
    )


class MirBase:
    """The base's side of a hardware robot (see the module docstring)."""

    def __init__(self, send_velocity, geometry: Robot | None = None, axis_offset: float = 0.0):
        self.send_velocity = send_velocity
        self.geometry = geometry or Robot.mir100_ur10e()
        self.axis_offset = float(axis_offset)
        self._lock = threading.Lock()
        self._pose = np.full(3, np.nan)
        self._stamp = -np.inf
        self.command_stamp = float("nan")

    def update_pose(self, x: float, y: float, heading: float, stamp: float | None = None) -> None:
        """A pose from the transport (any thread); `stamp`: perf_counter s, default now."""
        c, s = np.cos(heading), np.sin(heading)
        pose = np.array([x + self.axis_offset * c, y + self.axis_offset * s, heading])
        with self._lock:
            self._pose, self._stamp = pose, time.perf_counter() if stamp is None else stamp

    def pose(self) -> tuple[np.ndarray, float]:
        """(the last pose (3,), its perf_counter stamp): -inf before the first."""
        with self._lock:
            return self._pose.copy(), self._stamp

    def send(self, wheel_speeds, stamp: float) -> None:
        self.send_velocity(*twist_from_wheels(self.geometry, wheel_speeds))
        self.command_stamp = stamp

    def stop(self) -> None:
        self.send_velocity(0.0, 0.0)
