"""What the real-time loop needs of a robot, real or simulated.

Time stamps are `time.perf_counter()` seconds (CLOCK_MONOTONIC on Linux, shared by every
thread and process of the machine), taken when each sensor's sample was made where that
is known, else when it arrived: a watchdog compares them with the loop's own clock.
"""

from __future__ import annotations

import dataclasses
from typing import Protocol

import numpy as np

from jaxwbc.control.robot import N_JOINTS, N_WHEELS

SENSORS = ("wrench", "joints", "base")  # each with its own age bound (`<sensor>_max_age`)


class CommunicationError(RuntimeError):
    """The robot could not be read or commanded (a lost connection, a timeout)."""


@dataclasses.dataclass(frozen=True)
class Reading:
    """One reading of every sensor, each with its own time stamp.

    Attributes:
        wrench: (6,) N, N m: the wrench the load puts on the robot (the person's pull
            plus the load's inertia), force and torque about the tool point, world
            frame, the load's weight removed (a calibrated, zeroed sensor).
        base_pose: (3,) m, m, rad: the wheel-axis mid-point and heading, world frame.
        q_arm: (N_JOINTS,) rad.
        stamps: {"wrench" | "base" | "joints": perf_counter s of that sample}.
        command_stamp: perf_counter s of the last command the robot has applied (the
            send time the robot acknowledged); nan before the first.
        obstacles: (k, 3) m, obstacle_velocities: (k, 3) m/s, obstacle_mask: (k,) bool:
            what the robot's perception reports (fixed slots).
    """

    wrench: np.ndarray
    base_pose: np.ndarray
    q_arm: np.ndarray
    stamps: dict
    command_stamp: float
    obstacles: np.ndarray
    obstacle_velocities: np.ndarray
    obstacle_mask: np.ndarray

    def finite(self) -> bool:
        """True when every sensor value is a finite number."""
        return bool(
            np.isfinite(self.wrench).all()
            and np.isfinite(self.base_pose).all()
            and np.isfinite(self.q_arm).all()
            and np.isfinite(self.obstacles).all()
            and np.isfinite(self.obstacle_velocities).all()
        )


@dataclasses.dataclass(frozen=True)
class RobotCommand:
    """Velocity set-points for the drives: (N_WHEELS,) and (N_JOINTS,) rad/s."""

    wheel_speeds: np.ndarray
    joint_speeds: np.ndarray

    @classmethod
    def zero(cls) -> RobotCommand:
        return cls(np.zeros(N_WHEELS), np.zeros(N_JOINTS))

    def vector(self) -> np.ndarray:
        return np.concatenate([self.wheel_speeds, self.joint_speeds])

    @classmethod
    def from_vector(cls, vector) -> RobotCommand:
        vector = np.asarray(vector, dtype=np.float64)
        return cls(vector[:N_WHEELS].copy(), vector[N_WHEELS:].copy())


class RobotInterface(Protocol):
    """A robot the loop can run: the simulated one, or the hardware adapters joined.

    `read` and `send` are called once per control period from the loop's thread and must
    not block for long: a robot that cannot answer raises `CommunicationError` (the
    loop's `comm-loss` rule counts how long that lasts).
    """

    def start(self) -> None:
        """Connect and begin streaming; returns once a first reading is available."""

    def read(self) -> Reading:
        """The newest reading of every sensor."""

    def send(self, command: RobotCommand, stamp: float) -> None:
        """Hand one velocity command to the drives (`stamp`: the loop's send time)."""

    def stop(self) -> None:
        """The drives' own controlled stop (after the loop's ramp, or when it cannot send)."""

    def close(self) -> None:
        """Release the connection (the drives are stopped first)."""

    def events(self) -> list[tuple[float, str]]:
        """(perf_counter s, text) of what the robot reports since the last call (the
        simulated robot: the faults it injected), for the log; [] if nothing."""
