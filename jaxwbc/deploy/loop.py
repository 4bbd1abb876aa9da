"""The real-time loop of `jaxwbc run`: read, check, control, send, log, once a period.

Scheduling is by `time.perf_counter()`: cycle k is due at t0 + k / rate; the loop
sleeps until `SPIN` before it, then spins to it, as ur_rtde's `waitPeriod` does. A
cycle that starts more than a whole period late skips to the next due time (each
skipped period counts as a miss). With `pin` the loop's thread is pinned to that core
(`os.sched_setaffinity` on its thread id) and, after the warm-up, XLA's threads (which
its step waits for) join it there and the processes the run started (the simulated
robot, the log's writer) move to the other cores (`deploy.realtime.keep_core`); the
core being the loop's, it spins there the whole period instead of sleeping (not under
SCHED_FIFO, see `SPIN`). With `realtime`,
after the compile, the loop's thread takes SCHED_FIFO priority and the process's memory
is locked (`deploy.realtime`); where the user may not, a one-line `warning` event says
which and the loop runs in the normal mode. All are undone when the run ends.

One cycle:

    reading = robot.read()              (CommunicationError: no reading this cycle)
    running: command, info = controller.step(obs, dt, reset)
    trips = watchdog.check(now, reading, info's reading checks)
    running, no trip: command = speed_profile.guard(command, info's point speeds)
    a trip, ramping / latched: the step's command is dropped; SafeStop's ramp, then zeros
    robot.send(command)
    the cycle's `CycleRecord` to the log, as one ring row (`deploy.cycle_record`)

The step runs before the watchdog decides, because its one compiled call also computes
the reading's numeric checks (finite, the wrench's norms: `control.live.reading_checks`)
and the command's point speeds; a command is still sent only from a cycle where no rule
tripped. A step that ran on a cycle that trips is dropped, not
logged as run: the trip restarts the controller from rest at its next step, so neither
the controller's state nor `jaxwbc replay` keeps anything of it.

`dt` given to the controller is the nominal period, not the measured one: the
controller's discretisation is fixed, and timing trouble is the deadline rule's job. A
read that fails holds the last command until the `comm-loss` rule trips. A
non-finite controller output is never sent: it trips `controller-fault` at once and the
ramp starts from the last command that was sent.
"""

from __future__ import annotations

import collections
import dataclasses
import gc
import math
import os
import sys
import threading
import time

import numpy as np

from jaxwbc.deploy import backend as backend_lib
from jaxwbc.deploy import cycle_record
from jaxwbc.deploy import realtime as realtime_lib
from jaxwbc.deploy import speed_profile as profile_lib
from jaxwbc.deploy import watchdog as watchdog_lib
from jaxwbc.deploy.interface import (
    SENSORS,
    CommunicationError,
    Reading,
    RobotCommand,
    RobotInterface,
)
from jaxwbc.errors import ConfigError


def check_timing(*, rate: float | None = None, duration: float | None = None,
                 pin: int | None = None) -> None:  # fmt: skip
    """The loop's timing arguments, or a one-line error naming the option (`jaxwbc run`
    checks them before anything heavy; a `RealTimeLoop` made in Python, when made)."""
    for name, value in (("--rate", rate), ("--duration", duration)):
        if value is not None and not (math.isfinite(value) and value > 0):
            raise ConfigError(name, value, "must be a finite number > 0")
    if pin is not None and pin not in os.sched_getaffinity(0):
        cores = sorted(os.sched_getaffinity(0))
        raise ConfigError("--pin", pin, f"must be one of this process's cores {cores}")


HISTORY = 100_000  # cycles whose timings a summary keeps (200 s at 500 Hz)
WARM_UP_STEPS = 50  # controller calls before the clock starts
AGE_SAMPLING = 0.5  # s: how long the warm-up watches the sensors' ages
AGE_MARGIN = 3.0  # default sensor-age bound / the oldest sample of the warm-up
STEP_SHARE = 0.5  # of the period: a step slower than this (median) cannot hold the rate:
#   the read, the guard, the send and the scheduler's jitter need the rest (measured on
#   two cores: a 0.5-0.7 ms step held 500 Hz with 0.3-2% of the periods missed)
SPIN = 3e-4  # s: the loop sleeps until this long before a cycle is due, then spins: a
#   sleep here overshoots by 0.1-1.8 ms (measured, p50-p99); the simulated robot runs in
#   its own process, so the spin takes nothing from it. Pinned (a core of its own) and
#   not under SCHED_FIFO, the loop spins the whole period instead: on this two-core
#   virtual machine a sleeping core woke up to 3.8 ms late now and then (the cycle then
#   misses), a spinning one at most 1.6 ms (`benchmarks/loop_timing.py`, docs/robot.md)


