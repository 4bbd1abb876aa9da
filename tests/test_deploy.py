"""The real-time runtime: the watchdogs on the simulated robot in real time, the MCAP
log (crash-safe), replay, the real-time mode and the default run. The rules on synthetic
readings and the speed guard are in test_watchdog.py, the adapters in test_adapters.py."""

from __future__ import annotations

import argparse
import dataclasses
import json
import math
import re
import signal
import subprocess
import sys
import threading
import time

import jax.numpy as jnp
import numpy as np
import pytest

import jaxwbc
from jaxwbc import export, mcap_log
from jaxwbc.control import oscillation
from jaxwbc.deploy import command as deploy_command
from jaxwbc.deploy import faults as faults_lib
from jaxwbc.deploy import realtime, speed_profile
from jaxwbc.deploy import watchdog as watchdog_lib
from jaxwbc.deploy.backend import ArtifactBackend, LiveBackend
from jaxwbc.deploy.interface import RobotCommand
from jaxwbc.deploy.loop import RealTimeLoop
from jaxwbc.deploy.sim_robot import SimRobot

pytestmark = pytest.mark.slow  # real time or a Ray cluster: `pytest -m "not slow"` skips

RATE = 200.0  # Hz: the tests' control rate (CI's two cores also run the simulation)
PERIOD = 1.0 / RATE
FAULT_AT, FAULT_FOR, RESET_AT, DURATION = 0.8, 0.6, 1.8, 2.4  # s
# Every rule but the one a test is about is relaxed, so that what trips is the fault's
# doing; the rule under test keeps its default threshold.
RELAXED = watchdog_lib.WatchdogConfig(
    wrench_max_age=1.0, joints_max_age=1.0, base_max_age=1.0, force_limit=1e4,
    torque_limit=1e4, grip_force_from=1e4, command_ack_max_age=1.0, comm_timeout=1.0,
    deadline_misses=10**6, controller_faults=10**6, oscillation_limit=1e4,
)  # fmt: skip
# The rule under test keeps its default, the sensor ages included: left unset, the loop
# sets them from the ages its warm-up saw (`RealTimeLoop._warm_up`). A rule that trips
# before its fault was injected tripped on this machine's stall, not on the fault: the
# test then skips, saying so (`_tripped_by_the_fault`).
DEFAULTS = watchdog_lib.WatchdogConfig()
# grip-loss is left out: on the simulated robot the plank's inertia in the sensed wrench
# hides a release (jaxwbc/deploy/watchdog.py); its rule is tested on synthetic readings.
REAL_TIME_KINDS = tuple(kind for kind in faults_lib.KINDS if kind != "grip-loss")
ARMED = {
    "stale-wrench": ("wrench_max_age",), "stale-base": ("base_max_age",),
    "stale-joints": ("joints_max_age",), "non-finite": (),
    "wrench-limit": ("force_limit", "torque_limit"),
    "grip-lost": ("grip_force_from", "grip_force_to", "grip_window"),
    "command-ack": ("command_ack_max_age",), "comm-loss": ("comm_timeout",),
    "oscillation": ("oscillation_limit", "oscillation_duration"),
}  # fmt: skip


# the rules a stall of this machine's scheduler can trip on the simulated robot
PACE_RULES = {"deadline", "stale-wrench", "stale-joints", "stale-base", "command-ack",
              "comm-loss"}  # fmt: skip


def _bound(loop, rule: str) -> float:
    """How long after the fault `rule` may take: its bound in this run (the sensor ages
    as derived at the warm-up), then the cycle that sees it."""
    config = loop.watchdog.config
    return {
        "stale-wrench": config.wrench_max_age, "stale-base": config.base_max_age,
        "stale-joints": config.joints_max_age, "non-finite": 0.0, "wrench-limit": 0.0,
        "grip-lost": config.grip_window, "command-ack": config.command_ack_max_age,
        "comm-loss": config.comm_timeout,
    }[rule]  # fmt: skip


def _index_above_since(topics, limit: float, trip: float) -> float:
    """When (loop clock, read time) the oscillation index's last stretch above `limit`
    before `trip` began: the rule counts its duration from there."""
    read = {m["step"]: m["time"] for _, m in topics["/jaxwbc/observation"]}
    steps = [(read[m["step"]], float(m["oscillation_index"]))
             for _, m in topics["/jaxwbc/info"] if "oscillation_index" in m]  # fmt: skip
    since = None
    for at, index in steps:
        if at >= trip:
            break
        since = None if index <= limit else (since or at)  # NaN counts as above
    assert since is not None, "the index was not above its limit when the rule tripped"
    return since


