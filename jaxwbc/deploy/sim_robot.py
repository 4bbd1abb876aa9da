"""The simulated robot: the shipped model stepped by native MuJoCo at wall-clock rate.

`SimRobot` implements `RobotInterface` for `jaxwbc run --robot sim`. A thread steps
`mujoco.mj_step` (C, not MJX) every physics timestep of wall-clock time, with
- the drives: velocity servos tracking the last command received, exactly as the MJX
  plant tracks one (`jaxwbc.sim.mjx_plant.servo_setpoint`), and the drives' own command
  timeout (a real speed interface stops when commands stop coming: `command_timeout`);
- the person: a scenario's operator (`jaxwbc.sim.operator`, the goal-directed one for
  the default `shuttle`) acting on the plank's far end every physics step;
- the sensors: the calibrated F/T wrench (`mjx_plant.calibrated_wrench`), base pose and
  joints, each time-stamped with `time.perf_counter()` when simulated, kept in a short
  history from which `read` returns the sample `latency` + U(0, `jitter`) old;
- the faults of `jaxwbc.deploy.faults`.

The physics runs from `start`, the robot at rest; the scenario's clock (the operator's
time and the faults' `SECONDS`) starts with the first command received, so that a
controller's compile before its first step costs the scenario nothing.

The operator, the servo set-point and the wrench calibration are one jitted call per
physics step; its state stays in this thread.
"""

from __future__ import annotations

import collections
import dataclasses
import functools
import math
import threading
import time

import jax
import jax.numpy as jnp
import numpy as np

from jaxwbc.control.robot import N_JOINTS, Robot
from jaxwbc.deploy import faults as faults_lib
from jaxwbc.deploy import realtime
from jaxwbc.deploy.interface import CommunicationError, Reading, RobotCommand
from jaxwbc.errors import ConfigError
from jaxwbc.sim import operator as operator_lib
from jaxwbc.sim import scenario as scenario_lib

HISTORY = 2048  # sensor samples kept for the latency model (4 s at 2 ms)
_BASE = 3


@dataclasses.dataclass
class _Sample:
    stamp: float
    wrench: np.ndarray
    base_pose: np.ndarray
    q_arm: np.ndarray
    stamps: dict
    command_stamp: float


@functools.partial(jax.jit, static_argnames=("operator_model", "h"))
def _physics_inputs(robot, operator, start, carry, inputs, *, operator_model: str, h: float):
    """One physics step's operator force, servo set-point, calibrated wrench and xfrc.

    `inputs` is one host vector (see `_physics_tick`) and the result one vector plus the
    carry, which stays on the device: a call moves two small arrays, not a pytree.
    """
    from jaxwbc.sim import mjx_plant

    n = _BASE + N_JOINTS
    qpos, rest = inputs[:n], inputs[n:]
    R_tool, f_sensor, tau_sensor = rest[:9].reshape(3, 3), rest[9:12], rest[12:15]
    com_from_tool, plank_com, plank_mass = rest[15:18], rest[18:21], rest[21]
    p_end, v_end, wheels, arm, time_s = (
        rest[22:25], rest[25:28], rest[28:30], rest[30:36], rest[36],
    )  # fmt: skip
    operator_state, reference = carry
    force, _, _, operator_state = operator_lib.act(
        operator_model, operator, operator_state, start, time_s, p_end, v_end, h
    )
    ctrl, reference = mjx_plant.servo_setpoint(robot, reference, qpos, wheels, arm, h)
    wrench = mjx_plant.calibrated_wrench(R_tool, f_sensor, tau_sensor, com_from_tool, plank_mass)
    xfrc = mjx_plant.end_force_wrench(p_end, plank_com, force)
    return jnp.concatenate([force, ctrl, wrench, xfrc]), (operator_state, reference)


def check_delays(*, latency: float, jitter: float, prefix: str = "") -> None:
    """The sensor delays, or a one-line error naming the field (`prefix`: "--" for the CLI)."""
    for name, value in (("latency", latency), ("jitter", jitter)):
        if not (np.isfinite(value) and value >= 0):
            raise ConfigError(prefix + name, value, "must be a finite number of seconds >= 0")


