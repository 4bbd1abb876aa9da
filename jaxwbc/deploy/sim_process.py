"""The simulated robot in a process of its own, behind shared memory.

`SimRobot` steps MuJoCo and the operator in a Python thread: in the loop's process its
physics holds the GIL and a core for most of every millisecond (measured: the
controller's step took 1.2 ms in the loop beside it, 0.14 ms alone). `SimRobotProcess`
runs the same `SimRobot` in a child process (started with `spawn`: jax does not
survive a fork) and relays it through one shared block of float64:

    reading: seq, wrench (6), base pose (3), joints (6), stamps (wrench, joints, base),
             command stamp, link lost (0/1), origin, events posted
    command: seq, wheel speeds, joint speeds, stamp

Each half is written under a sequence lock (odd while being written), so a reader
never sees half a sample and neither side waits for the other. After every physics
step the child's physics thread applies a new command (`SimRobot.send`) and publishes
the newest reading (`SimRobot.read`, with its latency and jitter): in-process, too, a
command takes effect at the next physics step and a reading is the last one taken. (A relay
thread that polled every 0.25 ms instead cost the child a second busy thread: in one
6 s run on two cores the joints' sample reached 16.6 ms of age, against 4.5 ms at most
relayed from the physics thread.) Stamps are `time.perf_counter()`,
CLOCK_MONOTONIC on Linux, one clock for both processes. Control (start, stop, close,
the fault events) goes over a pipe, off the loop's per-cycle path: the loop asks for
events only when the block says new ones were posted.
"""

from __future__ import annotations

import gc
import math
import multiprocessing
import threading
import time
from multiprocessing import shared_memory

import numpy as np

from jaxwbc.control.robot import N_JOINTS, N_WHEELS
from jaxwbc.deploy.interface import CommunicationError, Reading, RobotCommand

_R_SEQ, _R_WRENCH, _R_BASE, _R_Q = 0, slice(1, 7), slice(7, 10), slice(10, 16)
_R_STAMPS = {"wrench": 16, "joints": 17, "base": 18}
_R_COMMAND_STAMP, _R_LOST, _R_ORIGIN, _R_EVENTS = 19, 20, 21, 22
_C_SEQ, _C_VECTOR, _C_STAMP = 23, slice(24, 24 + N_WHEELS + N_JOINTS), 24 + N_WHEELS + N_JOINTS
_SIZE = _C_STAMP + 1


def _write(block: np.ndarray, seq: int, values: list) -> None:
    """Write (index or slice, value) pairs under the sequence lock `seq`."""
    block[seq] += 1  # odd: being written
    for where, value in values:
        block[where] = value
    block[seq] += 1


def _read(block: np.ndarray, seq: int, span: slice) -> np.ndarray:
    while True:
        before = block[seq]
        copy = block[span].copy()
        if before == block[seq] and before % 2 == 0:
            return copy
        time.sleep(0)