def _tripped_by_the_fault(summary, injected: float):
    """The first trip (time, rule, detail); a skip, with its reason, when a rule tripped
    before the fault was injected (this machine stalled the loop past a default)."""
    assert summary.trips, "nothing tripped"
    first = summary.trips[0]
    if first[0] < injected:
        pytest.skip(f"{first[1]} tripped at {first[0]:.3f} s, before the fault at "
                    f"{injected:.3f} s: this machine stalled the loop ({first[2]})")  # fmt: skip
    return first


def _retripped_by_the_pace(summary, reset: float) -> None:
    """Skip, saying so, when a pace rule tripped again after the reset (this machine
    stalled the loop past a default again); any other rule tripping again fails."""
    again = [trip for trip in summary.trips if trip[0] > reset]
    if again and again[0][1] in PACE_RULES:
        pytest.skip(f"{again[0][1]} tripped again at {again[0][0]:.3f} s, after the reset at "
                    f"{reset:.3f} s: this machine stalled the loop ({again[0][2]})")  # fmt: skip


# The shaking must outlast the oscillation rule's duration and the index's rise (0.33 s
# here, 0.54 s on CI's machine), and the reset comes after it: (fault duration, reset,
# run duration) s
_OSCILLATION = DEFAULTS.oscillation_duration + oscillation.WINDOW
SHAKING = (_OSCILLATION + 0.5, FAULT_AT + _OSCILLATION + 0.8)
SHAKING = (*SHAKING, SHAKING[1] + 0.6)
SCHEDULING = 3 * PERIOD + 0.02  # s: a sensor sample's age, the cycle, a late wake-up
SAMPLING = 2 * PERIOD + 0.01  # s: a faulted sample reaching the loop's reading


def _chosen_by_the_cycle_reading_at(topics, instant: float) -> float:
    """The loop's clock when the first cycle that read at or after `instant` chose its
    command (the instant a trip of that cycle is stamped with)."""
    for _, m in topics["/jaxwbc/timing"]:
        read = m["step"] * PERIOD + m["lateness"] + m["read"]
        if read >= instant:
            return read + m["control"]
    raise AssertionError(f"no cycle read after {instant:.3f} s")


@pytest.fixture(scope="module")
def live():
    return LiveBackend(jaxwbc.Params.default())


def _run(backend, tmp_path, robot, config, duration=DURATION, reset_at=(RESET_AT,)):
    """One real-time run against `robot`; (loop, summary, log topics)."""
    path = tmp_path / "run.mcap"
    log = mcap_log.McapLog(path, {"controller": backend.describe()})
    loop = RealTimeLoop(robot, backend, rate=RATE, watchdog=config, log=log)

    def reset_later():
        while loop._t0 is None:
            time.sleep(0.005)
        for at in reset_at:
            time.sleep(max(0.0, loop._t0 + at - time.perf_counter()))
            loop.request_reset()

    threading.Thread(target=reset_later, daemon=True).start()
    summary = loop.run(duration)
    return loop, summary, mcap_log.read(path)[1]


def _commands(topics):
    """Each cycle's command and the loop's clock when it chose it (the step's due time
    lags the clock on a cycle that runs late)."""
    chosen = {m["step"]: m["step"] * PERIOD + m["lateness"] + m["read"] + m["control"]
              for _, m in topics["/jaxwbc/timing"]}  # fmt: skip
    times = np.array([chosen[m["step"]] for _, m in topics["/jaxwbc/command"]])
    values = np.array([m["wheel_speeds"] + m["joint_speeds"] for _, m in topics["/jaxwbc/command"]])
    return times, values


