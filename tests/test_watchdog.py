"""The safety layer below the controller, on synthetic readings: the watchdog's rules,
the safe stop's ramp, the configuration's errors, and the speed guard against MuJoCo's
own velocities. The rules in real time on the simulated robot are in test_faults.py."""

from __future__ import annotations

import dataclasses
import math

import mujoco
import numpy as np
import pytest

import jaxwbc
from jaxwbc.deploy import faults as faults_lib
from jaxwbc.deploy import speed_profile
from jaxwbc.deploy import watchdog as watchdog_lib
from jaxwbc.deploy.interface import Reading, RobotCommand

PERIOD = 1.0 / 200.0


def _reading(force: float, stamp: float) -> Reading:
    return Reading(
        wrench=np.array([force, 0, 0, 0, 0, 0.0]), base_pose=np.zeros(3), q_arm=np.zeros(6),
        stamps=dict.fromkeys(("wrench", "base", "joints"), stamp), command_stamp=stamp,
        obstacles=np.zeros((1, 3)), obstacle_velocities=np.zeros((1, 3)),
        obstacle_mask=np.zeros(1, bool),
    )  # fmt: skip


@pytest.mark.parametrize(("fall_time", "trips"), [(0.0, True), (0.1, True), (0.6, False)])
def test_grip_lost_rule_on_a_release_and_on_a_slow_stop(fall_time, trips):
    """A steady 15 N pull that falls to zero in `fall_time` (linearly): a release trips
    within the window, a person slowing to a stop over 0.6 s does not."""
    period = 0.002
    watchdog = watchdog_lib.Watchdog(watchdog_lib.WatchdogConfig(), period)
    config = watchdog.config
    tripped_at = None
    for k in range(1000):
        t = k * period
        force = 15.0 * float(np.clip(1 - (t - 1.0) / fall_time, 0, 1)) if fall_time else (
            15.0 if t < 1.0 else 0.0)  # fmt: skip
        rules = [rule for rule, _ in watchdog.check(t, _reading(force, t))]
        if "grip-lost" in rules and tripped_at is None:
            tripped_at = t
    assert (tripped_at is not None) == trips
    if trips:  # the low-pass reaches grip_force_to after ln(15 / 2) time constants
        delay = fall_time + config.grip_filter * math.log(15.0 / config.grip_force_to)
        assert 1.0 < tripped_at <= 1.0 + delay + 2 * period


def test_grip_lost_judges_the_window_as_a_brute_force_maximum_does():
    """Random pulls and releases, irregular sample times: the rule trips exactly on the
    cycles where the low-passed force is below `grip_force_to` and its maximum over the
    last `grip_window` s (every sample, recomputed) above `grip_force_from`."""
    period = 0.002
    watchdog = watchdog_lib.Watchdog(watchdog_lib.WatchdogConfig(), period)
    c, alpha = watchdog.config, watchdog._alpha
    rng = np.random.default_rng(7)
    t, filtered, history, expected, got = 0.0, 0.0, [], [], []
    for level in rng.choice([0.0, 1.0, 12.0, 30.0], size=120):
        for _ in range(rng.integers(5, 80)):
            t += period * rng.uniform(0.5, 3.0)
            force = level + rng.normal(0.0, 1.0)
            filtered += alpha * (abs(force) - filtered)
            history.append((t, filtered))
            window = max(f for s, f in history if t - s <= c.grip_window)
            expected.append(filtered < c.grip_force_to and window > c.grip_force_from)
            rules = [rule for rule, _ in watchdog.check(t, _reading(force, t))]
            got.append("grip-lost" in rules)
    assert sum(expected) > 20 and got == expected  # it tripped, and on those cycles only


def test_safe_stop_ramps_linearly_to_zero_in_the_closed_form_time():
    config = watchdog_lib.WatchdogConfig(wheel_deceleration=10.0, joint_deceleration=2.0,
                                         ramp_time_max=0.5)  # fmt: skip
    stop = watchdog_lib.SafeStop(config)
    last = RobotCommand(np.array([4.0, -2.0]), np.array([0.3, 0, 0, 0, 0, -0.1]))
    stop.trip(1.0, last)
    assert stop.ramp_time == pytest.approx(max(4.0 / 10.0, 0.3 / 2.0))  # the wheels bound it
    for t in (1.0, 1.1, 1.3):
        np.testing.assert_allclose(stop.command(t).vector(), last.vector() * (1 - (t - 1.0) / 0.4))
    assert (stop.command(1.41).vector() == 0).all() and stop.mode == watchdog_lib.LATCHED
    assert (stop.command(5.0).vector() == 0).all()  # latched until reset
    fast = RobotCommand(np.array([40.0, 40.0]), np.zeros(6))
    stop.reset()
    stop.trip(0.0, fast)
    assert stop.ramp_time == 0.5  # the bound on the ramp's time wins over the deceleration


