"""One cycle of `jaxwbc run` as the log keeps it: a `CycleRecord`, its four messages, and
the ring row that stands for them.

The loop's thread writes a cycle as one row of float64 (`CycleFormat.fill`: a few slice
copies of the reading, the commands and the step's output vector), and the log's writer
process rebuilds the four messages from it (`CycleFormat.messages`): the same messages,
number for number, that `cycle_messages` builds from the record directly (a test holds
them equal). Building and flattening the messages on the loop's thread cost ~100 us a
cycle; the row takes a tenth of that. A cycle whose reading or info does not have the
shapes the format was made for (a robot whose obstacle count changes, a backend of one's
own) is written message by message instead: slower, the same log.

    /jaxwbc/observation  the reading as the controller saw it, with each sensor's age
    /jaxwbc/command      what was sent
    /jaxwbc/info         the mode, what ran, the controller's command and the step's info
    /jaxwbc/timing       when the cycle woke, read, controlled and sent
"""

from __future__ import annotations

import dataclasses

import numpy as np

from jaxwbc.control.robot import N_JOINTS, N_WHEELS
from jaxwbc.deploy.interface import Reading, RobotCommand
from jaxwbc.deploy.watchdog import LATCHED, RAMPING, RUNNING
from jaxwbc.export.packing import unpack

MODES = (RUNNING, RAMPING, LATCHED)
_ARRAYS = ("wrench", "base_pose", "q_arm", "obstacles", "obstacle_velocities", "obstacle_mask")
# the row's scalars, in order
_SCALARS = ("step", "due", "wake", "read", "controlled", "sent", "missed", "ran", "reset",
            "limited", "mode", "has_reading", "has_controller_command", "has_info")  # fmt: skip


@dataclasses.dataclass(slots=True)
class CycleRecord:
    """What one cycle read, ran and sent, and when (perf_counter s)."""

    step: int
    due: float
    reading: Reading | None  # None where the read failed
    command: RobotCommand  # as sent
    controller_command: RobotCommand | None  # the controller's (or the held) command, if any
    info: object  # the step's `StepInfo` (or a dict of arrays) where the controller ran, else None
    ran: bool
    reset: bool
    limited: bool  # scaled by the speed guard
    mode: str  # the supervisor's, after the cycle
    wake: float
    read: float
    controlled: float
    sent: float
    missed: bool


@dataclasses.dataclass(frozen=True)
class Clock:
    """The run's clocks: its start on perf_counter (s) and on the wall (ns), its period."""

    t0: float
    wall0: int
    period: float

    def time_ns(self, stamp: float) -> int:
        return self.wall0 + round((stamp - self.t0) * 1e9)


def cycle_messages(r: CycleRecord, clock: Clock) -> list[tuple[str, int, dict]]:
    """(topic, log time ns, message) of the cycle's messages, built from the record."""
    t = clock.time_ns(r.due)
    messages = []
    reading = r.reading
    if reading is not None:
        messages.append(("/jaxwbc/observation", t, {
            "step": r.step, "time": r.read - clock.t0, "dt": clock.period, "reset": r.reset,
            "wrench": reading.wrench, "base_pose": reading.base_pose, "q_arm": reading.q_arm,
            "obstacles": reading.obstacles, "obstacle_velocities": reading.obstacle_velocities,
            "obstacle_mask": reading.obstacle_mask,
            "ages": {s: r.read - v for s, v in reading.stamps.items()}
            | {"command": r.read - reading.command_stamp},
        }))  # fmt: skip
    messages.append(("/jaxwbc/command", t, {
        "step": r.step, "wheel_speeds": r.command.wheel_speeds,
        "joint_speeds": r.command.joint_speeds,
    }))  # fmt: skip
    message = {"step": r.step, "mode": r.mode, "ran": r.ran, "reset": r.reset,
               "speed_limited": r.limited}  # fmt: skip
    if r.controller_command is not None:
        message["controller_command"] = {
            "wheel_speeds": r.controller_command.wheel_speeds,
            "joint_speeds": r.controller_command.joint_speeds,
        }
        if r.info is not None:
            message |= {name: np.asarray(value) for name, value in r.info.items()}
    messages.append(("/jaxwbc/info", t, message))
    messages.append(("/jaxwbc/timing", t, {
        "step": r.step, "lateness": r.wake - r.due, "read": r.read - r.wake,
        "control": r.controlled - r.read, "send": r.sent - r.controlled,
        "work": r.sent - r.wake, "missed": r.missed,
    }))  # fmt: skip
    return messages