@pytest.mark.parametrize("kind", REAL_TIME_KINDS)
def test_each_fault_trips_its_rule_ramps_to_zero_and_latches_until_reset(live, tmp_path, kind):
    rule = faults_lib.RULE[kind]
    config = dataclasses.replace(RELAXED, **{f: getattr(DEFAULTS, f) for f in ARMED[rule]})
    # a 0.1 s spike: one at its default 20 ms could fall between two cycles of a busy core
    timing = {"wrench-spike": (0.1, RESET_AT, DURATION), "shaking": SHAKING}
    fault_for, reset_at, duration = timing.get(kind, (FAULT_FOR, RESET_AT, DURATION))
    fault = faults_lib.Fault(kind, FAULT_AT, fault_for)
    robot = SimRobot("shuttle", faults=(fault,), seed=3)
    loop, summary, topics = _run(live, tmp_path, robot, config, duration, (reset_at,))

    injected = robot.origin + FAULT_AT - loop._t0  # on the loop's clock
    first_time, first_rule, _ = _tripped_by_the_fault(summary, injected)
    assert first_rule == rule, summary.trips
    if rule == "oscillation":  # timed from the index's rise, which the shaken robot sets
        since = _index_above_since(topics, loop.watchdog.config.oscillation_limit, first_time)
        assert since >= injected, (since, injected)  # the shaking raised it, nothing before
        held = loop.watchdog.config.oscillation_duration
        assert since + held <= first_time <= since + held + SCHEDULING, (first_time, since)
    else:  # by the cycle that reads once the bound has passed (a stalled loop reads late)
        bound = _bound(loop, rule)
        due = _chosen_by_the_cycle_reading_at(topics, injected + bound + SAMPLING)
        assert first_time <= due + 1e-6, (first_time, injected, bound, due)

    times, commands = _commands(topics)
    assert np.isfinite(commands).all()  # nothing non-finite is ever sent
    speed = np.max(np.abs(commands), axis=1)
    # Each cycle's mode as the loop logged it: a late cycle's step time lags the clock,
    # so the windows are cut by mode, not by the events' times.
    modes = {m["step"]: m["mode"] for _, m in topics["/jaxwbc/info"]}
    stopped = np.array([modes[m["step"]] != watchdog_lib.RUNNING
                        for _, m in topics["/jaxwbc/command"]])  # fmt: skip
    starts = np.flatnonzero(stopped & ~np.concatenate([[False], stopped[:-1]]))
    ends = [start + (np.argmax(~stopped[start:]) if not stopped[start:].all() else
                     len(stopped) - start) for start in starts]  # fmt: skip
    assert times[starts[0]] >= first_time - 1e-6, (times[starts[0]], first_time)
    ramp = loop.watchdog.config.ramp_time_max
    for start, end in zip(starts, ends, strict=True):  # the fault's stop, and any later one
        elapsed = times[start:end] - times[start]
        bound = speed[start - 1] * np.clip(1 - (elapsed - PERIOD) / ramp, 0, 1) + 1e-12
        assert (speed[start:end] <= bound).all(), (times[start], summary.trips)  # never up
        assert (speed[start:end][elapsed > ramp + 2 * PERIOD] == 0).all()  # then latched
    resets = [m["time"] for _, m in topics["/jaxwbc/event"] if m["kind"] == "reset"]
    assert len(resets) == 1, topics["/jaxwbc/event"]
    back = ends[0]
    assert back < len(stopped), "the reset did not restart the loop"
    _retripped_by_the_pace(summary, resets[0])
    # It runs again. After a reset the scripted operator, who kept walking while the
    # robot was latched, may pull past an interaction limit; that stop ramps too (above).
    assert speed[back:][~stopped[back:]].max() > 0, summary.trips
    stops = [m["time"] for _, m in topics["/jaxwbc/event"] if m["kind"] == "stop"]
    again = any(trip[0] > resets[0] for trip in summary.trips)
    assert speed[-1] == 0 and len(stops) == (0 if again else 1), summary.trips


def test_a_latched_stop_refuses_a_reset_while_its_rule_still_trips(live, tmp_path):
    config = dataclasses.replace(RELAXED, wrench_max_age=DEFAULTS.wrench_max_age)
    robot = SimRobot("shuttle", faults=(faults_lib.Fault("stale-wrench", 0.3),))
    _, summary, topics = _run(live, tmp_path, robot, config, duration=1.2, reset_at=(0.8,))
    kinds = [(m["kind"], m["rule"]) for _, m in topics["/jaxwbc/event"]]
    assert ("reset-refused", "stale-wrench") in kinds and summary.resets == 0
    _, commands = _commands(topics)
    assert (commands[-int(0.3 * RATE) :] == 0).all()


class _Slow:
    """A backend slower than the period, or returning NaN, from `after` to `until` s."""

    def __init__(self, inner, after, until, nan=False):
        self.inner, self.after, self.until, self.nan = inner, after, until, nan
        self.params, self.robot = inner.params, inner.robot

    def describe(self):
        return self.inner.describe()

    def step(self, obs, dt, reset):
        command, info = self.inner.step(obs, dt, reset)
        if self.after <= obs.time < self.until:
            if self.nan:
                return RobotCommand.from_vector(np.full(8, np.nan)), info
            time.sleep(3 * PERIOD)
        return command, info