def test_the_supervisor_trips_ramps_latches_and_resets_only_when_it_may():
    """The loop's decisions, alone: a trip ramps from the last command sent (the energy
    the drives hold only falls: each command is the last one scaled by a factor that
    never rises), a rule is logged once per stop, the robot's own stop is called once at
    the latch, a reset is refused while ramping or while a rule trips, and after it the
    controller restarts from rest; the end of the run ramps as a trip does."""
    config = watchdog_lib.WatchdogConfig(wheel_deceleration=10.0, joint_deceleration=2.0,
                                         ramp_time_max=0.5)  # fmt: skip
    supervisor = watchdog_lib.Supervisor(config)
    last = RobotCommand(np.array([2.0, 1.0]), np.array([0.2, 0, 0, 0, 0, 0.0]))
    assert supervisor.running and supervisor.take_restart() and not supervisor.take_restart()
    stale = [("stale-wrench", "old")]
    assert supervisor.trip(1.0, stale, last) == (True, stale)
    assert supervisor.take_restart()  # the next step after the stop restarts from rest
    # while stopping: the same rule again is not news, a new one is
    both = [*stale, ("wrench-limit", "high")]
    assert supervisor.trip(1.1, both, last) == (False, [("wrench-limit", "high")])
    assert supervisor.reset(1.15, []) == [(1.15, "reset-refused", "", "still ramping to zero")]
    factors, stops = [], 0
    for t in np.arange(1.0, 1.5, 0.01):
        command, stop_robot = supervisor.stopping_command(float(t))
        u = command.vector()
        factors.append(float(u[0] / last.vector()[0]))
        np.testing.assert_allclose(u, factors[-1] * last.vector(), atol=1e-15)  # its direction
        stops += stop_robot
    assert np.all(np.diff(factors) <= 0) and factors[-1] == 0 and factors[0] <= 1
    assert stops == 1 and supervisor.mode == watchdog_lib.LATCHED
    refused = supervisor.reset(2.0, stale)
    assert refused == [(2.0, "reset-refused", "stale-wrench", "rules still trip")]
    assert supervisor.reset(2.1, [])[0][1] == "reset" and supervisor.running
    assert supervisor.trip(2.2, stale, last) == (True, stale)  # logged again: a new stop
    assert supervisor.reset(2.3, [])[0][1] == "reset-refused"  # still ramping
    for t in (2.2, 2.5, 2.8):
        supervisor.stopping_command(t)
    assert supervisor.reset(3.0, [])[0][1] == "reset"
    # the end of the run: one ramp, no reset, over once latched
    assert supervisor.end(4.0, last) == [(4.0, "stop", "", "the end of the run: ramping to zero")]
    assert supervisor.end(4.1, last) == [] and not supervisor.finished(4.1, PERIOD)
    assert supervisor.stopping_command(4.5)[1]  # latched: the robot's own stop, as at a trip
    assert supervisor.finished(4.5, PERIOD) and not supervisor.stopping_command(4.6)[1]
    assert supervisor.reset(4.6, []) == [(4.6, "reset-refused", "", "the run is ending")]
    # an end that comes while latched is over at once
    latched = watchdog_lib.Supervisor(config)
    latched.trip(0.0, stale, RobotCommand.zero())  # nothing moving: latched at once
    assert latched.mode == watchdog_lib.LATCHED and latched.end(0.1, last) == []
    assert latched.finished(0.1, PERIOD)


def test_watchdog_config_errors_name_the_field():
    with pytest.raises(jaxwbc.ConfigError, match=r"watchdog.force_limt=1: unknown key"):
        watchdog_lib.WatchdogConfig.from_dict({"force_limt": 1})
    with pytest.raises(jaxwbc.ConfigError, match=r"watchdog.comm_timeout=-1: must be a finite"):
        watchdog_lib.WatchdogConfig.from_dict({"comm_timeout": -1})
    with pytest.raises(jaxwbc.ConfigError, match=r"--inject='stale@1'"):
        faults_lib.parse("stale@1")
    assert faults_lib.parse("comm-loss@1.5+0.25") == faults_lib.Fault("comm-loss", 1.5, 0.25)