class SimRobot:
    """The simulated mobile manipulator with its operator (see the module docstring).

    Args:
        scenario: built-in name or scenario file: start pose, operator, obstacles.
        latency: s, age of every reading (the sensors' transport delay).
        jitter: s, a further uniform delay drawn per read.
        faults: `faults.Fault`s, timed from the first command received.
        seed: operator draw from the scenario's `[randomise]` ranges (None: nominal).
        command_timeout: s without a command after which the drives stop by themselves.
    """

    def __init__(
        self,
        scenario: str = "shuttle",
        *,
        latency: float = 0.0,
        jitter: float = 0.0,
        faults: tuple = (),
        seed: int | None = None,
        command_timeout: float = 0.1,
        priority: int | None = None,
    ):
        import mujoco

        from jaxwbc.sim import model as model_lib

        check_delays(latency=latency, jitter=jitter)
        if not command_timeout > 0:
            raise ConfigError("command_timeout", command_timeout, "must be > 0 (seconds)")
        self._mujoco = mujoco
        self.scenario = scenario_lib.load(scenario, jnp.float64)
        self.geometry = Robot.mir100_ur10e(jnp.float64)
        self.model = model_lib.load_model()
        self.data = mujoco.MjData(self.model)
        self.timestep = float(self.model.opt.timestep)
        self.latency, self.jitter = float(latency), float(jitter)
        self.faults = tuple(faults)
        self.command_timeout = float(command_timeout)
        if priority is not None and not 1 <= priority <= 99:
            raise ConfigError("priority", priority, "must be a SCHED_FIFO priority in 1..99")
        self.priority = priority
        self.priority_state = "off"  # "on", or why the physics thread did not get it
        self._rng = np.random.default_rng(0 if seed is None else seed)
        name = lambda kind, n: mujoco.mj_name2id(self.model, kind, n)  # noqa: E731
        self._plank = name(mujoco.mjtObj.mjOBJ_BODY, "plank")
        self._tool = name(mujoco.mjtObj.mjOBJ_SITE, "tool")
        self._end = name(mujoco.mjtObj.mjOBJ_SITE, "plank_end")
        self._force_adr = int(self.model.sensor_adr[name(mujoco.mjtObj.mjOBJ_SENSOR, "ft_force")])
        self._torque_adr = int(self.model.sensor_adr[name(mujoco.mjtObj.mjOBJ_SENSOR, "ft_torque")])
        self.data.qpos[:_BASE] = np.asarray(self.scenario.base_pose)
        self.data.qpos[_BASE : _BASE + N_JOINTS] = np.asarray(self.scenario.q_arm)
        mujoco.mj_forward(self.model, self.data)

        operator = self.scenario.operator
        if seed is not None:
            operator = operator_lib.randomise(
                operator, self.scenario.randomisation, jax.random.PRNGKey(seed)
            )
        p_end = jnp.asarray(self.data.site_xpos[self._end].copy())
        lift = jnp.zeros(3).at[2].set(p_end[2])  # waypoint heights are above the start
        self._operator = operator._replace(waypoints=operator.waypoints + lift[None, :])
        self._start_point = p_end
        self._carry = (
            operator_lib.initial_state(self._operator, p_end),
            jnp.asarray(self.data.qpos[: _BASE + N_JOINTS].copy()),
        )
        # one compiled function for every SimRobot of a process (robot, operator: leaves)
        self._step = functools.partial(
            _physics_inputs, self.geometry, operator_model=self.scenario.operator_model,
            h=self.timestep,
        )  # fmt: skip
        self._lock = threading.Lock()
        self._history: collections.deque[_Sample] = collections.deque(maxlen=HISTORY)
        self._command = RobotCommand.zero()
        self._command_stamp = float("nan")
        self._command_received = -np.inf
        self._events: list[tuple[float, str]] = []
        self._thread: threading.Thread | None = None
        self._running = threading.Event()
        self._first = threading.Event()
        self.epoch = float("nan")  # perf_counter s of the start of the physics
        self.origin = float("inf")  # perf_counter s of the first command: the scenario's t = 0
        self._operator_ticks = 0
        self.physics_steps = 0
        self.late_steps = 0  # stalls of more than one timestep (the lost time is dropped)
        # called by the physics thread after every step (`sim_process` relays from it)
        self.on_tick = None

    # --- RobotInterface ---------------------------------------------------------------

    def start(self) -> None:
        """Compile the physics call, then step at wall-clock rate from now on."""
        self._physics_tick(warmup=True)  # compile before the clock starts
        self.epoch = time.perf_counter()
        self._running.set()
        self._thread = threading.Thread(target=self._run, name="jaxwbc-sim", daemon=True)
        self._thread.start()
        if not self._first.wait(timeout=10.0):
            raise CommunicationError("the simulated robot produced no reading within 10 s")

    def read(self) -> Reading:
        now = time.perf_counter()
        if self._active("comm-loss", now):
            raise CommunicationError("simulated: connection lost")
        wanted = now - self.latency - self._rng.uniform(0.0, self.jitter)
        with self._lock:
            sample = next(
                (s for s in reversed(self._history) if s.stamp <= wanted), self._history[0]
            )
        k = self.scenario.obstacles.shape[0]
        return Reading(
            wrench=sample.wrench.copy(),
            base_pose=sample.base_pose.copy(),
            q_arm=sample.q_arm.copy(),
            stamps=dict(sample.stamps),
            command_stamp=sample.command_stamp,
            obstacles=np.asarray(self.scenario.obstacles),
            obstacle_velocities=np.zeros((k, 3)),
            obstacle_mask=np.asarray(self.scenario.obstacle_mask),
        )

    def send(self, command: RobotCommand, stamp: float) -> None:
        now = time.perf_counter()
        if self._active("comm-loss", now):
            raise CommunicationError("simulated: connection lost")
        if self._active("drop-commands", now):
            return
        with self._lock:
            self._command = command
            self._command_stamp = float(stamp)
            self._command_received = now
            self.origin = min(self.origin, now)

    def stop(self) -> None:
        with self._lock:
            self._command = RobotCommand.zero()

    def close(self) -> None:
        self._running.clear()
        if self._thread is not None:
            self._thread.join(timeout=2.0)

    # --- what a test or the loop's log may ask of the simulation -----------------------

    def events(self) -> list[tuple[float, str]]:
        """(perf_counter s, description) of the faults that began, since the last call."""
        with self._lock:
            events, self._events = self._events, []
        return events

    # --- the physics thread ------------------------------------------------------------

    def _active(self, kind: str, now: float) -> bool:
        return self._active_at(kind, now - self.origin)

    def _run(self) -> None:
        if self.priority is not None:
            self.priority_state = realtime.take_fifo(self.priority)
        started = {f: False for f in self.faults}
        n = 0
        while self._running.is_set():
            due = self.epoch + n * self.timestep
            delay = due - time.perf_counter()
            if delay > 0:
                time.sleep(delay)
            elif -delay > self.timestep:
                # a stall: drop the lost time rather than run the steps back to back (a
                # burst faster than the wall clock, holding the GIL, starves the loop)
                self.late_steps += 1
                n = max(n, math.floor((time.perf_counter() - self.epoch) / self.timestep))
            now = time.perf_counter()
            for fault in self.faults:
                if not started[fault] and fault.active(now - self.origin):
                    started[fault] = True
                    with self._lock:
                        self._events.append((now, f"injected {fault.kind} at {fault.at:g} s"))
            self._physics_tick()
            if self.on_tick is not None:
                self.on_tick()
            n += 1

    def _physics_tick(self, warmup: bool = False) -> None:
        mujoco, data = self._mujoco, self.data
        now = time.perf_counter()
        with self._lock:
            command = self._command
            if now - self._command_received > self.command_timeout:
                command = RobotCommand.zero()  # the drives' own timeout
            command_stamp = self._command_stamp
        velocity = np.zeros(6)
        mujoco.mj_objectVelocity(self.model, data, mujoco.mjtObj.mjOBJ_SITE, self._end, velocity, 0)
        com = data.xipos[self._plank]
        inputs = np.concatenate([
            data.qpos[: _BASE + N_JOINTS], data.site_xmat[self._tool],
            data.sensordata[self._force_adr : self._force_adr + 3],
            data.sensordata[self._torque_adr : self._torque_adr + 3],
            com - data.site_xpos[self._tool], com, [self.model.body_mass[self._plank]],
            data.site_xpos[self._end], velocity[3:], command.wheel_speeds,
            command.joint_speeds, [self._operator_ticks * self.timestep],
        ])  # fmt: skip
        outputs, carry = self._step(self._operator, self._start_point, self._carry, inputs)
        outputs = np.asarray(outputs)
        n = _BASE + N_JOINTS
        ctrl, wrench, xfrc = outputs[3 : 3 + n], outputs[3 + n : 9 + n], outputs[9 + n :]
        if warmup:
            return
        relative = now - self.origin
        if relative < 0:  # the scenario has not begun: nobody pulls yet
            xfrc, carry = np.zeros(6), self._carry
        else:
            self._operator_ticks += 1
        wrench = wrench.copy()
        if self._active_at("nan-wrench", relative):
            wrench[:] = np.nan
        if self._active_at("wrench-spike", relative):
            wrench[0] += faults_lib.SPIKE_FORCE
        if self._active_at("shaking", relative):
            xfrc = xfrc.copy()
            phase = 2 * math.pi * faults_lib.SHAKE_HZ * relative
            xfrc[0] += faults_lib.SHAKE_FORCE * math.sin(phase)
        if self._active_at("grip-loss", relative):
            xfrc = np.zeros(6)  # the person has let go
        sample = _Sample(
            stamp=now, wrench=wrench, base_pose=data.qpos[:_BASE].copy(),
            q_arm=data.qpos[_BASE : _BASE + N_JOINTS].copy(),
            stamps={"wrench": now, "base": now, "joints": now}, command_stamp=command_stamp,
        )  # fmt: skip
        with self._lock:
            previous = self._history[-1] if self._history else None
            for kind, sensor, field in (
                ("stale-wrench", "wrench", "wrench"),
                ("stale-base", "base", "base_pose"),
                ("stale-joints", "joints", "q_arm"),
            ):
                if previous is not None and self._active_at(kind, relative):
                    setattr(sample, field, getattr(previous, field))
                    sample.stamps[sensor] = previous.stamps[sensor]
            self._history.append(sample)
        self._carry = carry
        data.ctrl[:] = ctrl
        data.xfrc_applied[self._plank] = xfrc
        mujoco.mj_step(self.model, data)
        self.physics_steps += 1
        self._first.set()

    def _active_at(self, kind: str, relative: float) -> bool:
        return any(f.kind == kind and f.active(relative) for f in self.faults)
