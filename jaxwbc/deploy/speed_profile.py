"""Speed limits of a run: the `collaborative` profile (the default of `jaxwbc run`) or `full`.

A profile bounds what a person next to the robot meets, not only the drives:
- each drive: the wheels at `base_speed` of rim speed, every joint at `joint_speed`
  (these also lower the QP's box, `MotionParams`, where the controller takes `Params`:
  the live controller, a tunable artifact; a baked artifact keeps its own box);
- the base's yaw rate (`yaw_rate`): wheels within their limit can still spin the base
  in place, and the plank's far end, ~3.5 m from the wheel axis, sweeps at 3.5 x that;
- the Cartesian speed of the tool point (`tool_speed`) and of the plank's far end
  (`end_speed`), J qdot at the reading's pose (the controller's own kinematics).

`Guard` holds every command sent: a command over any limit is scaled down as a whole
(every speed above is linear in the command, so the scaled one meets them all and
keeps its direction), and the step is counted and logged (`/jaxwbc/info` field
`speed_limited`), never clipped silently.

The collaborative numbers are ours, not a standard's: ISO/TS 15066 leaves the speeds to
the installation's risk assessment. 0.6 m/s at the base and 1.2 m/s at the tool and
the far end sit around the simulated operator's preferred walking speeds (0.4-0.8 m/s)
and below the MiR100's 1.5 m/s; 0.5 rad/s of yaw; 1.0 rad/s at every joint is about
half of the UR10e's base and shoulder limits (2.09 rad/s) and a third of the wrists'.
"""

from __future__ import annotations

import dataclasses
import functools

import jax
import numpy as np

from jaxwbc.control.kinematics import point_speeds, unicycle_from_wheels
from jaxwbc.control.robot import N_JOINTS, N_WHEELS
from jaxwbc.deploy.interface import RobotCommand
from jaxwbc.errors import ConfigError


@dataclasses.dataclass(frozen=True)
class SpeedProfile:
    """Limits of a profile; `None`: no limit of this profile (the Params' box remains)."""

    name: str
    base_speed: float | None  # m/s at the wheels' rim
    joint_speed: float | None  # rad/s at every joint
    yaw_rate: float | None  # rad/s of the base
    tool_speed: float | None  # m/s of the tool point
    end_speed: float | None  # m/s of the plank's far end

    def params(self, params, geometry):
        """`params` with the QP's speed box no looser than this profile."""
        changes = {}
        if self.base_speed is not None:
            wheel = self.base_speed / float(geometry.wheel_radius)
            changes["wheel_speed_max"] = np.minimum(
                np.asarray(params.get("wheel_speed_max")), wheel
            )
        if self.joint_speed is not None:
            changes["joint_speed_max"] = np.minimum(
                np.asarray(params.get("joint_speed_max")), self.joint_speed
            )
        return params.replace(**changes) if changes else params

    def limits(self, params, geometry) -> np.ndarray:
        """(N_WHEELS + N_JOINTS,) the largest |command| allowed per drive, rad/s."""
        limited = self.params(params, geometry)
        return np.concatenate([
            np.broadcast_to(np.asarray(limited.get("wheel_speed_max")), (N_WHEELS,)),
            np.broadcast_to(np.asarray(limited.get("joint_speed_max")), (N_JOINTS,)),
        ])  # fmt: skip


PROFILES = {
    "collaborative": SpeedProfile(
        "collaborative",
        base_speed=0.6,
        joint_speed=1.0,
        yaw_rate=0.5,
        tool_speed=1.2,
        end_speed=1.2,
    ),
    "full": SpeedProfile("full", None, None, None, None, None),
}


def get(name: str) -> SpeedProfile:
    if name not in PROFILES:
        raise ConfigError("--profile", name, f"must be one of {tuple(PROFILES)}")
    return PROFILES[name]


class Guard:
    """The last line before the drives (see the module docstring)."""

    def __init__(self, profile: SpeedProfile, params, geometry):
        self.profile, self.geometry = profile, geometry
        self.drive_limits = profile.limits(params, geometry)
        self._point_limits = (profile.tool_speed, profile.end_speed)
        self._cartesian = profile.tool_speed is not None or profile.end_speed is not None
        # host floats, once: float() of a jax scalar costs ~4 us on every cycle
        self._wheels = float(geometry.wheel_radius), float(geometry.wheel_separation)
        # the geometry compiled in: a call passes three small arrays, not the Robot pytree
        self._point_speeds = jax.jit(functools.partial(point_speeds, geometry))

    def ratio(self, command: RobotCommand, reading, speeds=None) -> float:
        """How far over its limits the command is (<= 1: within them). `speeds`: the
        command's (tool, far end) speeds at the reading's pose, where the controller's
        compiled step computed them with the command; else computed here."""
        u = command.vector()
        ratio = float((np.abs(u) / self.drive_limits).max())
        if self.profile.yaw_rate is not None:
            _, yaw = unicycle_from_wheels(*self._wheels, float(u[0]), float(u[1]))
            ratio = max(ratio, abs(yaw) / self.profile.yaw_rate)
        if self._cartesian and (reading is not None or speeds is not None):
            if speeds is None:
                speeds = self._point_speeds(reading.base_pose, reading.q_arm, u)
            for speed, limit in zip(np.asarray(speeds).tolist(), self._point_limits, strict=True):
                if limit is not None:
                    ratio = max(ratio, speed / limit)
        return ratio

    def __call__(self, command: RobotCommand, reading, speeds=None) -> tuple[RobotCommand, bool]:
        """The command scaled as a whole to meet every limit; True if it was scaled."""
        ratio = self.ratio(command, reading, speeds)
        if ratio <= 1.0 + 1e-9:
            return command, False
        return RobotCommand.from_vector(command.vector() / ratio), True
