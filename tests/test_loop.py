"""The runtime loop as a user runs it: the default `jaxwbc run --robot sim` runs the
controller on every cycle, the simulated robot in its own process relays readings,
commands and faults, `--realtime` takes SCHED_FIFO or says why not, and the step's one
call carries the speeds the speed guard needs."""

from __future__ import annotations

import dataclasses
import math
import os
import re
import subprocess
import sys
import threading
import time

import jax.numpy as jnp
import numpy as np
import pytest
from realtime_runs import PACE_RULES, PERIOD, RATE, RELAXED

from jaxwbc import mcap_log, runtime
from jaxwbc.deploy import faults as faults_lib
from jaxwbc.deploy import realtime, speed_profile
from jaxwbc.deploy.backend import ArtifactBackend
from jaxwbc.deploy.interface import RobotCommand
from jaxwbc.deploy.loop import RealTimeLoop
from jaxwbc.deploy.sim_robot import SimRobot

pytestmark = pytest.mark.slow  # real time: `pytest -m "not slow"` leaves it out


def test_the_simulated_robot_in_its_own_process_relays_readings_commands_and_faults():
    from jaxwbc.deploy.interface import CommunicationError
    from jaxwbc.deploy.sim_process import SimRobotProcess

    robot = SimRobotProcess("shuttle", faults=(faults_lib.Fault("comm-loss", 0.3, 0.2),))
    try:
        robot.start()
        first = robot.read()
        assert time.perf_counter() - first.stamps["wrench"] < 0.05  # one clock, fresh
        assert math.isnan(first.command_stamp) and robot.origin == math.inf
        sent = time.perf_counter()
        robot.send(RobotCommand(np.zeros(2), np.full(6, 0.1)), sent)
        time.sleep(0.05)
        reading = robot.read()
        assert reading.command_stamp == sent  # the drives applied this very command
        assert sent <= robot.origin <= sent + 0.05
        assert reading.stamps["joints"] > first.stamps["joints"]  # the physics runs on
        time.sleep(robot.origin + 0.35 - time.perf_counter())
        with pytest.raises(CommunicationError):
            robot.read()
        time.sleep(0.3)
        robot.read()  # the link is back
        assert any("comm-loss" in text for _, text in robot.events())
        assert robot.events() == []  # each event once
    finally:
        robot.close()


def _count_loop_sleeps(loop, monkeypatch) -> list:
    """The loop's own sleeps once its clock has started (`on_start`): one per cycle where
    it sleeps then spins, none where it spins the whole period."""
    thread, sleeps, started, sleep = threading.get_native_id(), [], [], time.sleep

    def counted(seconds):
        if started and threading.get_native_id() == thread:
            sleeps.append(seconds)
        sleep(seconds)

    monkeypatch.setattr(time, "sleep", counted)
    loop.on_start = lambda: started.append(True)
    return sleeps


