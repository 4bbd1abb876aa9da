"""The watchdog's rules in real time: each fault injected into the simulated robot trips
its rule at its default threshold within the rule's bound, the command ramps to zero and
stays there until a reset, and a reset is refused while the rule still trips. The rules'
logic on synthetic readings is test_watchdog.py."""

from __future__ import annotations

import dataclasses
import time

import numpy as np
import pytest
from realtime_runs import (
    DEFAULTS,
    PERIOD,
    RATE,
    RELAXED,
    SCHEDULING,
    commands_of,
    retripped_by_the_pace,
    run_loop,
    tripped_by_the_fault,
)  # fmt: skip

from jaxwbc.control import oscillation
from jaxwbc.deploy import faults as faults_lib
from jaxwbc.deploy import watchdog as watchdog_lib
from jaxwbc.deploy.interface import RobotCommand
from jaxwbc.deploy.sim_robot import SimRobot

pytestmark = pytest.mark.slow  # real time: `pytest -m "not slow"` leaves it out

FAULT_AT, FAULT_FOR, RESET_AT, DURATION = 0.8, 0.6, 1.8, 2.4  # s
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


# The shaking must outlast the oscillation rule's duration and the index's rise (0.33 s
# here, 0.54 s on CI's machine), and the reset comes after it: (fault duration, reset,
# run duration) s
_OSCILLATION = DEFAULTS.oscillation_duration + oscillation.WINDOW
SHAKING = (_OSCILLATION + 0.5, FAULT_AT + _OSCILLATION + 0.8)
SHAKING = (*SHAKING, SHAKING[1] + 0.6)
SAMPLING = 2 * PERIOD + 0.01  # s: a faulted sample reaching the loop's reading


def _chosen_by_the_cycle_reading_at(topics, instant: float) -> float:
    """The loop's clock when the first cycle that read at or after `instant` chose its
    command (the instant a trip of that cycle is stamped with)."""
    for _, m in topics["/jaxwbc/timing"]:
        read = m["step"] * PERIOD + m["lateness"] + m["read"]
        if read >= instant:
            return read + m["control"]
    raise AssertionError(f"no cycle read after {instant:.3f} s")


@pytest.mark.parametrize("kind", REAL_TIME_KINDS)
def test_each_fault_trips_its_rule_ramps_to_zero_and_latches_until_reset(live, tmp_path, kind):
    rule = faults_lib.RULE[kind]
    config = dataclasses.replace(RELAXED, **{f: getattr(DEFAULTS, f) for f in ARMED[rule]})
    # a 0.1 s spike: one at its default 20 ms could fall between two cycles of a busy core
    timing = {"wrench-spike": (0.1, RESET_AT, DURATION), "shaking": SHAKING}
    fault_for, reset_at, duration = timing.get(kind, (FAULT_FOR, RESET_AT, DURATION))
    fault = faults_lib.Fault(kind, FAULT_AT, fault_for)
    robot = SimRobot("shuttle", faults=(fault,), seed=3)
    loop, summary, topics = run_loop(live, tmp_path, robot, config, duration, (reset_at,))

    injected = robot.origin + FAULT_AT - loop._t0  # on the loop's clock
    first_time, first_rule, _ = tripped_by_the_fault(summary, injected)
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

    times, commands = commands_of(topics)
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
    retripped_by_the_pace(summary, resets[0])
    # It runs again. After a reset the scripted operator, who kept walking while the
    # robot was latched, may pull past an interaction limit; that stop ramps too (above).
    assert speed[back:][~stopped[back:]].max() > 0, summary.trips
    stops = [m["time"] for _, m in topics["/jaxwbc/event"] if m["kind"] == "stop"]
    again = any(trip[0] > resets[0] for trip in summary.trips)
    assert speed[-1] == 0 and len(stops) == (0 if again else 1), summary.trips


def test_a_latched_stop_refuses_a_reset_while_its_rule_still_trips(live, tmp_path):
    config = dataclasses.replace(RELAXED, wrench_max_age=DEFAULTS.wrench_max_age)
    robot = SimRobot("shuttle", faults=(faults_lib.Fault("stale-wrench", 0.3),))
    _, summary, topics = run_loop(live, tmp_path, robot, config, duration=1.2, reset_at=(0.8,))
    kinds = [(m["kind"], m["rule"]) for _, m in topics["/jaxwbc/event"]]
    assert ("reset-refused", "stale-wrench") in kinds and summary.resets == 0
    _, commands = commands_of(topics)
    assert (commands[-int(0.3 * RATE) :] == 0).all()


class _Slow:
    """A backend slower than the period, or returning NaN, from `after` to `until` s."""

    def __init__(self, inner, after, until, nan=False):
        self.inner, self.after, self.until, self.nan = inner, after, until, nan
        self.params, self.geometry = inner.params, inner.geometry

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
    _, summary, topics = run_loop(backend, tmp_path, SimRobot("shuttle"), config, 1.4, (1.0,))
    first_time, first_rule, _ = tripped_by_the_fault(summary, 0.5)
    assert first_rule == rule
    assert summary.resets == 1, summary.trips  # once the controller behaves, a reset restarts it
    resets = [m["time"] for _, m in topics["/jaxwbc/event"] if m["kind"] == "reset"]
    retripped_by_the_pace(summary, resets[0])  # the slowness ended at 0.7 s
    ran = [m["step"] * PERIOD for _, m in topics["/jaxwbc/info"] if m["ran"]]
    assert max(ran) > 1.1, summary.trips
    # a NaN command trips at once
    assert first_time <= 0.5 + (0.0 if nan else 12 * PERIOD) + SCHEDULING
    assert np.isfinite(commands_of(topics)[1]).all()
    assert summary.non_finite_sent == 0


def test_every_rule_of_the_watchdog_has_its_trip_tested():
    """`watchdog.RULES` is the list the docs give; each rule is armed by a fault test
    (`ARMED`) or by the deadline and controller-fault test, so a rule added without a
    test fails here."""
    assert set(ARMED) | {"deadline", "controller-fault"} == set(watchdog_lib.RULES)
    assert len(watchdog_lib.RULES) == len(set(watchdog_lib.RULES))