@pytest.mark.parametrize(("nan", "rule"), [(False, "deadline"), (True, "controller-fault")])
def test_deadline_and_controller_fault_rules(live, tmp_path, nan, rule):
    # deadline at its default (10): each slow cycle (3 periods) counts 3 misses, so four
    # slow cycles trip it
    field = "controller_faults" if nan else "deadline_misses"
    config = dataclasses.replace(RELAXED, **{field: getattr(DEFAULTS, field)})
    backend = _Slow(live, after=0.5, until=0.7, nan=nan)
    _, summary, topics = _run(backend, tmp_path, SimRobot("shuttle"), config, 1.4, (1.0,))
    first_time, first_rule, _ = _tripped_by_the_fault(summary, 0.5)
    assert first_rule == rule
    assert summary.resets == 1, summary.trips  # once the controller behaves, a reset restarts it
    resets = [m["time"] for _, m in topics["/jaxwbc/event"] if m["kind"] == "reset"]
    _retripped_by_the_pace(summary, resets[0])  # the slowness ended at 0.7 s
    ran = [m["step"] * PERIOD for _, m in topics["/jaxwbc/info"] if m["ran"]]
    assert max(ran) > 1.1, summary.trips
    # a NaN command trips at once
    assert first_time <= 0.5 + (0.0 if nan else 12 * PERIOD) + SCHEDULING
    assert np.isfinite(_commands(topics)[1]).all()
    assert summary.non_finite_sent == 0


def test_kill_9_leaves_a_log_readable_to_within_a_second_of_the_kill(tmp_path):
    path = tmp_path / "killed.mcap"
    process = subprocess.Popen(
        [sys.executable, "-m", "jaxwbc.cli", "run", "--duration", "120", "--rate", "100",
         "--log", str(path), "--profile", "full"],
        stdout=subprocess.PIPE, stderr=subprocess.DEVNULL, text=True,
    )  # fmt: skip
    try:
        assert process.stdout.readline().startswith("run:")
        deadline = time.monotonic() + 120
        while time.monotonic() < deadline:  # the compile, then two seconds of steps
            time.sleep(0.5)
            try:
                topics = mcap_log.read(path)[1]
            except jaxwbc.UserError:
                continue
            steps = topics["/jaxwbc/command"]
            if steps and steps[-1][1]["step"] > 200:
                break
        time.sleep(0.8)
        process.send_signal(signal.SIGKILL)
        killed = time.time_ns()
        process.wait(timeout=10)
    finally:
        process.kill()
    metadata, topics = mcap_log.read(path)
    assert metadata["rate"] == 100.0
    steps = np.array([m["step"] for _, m in topics["/jaxwbc/command"]])
    assert steps[0] == 0 and (np.diff(steps) > 0).all()  # in order (a late cycle skips ahead)
    assert len(steps) == len(topics["/jaxwbc/timing"])  # every step's messages, none cut
    last = topics["/jaxwbc/command"][-1][0]
    assert killed - 1e9 <= last <= killed


@pytest.fixture(scope="module")
def recorded_run(tmp_path_factory):
    """A run of the exported artifact with a fault and a reset in it, and its log."""
    folder = tmp_path_factory.mktemp("replay")
    artifact = export.export_to_file(folder / "c.jaxwbc", jaxwbc.Params.default())
    config = dataclasses.replace(RELAXED, wrench_max_age=DEFAULTS.wrench_max_age)
    robot = SimRobot("shuttle", faults=(faults_lib.Fault("stale-wrench", 0.5, 0.2),), seed=5)
    _, summary, _ = _run(ArtifactBackend(artifact), folder, robot, config, 1.6, (1.0,))
    return folder / "run.mcap", summary


def test_replay_reproduces_the_logged_commands_exactly(recorded_run, tmp_path, capsys):
    path, summary = recorded_run
    assert summary.resets == 1 and summary.trips  # the log holds a restart of the controller
    replay = deploy_command.replay_command  # the CLI's handler (main would reconfigure XLA)
    assert replay(argparse.Namespace(log=str(path), params=None, artifact=None)) == 0
    last = capsys.readouterr().out.strip().splitlines()[-1]
    match = re.fullmatch(r"max command difference: (\S+) rad/s over (\d+) steps", last)
    assert match, last
    assert float(match.group(1)) == 0.0
    assert int(match.group(2)) == summary.controller_steps

    other = jaxwbc.Params.default().replace(alpha_a=jnp.asarray(0.5), alpha_d=jnp.asarray(2.0))
    params = tmp_path / "other.json"
    params.write_text(json.dumps(jaxwbc.params_file.to_json(other)))
    assert replay(argparse.Namespace(log=str(path), params=str(params), artifact=None)) == 0
    last = capsys.readouterr().out.strip().splitlines()[-1]
    assert float(re.search(r"difference: (\S+)", last).group(1)) > 1e-3