@pytest.mark.parametrize("permitted", [True, False])
def test_realtime_mode_takes_fifo_and_locked_memory_or_says_why_not(
    live, tmp_path, monkeypatch, permitted
):
    """--realtime: during the run the loop's thread is SCHED_FIFO, and so is the simulated
    robot's physics thread, one priority below (where this user may; else, forced here by
    refusing it, a one-line warning event for each naming the cause, and the normal
    mode), and after it the loop's thread's scheduling is what it was. Pinned (where there
    are two cores), a SCHED_FIFO loop sleeps between cycles, one refused it spins."""
    import errno
    import os

    cores = os.sched_getaffinity(0)
    core = max(cores) if len(cores) > 1 else None
    thread = threading.get_native_id()
    before = os.sched_getscheduler(thread)
    if not permitted:

        def refuse(*_):
            raise PermissionError(errno.EPERM, os.strerror(errno.EPERM))

        monkeypatch.setattr(os, "sched_setscheduler", refuse)
    seen, physics = [], []

    class Watched(SimRobot):
        def read(self):
            seen.append(os.sched_getscheduler(threading.get_native_id()))
            return super().read()

    robot = Watched("shuttle", priority=realtime.ROBOT_PRIORITY)
    robot.on_tick = lambda: physics.append(
        (os.sched_getscheduler(0), os.sched_getparam(0).sched_priority)  # 0: this thread
    )
    path = tmp_path / "run.mcap"
    loop = RealTimeLoop(robot, live, rate=RATE, watchdog=RELAXED, realtime=True, pin=core,
                        log=mcap_log.McapLog(path, {}))  # fmt: skip
    sleeps = _count_loop_sleeps(loop, monkeypatch)
    loop.run(0.3)
    events = [m for _, m in mcap_log.read(path)[1]["/jaxwbc/event"]]
    (start,) = [e for e in events if e["kind"] == "start"]
    warnings = [e["detail"] for e in events if e["kind"] == "warning"]
    obtained = loop.realtime_state["scheduler"] == "on"
    assert permitted or not obtained
    assert loop.spins == (core is not None and not obtained)
    if loop.spins:
        assert sleeps == [] and "waits spinning" in start["detail"]
    else:
        assert len(sleeps) >= loop.summary.steps // 2 and "waits sleeping" in start["detail"]
    if obtained:
        assert seen[-1] == os.SCHED_FIFO and "scheduler on" in start["detail"]
        assert not any(w.startswith("--realtime: scheduler") for w in warnings)
    else:
        assert seen[-1] == before and "scheduler off" in start["detail"]
        assert any(w.startswith("--realtime: scheduler: SCHED_FIFO 80 refused (") for w in warnings)
    if robot.priority_state == "on":
        assert physics[-1] == (os.SCHED_FIFO, realtime.LOOP_PRIORITY - 1)
        assert not any(w.startswith("--realtime: robot's scheduler") for w in warnings)
    else:
        assert physics[-1][0] != os.SCHED_FIFO
        assert any(w.startswith("--realtime: robot's scheduler: SCHED_FIFO 79 refused (")
                   for w in warnings)  # fmt: skip
    assert os.sched_getscheduler(thread) == before  # undone when the run ends


@pytest.mark.skipif(len(os.sched_getaffinity(0)) < 2, reason="needs two cores to pin to one")
def test_a_pinned_loop_shares_its_core_with_xla_alone(live, tmp_path, monkeypatch):
    """With `pin`, after the warm-up the loop's core holds the loop's thread and XLA's
    threads (its step waits for them: `realtime.keep_core`), every thread of a process
    the run started (here one with a thread of its own, as the simulated robot's and
    the log writer's processes are) runs on the other cores, a Python thread of this
    process (the in-process robot's physics) stays where it was, and the run's end gives
    the loop's and XLA's threads their cores back. No XLA thread found (a jaxlib that
    names them otherwise) fails here rather than slowing the loop unnoticed. The core
    being the loop's, it spins there between cycles: it never sleeps once started."""
    cores = os.sched_getaffinity(0)
    core = max(cores)
    child = subprocess.Popen([sys.executable, "-c", "import threading, time; "
                              "threading.Thread(target=time.sleep, args=(60,)).start(); "
                              "time.sleep(60)"])  # fmt: skip
    seen, physics = [], []

    class Watched(SimRobot):
        def read(self):
            xla = [os.sched_getaffinity(t) for t in realtime.xla_threads()]
            seen.append((os.sched_getaffinity(threading.get_native_id()), xla))
            return super().read()

    robot = Watched("shuttle")
    robot.on_tick = lambda: physics.append(os.sched_getaffinity(0))  # 0: this thread
    path = tmp_path / "run.mcap"
    loop = RealTimeLoop(robot, live, rate=RATE, watchdog=RELAXED, pin=core,
                        log=mcap_log.McapLog(path, {}))  # fmt: skip
    sleeps = _count_loop_sleeps(loop, monkeypatch)
    try:
        time.sleep(0.2)  # the child's thread has started
        loop.run(0.3)
        threads = [int(t) for t in os.listdir(f"/proc/{child.pid}/task")]
        assert len(threads) == 2 and all(os.sched_getaffinity(t) == cores - {core} for t in threads)
    finally:
        child.kill()
    mine, xla = seen[-1]
    assert mine == {core} and xla and all(c == {core} for c in xla), seen[-1]
    assert physics[-1] == cores
    assert loop.spins and sleeps == [] and loop.summary.steps > 0
    (start,) = [m for _, m in mcap_log.read(path)[1]["/jaxwbc/event"] if m["kind"] == "start"]
    assert "waits spinning" in start["detail"]
    # the child, and any other this process started before (multiprocessing's tracker)
    assert re.search(f"core {core} to the loop and XLA's {len(xla)} threads, the [1-9][0-9]* "
                     "processes this one started", start["detail"]), start["detail"]  # fmt: skip
    assert os.sched_getaffinity(0) == cores  # the loop's thread (this one, here)
    assert all(os.sched_getaffinity(t) == cores for t in realtime.xla_threads())