class SimRobotProcess:
    """`SimRobot(**options)` in a child process; the same `RobotInterface`."""

    def __init__(self, scenario: str = "shuttle", **options):
        from jaxwbc.deploy.sim_robot import check_delays
        from jaxwbc.sim import scenario as scenario_lib

        check_delays(latency=options.get("latency", 0.0), jitter=options.get("jitter", 0.0))
        loaded = scenario_lib.load(scenario)  # its obstacles, and its errors before the spawn
        k = loaded.obstacles.shape[0]
        self._obstacles = np.asarray(loaded.obstacles, np.float64)
        self._obstacle_velocities = np.zeros((k, 3))
        self._obstacle_mask = np.asarray(loaded.obstacle_mask)
        self._memory = shared_memory.SharedMemory(create=True, size=8 * _SIZE)
        self._block = np.ndarray((_SIZE,), np.float64, buffer=self._memory.buf)
        self._block[:] = 0.0
        self._block[_R_ORIGIN] = math.inf
        context = multiprocessing.get_context("spawn")
        self._pipe, child = context.Pipe()
        self._process = context.Process(
            target=_serve, args=(scenario, options, self._memory.name, child),
            name="jaxwbc-sim", daemon=True,
        )  # fmt: skip
        self._process.start()
        self._events_seen = 0
        self._command_lock = threading.Lock()
        self.priority = options.get("priority")
        self.priority_state = "off"  # the physics thread's SCHED_FIFO: "on", or why not

    @property
    def origin(self) -> float:
        """perf_counter s of the first command the robot applied (the scenario's t = 0)."""
        return float(self._block[_R_ORIGIN])

    def _ask(self, request: str, timeout: float = 60.0):
        self._pipe.send(request)
        if not self._pipe.poll(timeout):
            raise CommunicationError(f"the simulated robot did not answer {request!r}")
        kind, value = self._pipe.recv()
        if kind == "error":
            raise CommunicationError(f"the simulated robot's {request} failed: {value}")
        return value

    def start(self) -> None:
        self.priority_state = self._ask("start", timeout=120.0)

    def read(self) -> Reading:
        values = _read(self._block, _R_SEQ, slice(0, _R_EVENTS + 1))
        if values[_R_LOST]:
            raise CommunicationError("simulated: connection lost")
        return Reading(
            wrench=values[_R_WRENCH], base_pose=values[_R_BASE], q_arm=values[_R_Q],
            stamps={sensor: float(values[i]) for sensor, i in _R_STAMPS.items()},
            command_stamp=float(values[_R_COMMAND_STAMP]), obstacles=self._obstacles,
            obstacle_velocities=self._obstacle_velocities, obstacle_mask=self._obstacle_mask,
        )  # fmt: skip

    def send(self, command: RobotCommand, stamp: float) -> None:
        if self._block[_R_LOST]:
            raise CommunicationError("simulated: connection lost")
        with self._command_lock:
            _write(self._block, _C_SEQ, [(_C_VECTOR, command.vector()), (_C_STAMP, stamp)])

    def stop(self) -> None:
        self._ask("stop")

    def close(self) -> None:
        if self._process.is_alive():
            try:
                self._ask("close", timeout=5.0)
            except (CommunicationError, OSError, EOFError):
                pass
            self._process.join(timeout=5.0)
            if self._process.is_alive():
                self._process.kill()
        self._memory.close()
        self._memory.unlink()

    def events(self) -> list[tuple[float, str]]:
        if self._block[_R_EVENTS] <= self._events_seen:
            return []
        events = self._ask("events")
        self._events_seen += len(events)
        return events


def _serve(scenario: str, options: dict, memory_name: str, pipe) -> None:
    """The child: a `SimRobot`, its relay thread, and the pipe's requests."""
    from jaxwbc import runtime

    runtime.configure()
    import jax

    jax.config.update("jax_enable_x64", True)
    from jaxwbc.deploy.sim_robot import SimRobot

    memory = shared_memory.SharedMemory(name=memory_name)
    block = np.ndarray((_SIZE,), np.float64, buffer=memory.buf)
    robot = SimRobot(scenario, **options)
    pending: list = []
    lock = threading.Lock()
    command_seq = [0.0]

    def relay():
        """After every physics step: apply a new command, publish the newest reading."""
        seq = block[_C_SEQ]
        if seq != command_seq[0] and seq % 2 == 0:
            vector = _read(block, _C_SEQ, _C_VECTOR)
            stamp = float(block[_C_STAMP])
            command_seq[0] = seq
            try:
                robot.send(RobotCommand.from_vector(vector), stamp)
            except CommunicationError:
                pass  # the reading below says the link is lost
        try:
            reading = robot.read()
            values = [(_R_WRENCH, reading.wrench), (_R_BASE, reading.base_pose),
                      (_R_Q, reading.q_arm), (_R_COMMAND_STAMP, reading.command_stamp),
                      (_R_LOST, 0.0)]  # fmt: skip
            values += [(i, reading.stamps[sensor]) for sensor, i in _R_STAMPS.items()]
        except CommunicationError:
            values = [(_R_LOST, 1.0)]
        new = robot.events()
        with lock:
            pending.extend(new)
            values.append((_R_EVENTS, block[_R_EVENTS] + len(new)))
        values.append((_R_ORIGIN, robot.origin))
        _write(block, _R_SEQ, values)

    try:
        while True:
            request = pipe.recv()
            try:
                if request == "start":
                    robot.on_tick = relay
                    # before the physics thread starts: a full collection holds the GIL
                    # for 0.1 s here, and what exists now is never scanned again
                    gc.collect()
                    gc.freeze()
                    robot.start()
                    while block[_R_SEQ] == 0:  # the first reading is published
                        time.sleep(robot.timestep)
                    pipe.send(("ok", robot.priority_state))
                elif request == "stop":
                    robot.stop()
                    pipe.send(("ok", None))
                elif request == "events":
                    with lock:
                        events, pending[:] = list(pending), []
                    pipe.send(("ok", events))
                elif request == "close":
                    break
            except Exception as error:  # answered, so the loop reports it
                pipe.send(("error", f"{type(error).__name__}: {error}"))
    except EOFError:  # the parent has gone
        pass
    finally:
        robot.close()
        try:
            pipe.send(("ok", None))  # the answer to "close"
        except OSError:
            pass
        memory.close()