@dataclasses.dataclass
class RunSummary:
    steps: int = 0
    controller_steps: int = 0
    missed: int = 0  # late cycles and whole periods skipped
    skipped: int = 0  # whole periods skipped after a stall
    trips: list = dataclasses.field(default_factory=list)  # (time s, rule, detail)
    resets: int = 0
    speed_limited: int = 0
    non_finite_sent: int = 0
    # s, step + I/O and wake-up lateness of the last HISTORY cycles (the log has them all)
    work: collections.deque = dataclasses.field(
        default_factory=lambda: collections.deque(maxlen=HISTORY)
    )
    lateness: collections.deque = dataclasses.field(
        default_factory=lambda: collections.deque(maxlen=HISTORY)
    )


class RealTimeLoop:
    """Runs `backend` against `robot` at `rate` Hz (see the module docstring).

    `request_reset()` and `request_stop()` may be called from any thread (or a signal
    handler): they take effect at the next cycle.
    """

    def __init__(
        self,
        robot: RobotInterface,
        backend: backend_lib.Backend,
        *,
        rate: float = 500.0,
        watchdog: watchdog_lib.WatchdogConfig | None = None,
        profile: profile_lib.SpeedProfile | None = None,
        log=None,
        pin: int | None = None,
        realtime: bool = False,
    ):
        check_timing(rate=rate, pin=pin)
        self.robot, self.backend, self.log = robot, backend, log
        self.period = 1.0 / rate
        self.watchdog = watchdog_lib.Watchdog(
            watchdog or watchdog_lib.WatchdogConfig(), self.period
        )
        self.supervisor = watchdog_lib.Supervisor(self.watchdog.config)
        self.profile = profile or profile_lib.PROFILES["collaborative"]
        self.guard = profile_lib.Guard(self.profile, backend.params, backend.geometry)
        self._last_reading = None
        self.pin = pin
        self.realtime = realtime
        self.realtime_state: dict = {}  # what --realtime obtained ("scheduler", "memory")
        self._reset_requested = threading.Event()
        self._stop_requested = threading.Event()
        self.summary = RunSummary()
        self._stale_at_start = False
        self.startup: dict = {}
        self.pinned = ""  # with `pin`: what was moved off the loop's core
        self.spins = False  # whether the loop spins between cycles instead of sleeping
        self.startup_warning: str | None = None
        self.on_start = lambda: None  # called after the warm-up, before the clock starts
        self._t0: float | None = None
        self._last_sent = RobotCommand.zero()
        self._warm_info = self._warm_reading = None  # the log's format is made from them
        self._format: cycle_record.CycleFormat | None = None  # the log's rows, once started
        self._row_kind: int | None = None
        self._clock: cycle_record.Clock | None = None

    def request_reset(self) -> None:
        self._reset_requested.set()

    def request_stop(self) -> None:
        self._stop_requested.set()

    # ------------------------------------------------------------------------------

    def run(self, duration: float | None = None) -> RunSummary:
        """Run until `duration` s have passed or `request_stop` (Ctrl-C, SIGTERM in `jaxwbc
        run`); then ramp to zero as after a trip, and stop the robot. Whatever fails, the
        robot is stopped and closed and the log finished."""
        check_timing(duration=duration)
        switch = sys.getswitchinterval()
        undo = unpin = lambda: None  # the real-time mode's and the pin's undo, once done
        cores = os.sched_getaffinity(0)  # the run's, given back to the loop's thread after
        try:
            sys.setswitchinterval(1e-4)  # a background thread hands the GIL back within 0.1 ms
            self.robot.start()  # before the pin: the threads it starts keep the run's cores
            if self.pin is not None:
                os.sched_setaffinity(threading.get_native_id(), {self.pin})
            compiled = self._warm_up()  # s, reported in the start event
            if self.pin is not None:  # after the robot, the log and the compile have started
                self.pinned, unpin = realtime_lib.keep_core(self.pin, cores)
            if self.realtime:
                undo = realtime_lib.enter(self.realtime_state)
                if getattr(self.robot, "priority", None) is not None:  # the simulated robot's
                    self.realtime_state["robot's scheduler"] = self.robot.priority_state
            self.on_start()
            self._loop(duration, compiled)
        finally:
            self._shutdown()
            undo()
            unpin()
            os.sched_setaffinity(threading.get_native_id(), cores)
            sys.setswitchinterval(switch)
            gc.unfreeze()
        return self.summary

    def _loop(self, duration: float | None, compiled: float) -> None:
        self._t0 = time.perf_counter()
        self._clock = cycle_record.Clock(self._t0, time.time_ns(), self.period)
        self._start_rows()
        self.watchdog.start(self._t0)
        ages = self.watchdog.age_bounds().items()
        bounds = ", ".join(f"{s} {watchdog_lib._ms(b)}" for s, b in ages)
        step = self.startup["step_median"]
        detail = (f"rate {1 / self.period:g} Hz, profile {self.profile.name}, "
                  f"controller compiled in {compiled:.2f} s, step {1e6 * step:.0f} us, "
                  f"sensor-age bounds {bounds}")  # fmt: skip
        # A loop with a core of its own, at normal priority, spins the whole period on it.
        # Not under SCHED_FIFO: a real-time thread that never sleeps starves the kernel's
        # own threads on its core and is throttled by it (sched_rt_runtime_us).
        self.spins = self.pin is not None and self.realtime_state.get("scheduler") != "on"
        if self.pinned:
            detail += f", {self.pinned}"
        detail += (", waits spinning" if self.spins
                   else f", waits sleeping, then spinning the last {1e3 * SPIN:g} ms")  # fmt: skip
        if self._stale_at_start:
            detail += ", sensors still stale after 2 s"
        if self.startup_warning:
            self._event(self._t0, "warning", "", self.startup_warning)
        for what, obtained in self.realtime_state.items():
            if obtained != "on":
                self._event(self._t0, "warning", "", f"--realtime: {what}: {obtained}")
        if self.realtime:
            detail += ", real-time mode: " + ", ".join(
                f"{what} {'on' if obtained == 'on' else 'off'}"
                for what, obtained in self.realtime_state.items()
            )
        self._event(self._t0, "start", "", detail)
        spin = self.period if self.spins else SPIN
        k = 0
        while True:
            due = self._t0 + k * self.period
            if self._stop_requested.is_set() or (
                duration is not None and due - self._t0 >= duration
            ):
                self._events(self.supervisor.end(due, self._last_sent))
            if self.supervisor.finished(due, self.period):
                return
            delay = due - time.perf_counter()
            if delay > spin:
                time.sleep(delay - spin)
            while time.perf_counter() < due:  # the sleep's overshoot, spun off
                pass
            missed = self._cycle(k, due)
            k += 1
            behind = max(0, math.floor((time.perf_counter() - self._t0) / self.period) - k)
            self.watchdog.note_cycle(missed, behind)
            if behind:  # whole periods lost: skip to the next due time, each one a miss
                self.summary.missed += behind
                self.summary.skipped += behind
                k += behind

    def _warm_up(self) -> float:
        """Compile the controller before the clock starts, and measure what this machine
        and the robot deliver (s taken to compile).

        The controller runs `WARM_UP_STEPS` times on the first reading (commands not
        sent; the first cycle restarts it anyway): every compiled variant of the call is
        built, and the steps after the first time the step on this machine. Then the
        sensors are read until every one is fresh by half its bound (at most 2 s), then
        for `AGE_SAMPLING` s more: the sensor-age bounds left at their default (`None`)
        become `AGE_MARGIN` times the oldest sample seen, and never less than 3
        periods, so that the rules judge a sensor by the pace its robot keeps, not a
        guess. `self.startup` keeps the figures; `startup_warning` says in one line when
        the step cannot hold the rate.
        """
        reading = self._read_within(5.0)
        obs = backend_lib.observation(reading, 0.0)
        times = []
        for k in range(WARM_UP_STEPS):
            began = time.perf_counter()
            command, self._warm_info = self.backend.step(obs, self.period, k == 0)
            self.guard(command, reading)  # its Cartesian speeds compile too
            times.append(time.perf_counter() - began)
        compiled = times[0]
        # a full collection after the compile takes long enough (and holds the GIL) to
        # starve a simulated robot: before the age sampling, not after it; what exists
        # now is then never scanned again (shorter collector pauses during the run)
        gc.collect()
        gc.freeze()
        ages = dict.fromkeys(SENSORS, 0.0)
        waited, fresh_since = time.perf_counter(), None
        while True:
            reading = self._read_within(1.0)
            now = time.perf_counter()
            bounds = self.watchdog.age_bounds().items()
            fresh = all(now - reading.stamps[s] < b / 2 for s, b in bounds)
            if fresh_since is None and fresh:
                fresh_since = now  # the ages the robot keeps are sampled from here on
            if fresh_since is not None:
                for sensor in ages:
                    ages[sensor] = max(ages[sensor], now - reading.stamps[sensor])
                if now - fresh_since >= AGE_SAMPLING:
                    break
            if now - waited > 2.0 + AGE_SAMPLING:
                break
            time.sleep(self.period)
        self._stale_at_start = fresh_since is None  # reported in the start event
        self._warm_reading = reading  # the shapes the log's rows are made for
        if fresh_since is not None:
            self.watchdog.derive_age_bounds(ages, AGE_MARGIN)
        # the first calls after the compile still fill caches: the last half is the step
        step = float(np.median(times[WARM_UP_STEPS // 2 :]))
        self.startup = {"compile": compiled, "step_median": step, "step_times": times,
                        "sensor_ages_max": ages,
                        "age_bounds": self.watchdog.age_bounds()}  # fmt: skip
        if step > STEP_SHARE * self.period:
            self.startup_warning = (
                f"this machine steps the controller in {1e6 * step:.0f} us (median of the "
                f"warm-up), more than {STEP_SHARE:.0%} of the {1e6 * self.period:.0f} us "
                "period: this machine cannot hold the rate and the deadline rule will trip; "
                "lower --rate"
            )
        return compiled

    def _read_within(self, seconds: float):
        began = time.perf_counter()
        while True:
            try:
                return self.robot.read()
            except CommunicationError:
                if time.perf_counter() - began > seconds:
                    raise
                time.sleep(self.period)

    def _cycle(self, k: int, due: float) -> bool:
        """One cycle; True when its step + I/O ended past the period (a miss)."""
        wake = time.perf_counter()
        try:
            reading = self.robot.read()
        except CommunicationError:
            reading = None
        self.watchdog.note_read(wake, reading is not None)
        if reading is not None:
            self._last_reading = reading
        t_read = time.perf_counter()
        for stamp, text in self.robot.events():
            self._event(stamp, "fault", "", text)
        # the step first, where it may run: its call computes the reading's numeric checks
        # too; its command is dropped below if any rule trips
        controller_command = info = None
        ran = reset = False
        if self.supervisor.running and reading is not None:
            controller_command, info, reset = self._step(reading, t_read)
            ran = True
        checks = info.get_slice("reading_checks") if ran else None
        trips = self.watchdog.check(t_read, reading, checks)
        if self._reset_requested.is_set():
            self._reset_requested.clear()
            events = self.supervisor.reset(t_read, trips)
            self.summary.resets += sum(kind == "reset" for _, kind, _, _ in events)
            self._events(events)
            if self.supervisor.running and not ran and not trips and reading is not None:
                controller_command, info, reset = self._step(reading, t_read)  # reset just now
                ran = True
        limited = False
        if trips:  # the step's command, if it ran, is not sent
            controller_command = info = None
            ran = reset = False
        elif self.supervisor.running and reading is None:
            controller_command = self._last_sent  # a read failed: hold until comm-loss trips
        elif ran:
            finite = bool(np.isfinite(controller_command.vector()).all())
            self.watchdog.note_controller(
                bool(info.scalar("fault", 0.0)) or not finite, t_read,
                info.scalar("oscillation_index", 0.0),
            )  # fmt: skip
            if not finite:
                trips = [("controller-fault", "non-finite command from the controller")]
        t_control = time.perf_counter()
        if trips:
            self._trip(t_control, trips)
        if self.supervisor.running:
            # the step's own speeds where it ran (one call a cycle); a held command's anew
            speeds = info.get_slice("point_speeds") if ran else None
            command, limited = self.guard(controller_command, reading or self._last_reading,
                                          speeds)  # fmt: skip
            self.summary.speed_limited += limited
        else:
            command, stop_robot = self.supervisor.stopping_command(t_control)
            if stop_robot:
                self._robot_stop()
        if not np.isfinite(command.vector()).all():  # cannot happen; counted if it did
            self.summary.non_finite_sent += 1
            command = RobotCommand.zero()
        stamp = time.perf_counter()
        try:
            self.robot.send(command, stamp)
            sent = True
        except CommunicationError:
            sent = False
        self.watchdog.note_send(stamp, sent)
        self._last_sent = command
        t_sent = time.perf_counter()
        missed = t_sent > due + self.period
        self.summary.steps += 1
        self.summary.controller_steps += ran
        self.summary.missed += missed
        self.summary.work.append(t_sent - wake)
        self.summary.lateness.append(wake - due)
        if self.log is not None:
            self._log(cycle_record.CycleRecord(
                k, due, reading, command, controller_command, info, ran, reset, limited,
                self.supervisor.mode, wake, t_read, t_control, t_sent, missed))  # fmt: skip
        return missed

    def _step(self, reading: Reading, t_read: float):
        """(command, info, whether it restarted the controller) of one controller step."""
        obs = backend_lib.observation(reading, t_read - self._t0)
        reset = self.supervisor.take_restart()
        command, info = self.backend.step(obs, self.period, reset)
        if isinstance(info, dict):  # a backend of one's own
            info = backend_lib.StepInfo.of(info)
        return command, info, reset

    def _trip(self, now: float, trips) -> None:
        stopped_now, logged = self.supervisor.trip(now, trips, self._last_sent)
        if stopped_now:
            self.watchdog.clear_counts()
        for rule, detail in logged:
            self.summary.trips.append((now - self._t0, rule, detail))
            self._event(now, "trip", rule, detail)

    def _robot_stop(self) -> None:
        try:
            self.robot.stop()
        except Exception as error:  # a stop that fails is an event, never the end of the loop
            self._event(time.perf_counter(), "error", "", f"robot.stop failed: {error}")

    def _shutdown(self) -> None:
        """Zero, stop, close, finish the log: each attempted whatever the others do."""
        now = time.perf_counter()
        if self._t0 is not None:
            self._event(now, "end", "", f"{self.summary.steps} steps, {self.summary.missed} missed")
        for what, action in (
            ("send", lambda: self.robot.send(RobotCommand.zero(), time.perf_counter())),
            ("stop", self._robot_stop),
            ("close", self.robot.close),
        ):
            try:
                action()
            except Exception as error:
                self._event(time.perf_counter(), "error", "", f"robot.{what} failed: {error}")
        if self.log is not None:
            self.log.close()

    # --- logging ----------------------------------------------------------------------

    def _events(self, events) -> None:
        for event in events:
            self._event(*event)

    def _event(self, stamp: float, kind: str, rule: str, detail: str) -> None:
        if self.log is not None and self._clock is not None:
            self.log.write("/jaxwbc/event", self._clock.time_ns(stamp),
                           {"kind": kind, "rule": rule, "detail": detail,
                            "time": stamp - self._t0})  # fmt: skip

    def _start_rows(self) -> None:
        """The log's format of a cycle, from the warm-up's reading and info, where the
        log takes rows of its own (`LogProcess`; else each cycle's messages are written)."""
        if self.log is None or not hasattr(self.log, "register") or self._warm_reading is None:
            return
        info = self._warm_info
        if isinstance(info, dict):
            info = None  # a backend of one's own: its infos are new objects every step
        self._format = cycle_record.CycleFormat(
            self._warm_reading, None if info is None else info.fields,
            0 if info is None else info.vector.size, self._clock)  # fmt: skip
        self._row_kind = self.log.register(self._format)

    def _log(self, r: cycle_record.CycleRecord) -> None:
        if self._row_kind is not None:
            row = self.log.claim()
            if row is None:  # the ring is full: counted as dropped
                return
            if self._format.fill(row, r):
                self.log.publish(self._row_kind, 0)
                return
        for topic, t, message in cycle_record.cycle_messages(r, self._clock):
            self.log.write(topic, t, message)