@pytest.mark.parametrize("controller", ["artifact", "live"])
def test_a_default_run_on_the_simulated_robot_runs_the_controller_every_cycle(
    controller, exported_artifact, tmp_path
):
    """`jaxwbc run --robot sim --duration 10` (the live controller with the default
    Params under the collaborative profile's speed box) and `jaxwbc run --artifact
    c.jaxwbc ...` as docs/robot.md has it (`jaxwbc export`'s defaults; the speed guard
    holds the profile), nothing relaxed: at its default 500 Hz the controller runs on
    at least 99% of the cycles and no rule trips. Where this machine cannot step the
    controller within the period (the start-up check, a `warning` event and a line on
    stdout), or stalls the loop or the simulated robot until a rule of pace trips
    (`PACE_RULES`, and no other rule), the test skips saying so: that is the machine's
    pace of the day, which `benchmarks/loop_timing.py` measures, not the controller's
    doing. A rule of the interaction (the wrench limit,
    oscillation, a non-finite value, a controller fault) fails it, unless the loop had
    lost more than 1% of its periods before it tripped (a loaded machine: the closed loop
    was not at its rate; seen once on CI, an `oscillation` trip at 2 s)."""
    path = tmp_path / "run.mcap"
    which = ["--artifact", str(exported_artifact)] if controller == "artifact" else []
    done = subprocess.run(
        [sys.executable, "-m", "jaxwbc.cli", "run", *which, "--robot", "sim",
         "--duration", "10", "--log", str(path)],
        capture_output=True, text=True, timeout=300,
    )  # fmt: skip
    assert done.returncode == 0, done.stderr[-2000:]
    # it restarted on tcmalloc where this machine has it, and says which malloc it runs
    tcmalloc = runtime.find_tcmalloc() and os.environ.get(runtime.SYSTEM_MALLOC) != "system"
    allocator = "malloc: tcmalloc" if tcmalloc else "malloc: the system's"
    assert f"run: {allocator}" in done.stdout, done.stdout
    topics = mcap_log.read(path)[1]
    events = [m for _, m in topics["/jaxwbc/event"]]
    warnings = [e["detail"] for e in events if e["kind"] == "warning"]
    if any("cannot hold" in w or "will trip" in w for w in warnings):
        pytest.skip(f"this machine today: {warnings[0]}")
    trips = [e for e in events if e["kind"] == "trip"]
    if trips and all(e["rule"] in PACE_RULES for e in trips):  # the machine, not the robot
        pytest.skip(f"this machine stalled the loop: {trips[0]['rule']}: "
                    f"{trips[0]['detail']} at {trips[0]['time']:.2f} s")  # fmt: skip
    timing = [m for _, m in topics["/jaxwbc/timing"]]
    steps = np.array([m["step"] for m in timing])
    if trips:  # a rule of the interaction; at the rate, the controller's doing
        before = steps < trips[0]["time"] * 500
        lost = sum(m["missed"] for m, b in zip(timing, before, strict=True) if b)
        lost += int(np.sum(np.diff(steps[before]) - 1))
        if lost > 0.01 * np.sum(before):  # the loop was not at its rate when it tripped
            pytest.skip(f"{trips[0]['rule']} tripped at {trips[0]['time']:.2f} s after this "
                        f"machine lost {lost} of {int(np.sum(before))} periods")  # fmt: skip
    assert trips == [], trips
    # the cycles of the run itself, before its end's ramp (up to ramp_time_max, in
    # which the controller does not run)
    info = [m for _, m in topics["/jaxwbc/info"] if m["step"] < 10 * 500]
    skipped = int(np.sum(np.diff(steps) - 1))
    if len(info) < 0.99 * 10 * 500:  # whole periods lost to stalls: the machine's pace
        pytest.skip(f"this machine lost {10 * 500 - len(info)} of 5000 periods to stalls")
    ran = sum(m["ran"] for m in info)
    assert ran >= 0.99 * len(info), (ran, len(info))
    # the log holds the misses the summary counts: the late cycles, and the periods
    # skipped between two logged cycles (a skip after the last one has no gap to show)
    logged = sum(m["missed"] for m in timing) + skipped
    printed = int(re.search(r" (\d+) deadline misses", done.stdout).group(1))
    assert logged <= printed <= logged + 1 + int(0.05 * 500), (logged, printed)