def test_a_stall_the_deadline_rule_passes_does_not_make_a_sensor_stale():
    """At 500 Hz a stall of the machine ages every sample by its length. The deadline
    rule lets a stall of fewer than `STALL_PERIODS` periods pass, and so do the sensor
    ages, derived from a robot whose samples are at most 1 ms old (3x that would be
    3 ms); a frozen sensor, older than that, trips."""
    period = 0.002
    stall = watchdog_lib.STALL_PERIODS * period
    config = watchdog_lib.WatchdogConfig()
    assert config.deadline_misses == watchdog_lib.STALL_PERIODS
    for derived in (False, True):
        watchdog = watchdog_lib.Watchdog(config, period)
        if derived:
            watchdog.derive_age_bounds(dict.fromkeys(("wrench", "joints", "base"), 1e-3), 3.0)
        assert watchdog.age_bounds() == dict.fromkeys(("wrench", "joints", "base"), stall)
        now = 10.0
        watchdog.note_send(now - 0.9 * stall, True)
        watchdog.note_cycle(missed=True, periods_lost=watchdog_lib.STALL_PERIODS - 2)
        assert watchdog.check(now, _reading(5.0, now - 0.9 * stall)) == []
        stale = [rule for rule, _ in watchdog.check(now, _reading(5.0, now - 1.1 * stall))]
        assert stale == ["stale-wrench", "stale-joints", "stale-base"]
    # a robot whose samples are older sets the bounds (3x its oldest)
    watchdog = watchdog_lib.Watchdog(config, period)
    watchdog.derive_age_bounds({"wrench": 0.002, "joints": 0.01, "base": 0.05}, 3.0)
    assert watchdog.age_bounds() == pytest.approx({"wrench": stall, "joints": 0.03, "base": 0.15})


def test_oscillation_rule_times_the_stretch_above_the_limit():
    config = watchdog_lib.WatchdogConfig()
    watchdog = watchdog_lib.Watchdog(config, PERIOD)
    above = config.oscillation_limit * 1.01

    def stretch(index, seconds, start):
        for k in range(round(seconds / PERIOD) + 1):
            watchdog.note_controller(False, start + k * PERIOD, index)
        return [rule for rule, _ in watchdog.check(start + seconds, None)]

    assert stretch(above, config.oscillation_duration - 2 * PERIOD, 0.0) == []
    assert stretch(config.oscillation_limit, PERIOD, 10.0) == []  # at the limit: calm again
    assert stretch(above, config.oscillation_duration - 2 * PERIOD, 20.0) == []
    assert stretch(above, config.oscillation_duration, 30.0) == ["oscillation"]
    watchdog.clear_counts()  # a trip restarts the clock
    assert [rule for rule, _ in watchdog.check(40.0, None)] == []


def test_speed_profile_lowers_the_box_and_the_guard_meets_every_limit(posed_model):
    params, robot = jaxwbc.Params.default(), jaxwbc.Robot.mir100_ur10e()
    profile = speed_profile.PROFILES["collaborative"]
    limits = profile.limits(params, robot)
    np.testing.assert_allclose(limits[:2], 0.6 / 0.0625)
    np.testing.assert_allclose(limits[2:], 1.0)
    np.testing.assert_allclose(profile.params(params, robot).get("joint_speed_max"), 1.0)
    guard = speed_profile.Guard(profile, params, robot)
    # the wheels at twice their limit, straight ahead: scaled by 2, direction kept
    straight = RobotCommand(np.array([19.2, 19.2]), np.zeros(6))
    guarded, limited = guard(straight, None)
    assert limited
    np.testing.assert_allclose(guarded.vector(), straight.vector() / 2)
    # wheels within their limit can still spin the base: the yaw rate bounds that
    spin = RobotCommand(np.array([-9.0, 9.0]), np.zeros(6))
    guarded, limited = guard(spin, None)
    yaw = 0.0625 * (guarded.wheel_speeds[1] - guarded.wheel_speeds[0]) / 0.4452
    assert limited and yaw == pytest.approx(0.5)
    # the far end's speed, against MuJoCo's own velocity of the plank_end site
    reading = _reading(0.0, 0.0)
    q = np.asarray(robot.q_home)
    reading = dataclasses.replace(reading, q_arm=q)
    arm = RobotCommand(np.zeros(2), np.array([0.9, 0, 0, 0, 0, 0]))  # within every joint limit
    guarded, limited = guard(arm, reading)
    model, data = posed_model(np.zeros(3), q)
    data.qvel[3:9] = guarded.joint_speeds
    mujoco.mj_forward(model, data)
    velocity = np.zeros(6)
    mujoco.mj_objectVelocity(model, data, mujoco.mjtObj.mjOBJ_SITE, model.site("plank_end").id,
                             velocity, 0)  # fmt: skip
    assert limited and np.linalg.norm(velocity[3:]) == pytest.approx(1.2, rel=1e-9)
    assert guard(guarded, reading) == (guarded, False)
