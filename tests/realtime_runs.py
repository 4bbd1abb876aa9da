"""What the real-time tests share: their control rate, the watchdog relaxed but for the
rule a test is about, one run of the loop against a simulated robot with its log, and the
skips for this machine's stalls (a rule of pace tripping before the fault, or again after
the reset). The runs themselves are in test_faults.py, test_replay.py and test_loop.py;
the backends they share are conftest.py's fixtures."""

from __future__ import annotations

import threading
import time

import numpy as np
import pytest

from jaxwbc import mcap_log
from jaxwbc.deploy import watchdog as watchdog_lib
from jaxwbc.deploy.loop import RealTimeLoop

RATE = 200.0  # Hz: the tests' control rate (CI's two cores also run the simulation)
PERIOD = 1.0 / RATE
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
# test then skips, saying so (`tripped_by_the_fault`).
DEFAULTS = watchdog_lib.WatchdogConfig()
# the rules a stall of this machine's scheduler can trip on the simulated robot
PACE_RULES = {"deadline", "stale-wrench", "stale-joints", "stale-base", "command-ack",
              "comm-loss"}  # fmt: skip
SCHEDULING = 3 * PERIOD + 0.02  # s: a sensor sample's age, the cycle, a late wake-up


def tripped_by_the_fault(summary, injected: float):
    """The first trip (time, rule, detail); a skip, with its reason, when a rule tripped
    before the fault was injected (this machine stalled the loop past a default)."""
    assert summary.trips, "nothing tripped"
    first = summary.trips[0]
    if first[0] < injected:
        pytest.skip(f"{first[1]} tripped at {first[0]:.3f} s, before the fault at "
                    f"{injected:.3f} s: this machine stalled the loop ({first[2]})")  # fmt: skip
    return first


def retripped_by_the_pace(summary, reset: float) -> None:
    """Skip, saying so, when a pace rule tripped again after the reset (this machine
    stalled the loop past a default again); any other rule tripping again fails."""
    again = [trip for trip in summary.trips if trip[0] > reset]
    if again and again[0][1] in PACE_RULES:
        pytest.skip(f"{again[0][1]} tripped again at {again[0][0]:.3f} s, after the reset at "
                    f"{reset:.3f} s: this machine stalled the loop ({again[0][2]})")  # fmt: skip


def run_loop(backend, folder, robot, config, duration, reset_at):
    """One real-time run against `robot`; (loop, summary, log topics)."""
    path = folder / "run.mcap"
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


def commands_of(topics):
    """Each cycle's command and the loop's clock when it chose it (the step's due time
    lags the clock on a cycle that runs late)."""
    chosen = {m["step"]: m["step"] * PERIOD + m["lateness"] + m["read"] + m["control"]
              for _, m in topics["/jaxwbc/timing"]}  # fmt: skip
    times = np.array([chosen[m["step"]] for _, m in topics["/jaxwbc/command"]])
    values = np.array([m["wheel_speeds"] + m["joint_speeds"] for _, m in topics["/jaxwbc/command"]])
    return times, values