def _simulated_reading():
    """A reading of the simulated robot (shuttle, seed 2) 0.2 s after its start."""
    robot = SimRobot("shuttle", seed=2)
    robot.start()
    try:
        time.sleep(0.2)
        return robot.read()
    finally:
        robot.close()


def test_the_step_computes_the_guards_speeds_in_its_own_call(live, exported_artifact):
    """The artifact's and the live controller's outputs carry the command's tool and
    far-end speeds at the observation's pose (so the speed guard needs no call of its
    own): equal to `kinematics.point_speeds` of that command computed apart, and the
    guard scales with them exactly as it does on its own."""
    from jaxwbc.control import kinematics
    from jaxwbc.deploy.backend import observation

    artifact = ArtifactBackend(exported_artifact)
    reading = _simulated_reading()
    reading = dataclasses.replace(reading, wrench=np.array([20.0, 8.0, 0.0, 0.0, 0.0, 0.0]))
    obs = observation(reading, 0.0)  # a pull: the command moves
    guard = speed_profile.Guard(speed_profile.PROFILES["collaborative"], live.params, live.geometry)
    for backend in (artifact, live):
        command, info = backend.step(obs, PERIOD, True)
        qdot = jnp.asarray(command.vector())
        apart = kinematics.point_speeds(live.geometry, jnp.asarray(reading.base_pose),
                                        jnp.asarray(reading.q_arm), qdot)  # fmt: skip
        assert np.min(apart) > 1e-6
        np.testing.assert_allclose(info["point_speeds"], apart, rtol=1e-12)
        factor = 100.0 / np.max(np.abs(command.vector()))  # over every limit
        fast = RobotCommand.from_vector(factor * command.vector())
        scaled, limited = guard(fast, reading, factor * info["point_speeds"])
        alone, limited_alone = guard(fast, reading)
        assert limited and limited_alone
        np.testing.assert_allclose(scaled.vector(), alone.vector(), rtol=1e-12)


def test_the_steps_reading_checks_trip_as_the_watchdogs_own(live, exported_artifact):
    """The artifact's and the live controller's outputs carry the reading's numeric
    checks (finite, |force|, |torque|): on readings that are fine, over the wrench limit,
    NaN or infinite in each sensor, they equal `Reading.finite` and the norms computed
    apart, and a watchdog given them trips exactly the rules it trips on its own."""
    from jaxwbc.deploy.backend import observation
    from jaxwbc.deploy.watchdog import Watchdog, WatchdogConfig

    artifact = ArtifactBackend(exported_artifact)
    base = _simulated_reading()
    rng = np.random.default_rng(3)
    readings = []
    for k in range(12):
        wrench = rng.normal(scale=[200, 200, 200, 5, 5, 5] if k % 2 else 5.0, size=6)
        changes = {"wrench": wrench}
        if k >= 2:  # a NaN or an inf in one sensor at a time
            field = ("wrench", "base_pose", "q_arm", "obstacles", "obstacle_velocities")[k % 5]
            value = np.array(getattr(base, field) if field != "wrench" else wrench, float)
            value.reshape(-1)[rng.integers(value.size)] = np.nan if k % 3 else np.inf
            changes[field] = value
        readings.append(dataclasses.replace(base, **changes))
    now = max(base.stamps.values())
    for backend in (artifact, live):
        alone = Watchdog(WatchdogConfig(), PERIOD)
        given = Watchdog(WatchdogConfig(), PERIOD)
        for dog in (alone, given):
            dog.start(now)
        finite_seen, rules = set(), set()
        for reading in readings:
            _, info = backend.step(observation(reading, 0.0), PERIOD, True)
            checks = info.get_slice("reading_checks")
            finite_seen.add(reading.finite())
            assert (checks[0] == 1.0) == reading.finite()
            if reading.finite():
                norms = [np.linalg.norm(reading.wrench[:3]), np.linalg.norm(reading.wrench[3:])]
                np.testing.assert_allclose(checks[1:], norms, rtol=1e-12)
            trips = alone.check(now, reading)
            assert given.check(now, reading, checks) == trips
            rules |= {rule for rule, _ in trips}
        assert finite_seen == {True, False}
        assert {"non-finite", "wrench-limit"} <= rules