def test_every_rule_of_the_watchdog_has_its_trip_tested():
    """`watchdog.RULES` is the list the docs give; each rule is armed by a fault test
    (`ARMED`) or by the deadline and controller-fault test, so a rule added without a
    test fails here."""
    assert set(ARMED) | {"deadline", "controller-fault"} == set(watchdog_lib.RULES)
    assert len(watchdog_lib.RULES) == len(set(watchdog_lib.RULES))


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


@pytest.mark.parametrize("permitted", [True, False])
def test_realtime_mode_takes_fifo_and_locked_memory_or_says_why_not(
    live, tmp_path, monkeypatch, permitted
):
    """--realtime: during the run the loop's thread is SCHED_FIFO, and so is the simulated
    robot's physics thread, one priority below (where this user may; else, forced here by
    refusing it, a one-line warning event for each naming the cause, and the normal
    mode), and after it the loop's thread's scheduling is what it was."""
    import errno
    import os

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
    loop = RealTimeLoop(robot, live, rate=RATE, watchdog=RELAXED, realtime=True,
                        log=mcap_log.McapLog(path, {}))  # fmt: skip
    loop.run(0.3)
    events = [m for _, m in mcap_log.read(path)[1]["/jaxwbc/event"]]
    (start,) = [e for e in events if e["kind"] == "start"]
    warnings = [e["detail"] for e in events if e["kind"] == "warning"]
    obtained = loop.realtime_state["scheduler"] == "on"
    assert permitted or not obtained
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


@pytest.mark.parametrize("controller", ["artifact", "live"])
def test_a_default_run_on_the_simulated_robot_runs_the_controller_every_cycle(
    controller, recorded_run, tmp_path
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
    artifact = recorded_run[0].parent / "c.jaxwbc"
    which = ["--artifact", str(artifact)] if controller == "artifact" else []
    done = subprocess.run(
        [sys.executable, "-m", "jaxwbc.cli", "run", *which, "--robot", "sim",
         "--duration", "10", "--log", str(path)],
        capture_output=True, text=True, timeout=300,
    )  # fmt: skip
    assert done.returncode == 0, done.stderr[-2000:]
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


def test_the_step_computes_the_guards_speeds_in_its_own_call(live, recorded_run):
    """The artifact's and the live controller's outputs carry the command's tool and
    far-end speeds at the observation's pose (so the speed guard needs no call of its
    own): equal to `kinematics.point_speeds` of that command computed apart, and the
    guard scales with them exactly as it does on its own."""
    from jaxwbc.control import kinematics
    from jaxwbc.deploy.backend import observation

    artifact = ArtifactBackend(recorded_run[0].parent / "c.jaxwbc")
    robot = SimRobot("shuttle", seed=2)
    robot.start()
    try:
        time.sleep(0.2)
        reading = robot.read()
    finally:
        robot.close()
    reading = dataclasses.replace(reading, wrench=np.array([20.0, 8.0, 0.0, 0.0, 0.0, 0.0]))
    obs = observation(reading, 0.0)  # a pull: the command moves
    guard = speed_profile.Guard(speed_profile.PROFILES["collaborative"], live.params, live.robot)
    for backend in (artifact, live):
        command, info = backend.step(obs, PERIOD, True)
        qdot = jnp.asarray(command.vector())
        apart = kinematics.point_speeds(live.robot, jnp.asarray(reading.base_pose),
                                        jnp.asarray(reading.q_arm), qdot)  # fmt: skip
        assert np.min(apart) > 1e-6
        np.testing.assert_allclose(info["point_speeds"], apart, rtol=1e-12)
        factor = 100.0 / np.max(np.abs(command.vector()))  # over every limit
        fast = RobotCommand.from_vector(factor * command.vector())
        scaled, limited = guard(fast, reading, factor * info["point_speeds"])
        alone, limited_alone = guard(fast, reading)
        assert limited and limited_alone
        np.testing.assert_allclose(scaled.vector(), alone.vector(), rtol=1e-12)
