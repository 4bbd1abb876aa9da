"""Speed limits of a run: the `collaborative` profile (the default of `jaxwbc run`) or `full`.

A profile lowers the QP's box on the wheel and joint speeds (`MotionParams`) where the
controller takes `Params` (the live controller, a tunable artifact), and `guard` holds
every command sent to it in any case (a baked artifact keeps its own box): a command
over the limit is scaled down as a whole, keeping its direction, and the step is
counted and logged (`/jaxwbc/info` field `speed_limited`), never clipped silently.

The collaborative numbers are ours, not a standard's: ISO/TS 15066 leaves the speeds to
the installation's risk assessment. 0.6 m/s at the base is inside the simulated
operator's preferred walking speeds (0.4-0.8 m/s) and below the MiR100's 1.5 m/s; 1.0
rad/s at every joint is about half of the UR10e's base and shoulder limits (2.09 rad/s)
and a third of the wrists' (3.14 rad/s).
"""

from __future__ import annotations

import dataclasses

import numpy as np

from jaxwbc.control.robot import N_JOINTS, N_WHEELS
from jaxwbc.deploy.interface import Command
from jaxwbc.errors import ConfigError


@dataclasses.dataclass(frozen=True)
class SpeedProfile:
    name: str
    base_speed: float | None  # m/s at the wheels' rim; None: the Params' own box
    joint_speed: float | None  # rad/s at every joint; None: the Params' own box

    def params(self, params, robot):
        """`params` with the QP's speed box no looser than this profile."""
        changes = {}
        if self.base_speed is not None:
            wheel = self.base_speed / float(robot.wheel_radius)
            changes["wheel_speed_max"] = np.minimum(
                np.asarray(params.get("wheel_speed_max")), wheel
            )
        if self.joint_speed is not None:
            changes["joint_speed_max"] = np.minimum(
                np.asarray(params.get("joint_speed_max")), self.joint_speed
            )
        return params.replace(**changes) if changes else params

    def limits(self, params, robot) -> np.ndarray:
        """(N_WHEELS + N_JOINTS,) the largest |command| allowed per drive, rad/s."""
        limited = self.params(params, robot)
        return np.concatenate([
            np.broadcast_to(np.asarray(limited.get("wheel_speed_max")), (N_WHEELS,)),
            np.broadcast_to(np.asarray(limited.get("joint_speed_max")), (N_JOINTS,)),
        ])  # fmt: skip


PROFILES = {
    "collaborative": SpeedProfile("collaborative", base_speed=0.6, joint_speed=1.0),
    "full": SpeedProfile("full", base_speed=None, joint_speed=None),
}


def get(name: str) -> SpeedProfile:
    if name not in PROFILES:
        raise ConfigError("--profile", name, f"must be one of {tuple(PROFILES)}")
    return PROFILES[name]


def guard(command: Command, limits: np.ndarray) -> tuple[Command, bool]:
    """The command scaled as a whole so that no drive exceeds its limit; True if scaled."""
    u = command.vector()
    ratio = float(np.max(np.abs(u) / limits))
    if ratio <= 1.0 + 1e-9:
        return command, False
    return Command.from_vector(u / ratio), True