class CycleFormat:
    """Where a cycle's numbers lie in a row, for readings shaped like `reading` and
    infos laid out as `info_fields` (a `StepInfo`'s, of `info_size` values; None: the
    backend gives none). Picklable: the log's writer process gets a copy."""

    def __init__(self, reading: Reading, info_fields: list | None, info_size: int,
                 clock: Clock):  # fmt: skip
        self.clock = clock
        self.info_fields = info_fields
        self.sensors = tuple(reading.stamps)
        self.shapes = tuple(np.shape(getattr(reading, name)) for name in _ARRAYS)
        self.dtypes = tuple(np.asarray(getattr(reading, name)).dtype for name in _ARRAYS)
        spans, at = {}, len(_SCALARS)
        for name, shape in zip(_ARRAYS, self.shapes, strict=True):
            spans[name] = slice(at, at + int(np.prod(shape)))
            at = spans[name].stop
        drives = N_WHEELS + N_JOINTS
        for name, size in (("stamps", len(self.sensors) + 1), ("command", drives),
                           ("controller_command", drives), ("info", info_size)):  # fmt: skip
            spans[name] = slice(at, at + size)
            at += size
        self.spans = spans
        self.size = at
        self._reading_spans = tuple(spans[name] for name in _ARRAYS)
        self._stamps = spans["stamps"].start

    def fill(self, row: np.ndarray, r: CycleRecord) -> bool:
        """Write `r` into `row` (`self.size` values); False where `r` does not fit this
        format (then `row` is left unpublished, for `cycle_messages`)."""
        info = r.info
        if info is not None and getattr(info, "fields", None) is not self.info_fields:
            return False
        row[:14] = (r.step, r.due, r.wake, r.read, r.controlled, r.sent, r.missed, r.ran,
                    r.reset, r.limited, MODES.index(r.mode), r.reading is not None,
                    r.controller_command is not None, info is not None)  # fmt: skip
        reading = r.reading
        if reading is not None:
            stamps = reading.stamps
            if len(stamps) != len(self.sensors):
                return False
            wrench, pose, joints, obstacles, velocities, mask = self._reading_spans
            try:  # a reading of other sizes does not fit (a float32 one does, exactly)
                row[wrench] = reading.wrench
                row[pose] = reading.base_pose
                row[joints] = reading.q_arm
                row[obstacles] = reading.obstacles.reshape(-1)
                row[velocities] = reading.obstacle_velocities.reshape(-1)
                row[mask] = reading.obstacle_mask
            except ValueError:
                return False
            at = self._stamps
            for k, sensor in enumerate(self.sensors):
                row[at + k] = stamps[sensor]
            row[at + len(self.sensors)] = reading.command_stamp
        spans = self.spans
        for command, name in ((r.command, "command"),
                              (r.controller_command, "controller_command")):  # fmt: skip
            if command is not None:
                at = spans[name].start
                row[at : at + N_WHEELS] = command.wheel_speeds
                row[at + N_WHEELS : at + N_WHEELS + N_JOINTS] = command.joint_speeds
        if info is not None:
            row[spans["info"]] = info.vector
        return True

    def messages(self, row: np.ndarray, stamp: int | None = None) -> list[tuple[str, int, dict]]:
        """The cycle's messages from a filled row: those `cycle_messages` builds (their
        log time is the cycle's due time: `stamp`, the ring's, is not needed)."""
        scalars = dict(zip(_SCALARS, row[: len(_SCALARS)].tolist(), strict=True))
        flag = {name: scalars[name] != 0.0 for name in ("missed", "ran", "reset", "limited")}
        reading = None
        if scalars["has_reading"]:
            arrays = {
                name: row[span].astype(dtype).reshape(shape)
                for name, span, shape, dtype in zip(_ARRAYS, self._reading_spans, self.shapes,
                                                    self.dtypes, strict=True)
            }  # fmt: skip
            stamps = row[self.spans["stamps"]]
            reading = Reading(stamps=dict(zip(self.sensors, stamps[:-1].tolist(), strict=True)),
                              command_stamp=float(stamps[-1]), **arrays)  # fmt: skip
        command = _command(row[self.spans["command"]])
        held = _command(row[self.spans["controller_command"]])
        info = None
        if scalars["has_info"]:
            info = unpack(row[self.spans["info"]], self.info_fields)
        return cycle_messages(CycleRecord(
            step=int(scalars["step"]), due=scalars["due"], reading=reading, command=command,
            controller_command=held if scalars["has_controller_command"] else None, info=info,
            ran=flag["ran"], reset=flag["reset"], limited=flag["limited"],
            mode=MODES[int(scalars["mode"])], wake=scalars["wake"], read=scalars["read"],
            controlled=scalars["controlled"], sent=scalars["sent"], missed=flag["missed"],
        ), self.clock)  # fmt: skip


def _command(values: np.ndarray) -> RobotCommand:
    return RobotCommand(values[:N_WHEELS].copy(), values[N_WHEELS:].copy())
