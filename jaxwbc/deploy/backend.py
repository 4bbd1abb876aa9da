"""The controller a run drives: an exported artifact, or the live `jaxwbc.step`.

Both answer `step(observation, dt, reset) -> (RobotCommand, info)` on numpy arrays and say
what they are (`describe`, written into the run's log so that `replay` can rebuild
them). `reset` restarts the controller from `jaxwbc.init` on that observation: the
first step of a run and the first step after a watchdog reset.
"""

from __future__ import annotations

import hashlib
from pathlib import Path
from typing import Protocol

import jax
import numpy as np

from jaxwbc import params_file
from jaxwbc.control import controller as ctl
from jaxwbc.control.live import Controller
from jaxwbc.control.pytree import kind_of
from jaxwbc.control.robot import Robot
from jaxwbc.deploy.interface import RobotCommand
from jaxwbc.export.loader import load
from jaxwbc.export.packing import slots, unpack


class Backend(Protocol):
    """What `RealTimeLoop` drives: `ArtifactBackend`, `LiveBackend`, or a user's own."""

    params: ctl.Params  # the gains it runs with (the speed guard reads their box)
    geometry: Robot  # the robot's geometry it controls (the speed guard's kinematics)

    def describe(self) -> dict:
        """What it is, for the run's log (`replay` rebuilds it from this)."""
        ...

    def step(self, obs: ctl.Observation, dt: float, reset: bool) -> tuple[RobotCommand, StepInfo]:
        """One control step: the command and the step's info; `reset` restarts the
        controller from rest on `obs`. "fault" and "oscillation_index" in the info feed
        the watchdog, "point_speeds" (tool, far end) the speed guard, where given. A
        backend of one's own may return a dict of numpy arrays (`StepInfo.of`)."""
        ...


class StepInfo:
    """A step's info as one vector and where each named field lies in it (`slots`):
    the loop reads the two or three fields it needs, and the log copies the vector whole
    into its ring (the writer names the fields), instead of a dict of arrays a cycle.

    `fields` is the same list object on every step of one backend, so that the log
    recognises the layout it was given by identity."""

    __slots__ = ("_where", "fields", "vector")

    def __init__(self, vector: np.ndarray, fields: list, where: dict):
        self.vector, self.fields, self._where = vector, fields, where

    @classmethod
    def of(cls, arrays: dict) -> StepInfo:
        """The info of a dict of numpy arrays (a backend of one's own)."""
        named = {name: np.asarray(value) for name, value in arrays.items()}
        fields, at = [], 0
        for name, value in named.items():
            fields.append((name, slice(at, at + value.size), value.shape, kind_of(value.dtype),
                           value.dtype.str))  # fmt: skip
            at += value.size
        vector = np.concatenate([value.reshape(-1) for value in named.values()] or [np.zeros(0)])
        return cls(vector.astype(np.float64), fields, where_of(fields))

    def __getitem__(self, name: str) -> np.ndarray:
        return self.arrays_of([self._where[name]])[name]

    def get_slice(self, name: str) -> np.ndarray | None:
        """The field's values as a flat float view of the vector (None where absent):
        the loop's reads, without a copy."""
        slot = self._where.get(name)
        return None if slot is None else self.vector[slot[1]]

    def scalar(self, name: str, default: float) -> float:
        """A one-value field as a float (`default` where absent)."""
        slot = self._where.get(name)
        return default if slot is None else float(self.vector[slot[1].start])

    def items(self):
        return self.arrays_of(self.fields).items()

    def arrays_of(self, fields) -> dict:
        return unpack(self.vector, list(fields))


def where_of(fields: list) -> dict:
    """{name: its slot} of a `StepInfo`'s fields."""
    return {slot[0]: slot for slot in fields}


def observation(reading, time: float) -> ctl.Observation:
    """The controller's `Observation` of a `Reading` (numpy leaves) at loop time `time`."""
    return ctl.Observation(
        wrench=reading.wrench, base_pose=reading.base_pose, q_arm=reading.q_arm,
        obstacles=reading.obstacles, obstacle_velocities=reading.obstacle_velocities,
        obstacle_mask=reading.obstacle_mask, time=np.float64(time),
    )  # fmt: skip


class ArtifactBackend:
    """An exported controller (`jaxwbc export`), with `params` if it is tunable."""

    def __init__(self, path: str | Path, params: ctl.Params | None = None):
        self.path = str(path)
        self.sha256 = hashlib.sha256(Path(path).read_bytes()).hexdigest()
        self.loaded = load(path)
        self.tunable = "params" in self.loaded.layouts
        self._params = self.loaded.params_vector(params) if self.tunable else None
        # a baked artifact's own gains (its speed box, for the guard), else those given
        header_params = params_file.from_json(self.loaded.header["params"])
        self.params = header_params if params is None else params
        self.geometry = self.loaded.geometry
        # committed to the device from the start: an uncommitted state on the first call and
        # the committed output after it would be two jit cache entries (a second compile)
        self._state = jax.device_put(self.loaded.zero_state(), jax.devices()[0])
        self._input = np.zeros(self.loaded.layouts["input"]["size"], self.loaded.dtype)
        # the output's fields as the info names them, once ("info.fault" -> "fault"; an
        # artifact exported before the guard's speeds were in the call has none)
        output = slots(self.loaded.layouts["output"])
        self._commands = {name: where for name, where, *_ in output if name.startswith("command.")}
        self._info = [(name.removeprefix("info.").removeprefix("guard."), *rest)
                      for name, *rest in output if not name.startswith("command.")]  # fmt: skip
        self._info_where = where_of(self._info)

    def set_params(self, params: ctl.Params) -> None:
        """New parameters for a tunable artifact (its own inputs, no recompile)."""
        self._params = self.loaded.params_vector(params)
        self.params = params

    def describe(self) -> dict:
        return {"kind": "artifact", "artifact": self.path, "sha256": self.sha256,
                "variant": self.loaded.header["variant"],
                "params": params_file.to_json(self.params)}  # fmt: skip

    def step(self, obs: ctl.Observation, dt: float, reset: bool):
        # the input vector is reused: the call has finished with it once its output is
        # read below (np.asarray waits for it)
        vector = self.loaded.pack_input(obs, dt, reset, out=self._input)
        self._state, output = self.loaded(vector, self._state, self._params)
        output = np.asarray(output)
        command = RobotCommand(
            output[self._commands["command.wheel_speeds"]].astype(np.float64, copy=False),
            output[self._commands["command.joint_speeds"]].astype(np.float64, copy=False),
        )
        return command, StepInfo(output, self._info, self._info_where)


class LiveBackend:
    """`jaxwbc.step` with `params`: a `jaxwbc.Controller`, the artifact's packed, in-line
    form compiled in this process (one compile per period)."""

    def __init__(self, params: ctl.Params, geometry: Robot | None = None):
        self.params = params.validate()
        self.geometry = (geometry or Robot.mir100_ur10e()).validate()
        self._controller: Controller | None = None

    def describe(self) -> dict:
        return {"kind": "live", "params": params_file.to_json(self.params)}

    def step(self, obs: ctl.Observation, dt: float, reset: bool):
        obs = jax.tree_util.tree_map(np.asarray, obs)
        if self._controller is None or self._controller.dt != float(dt):
            self._controller, reset = Controller(self.params, self.geometry, dt), True
        if reset:
            self._controller.init(obs)
        command = self._controller.step(obs)
        return (
            RobotCommand(np.asarray(command.wheel_speeds, np.float64),
                         np.asarray(command.joint_speeds, np.float64)),
            StepInfo(self._controller.output, *self._controller.info_fields),
        )  # fmt: skip
