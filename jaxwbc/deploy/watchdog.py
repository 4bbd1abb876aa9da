"""The watchdogs: named safety rules, the ramp to zero, and the latch.

Every rule has a name (the `rule` of its `/jaxwbc/event`) and a threshold in
`WatchdogConfig` (a `[watchdog]` TOML table for `jaxwbc run --watchdog FILE`); the
tests inject the fault each sensor and link rule exists for (`jaxwbc.deploy.faults.RULE`),
a slow or NaN-returning controller for `deadline` and `controller-fault`, and synthetic
readings for `grip-lost` (see its limit below):

| rule | trips when |
|---|---|
| stale-wrench, stale-joints, stale-base | that sensor's sample is older than its bound |
| non-finite | any reading is NaN or infinite |
| wrench-limit | the force or the torque at the tool exceeds its limit |
| grip-lost | the sensed force, low-passed (`grip_filter`), falls from above |
|  | `grip_force_from` to below `grip_force_to` within `grip_window` (they let go) |
| command-ack | commands sent longer than its bound after the last one the drives applied |
| comm-loss | reads or sends failing for longer than `comm_timeout` |
| deadline | `deadline_misses` consecutive cycles whose step + I/O ended past the period |
|  | (a stall that loses whole periods counts each one) |
| controller-fault | `controller_faults` consecutive steps with the controller's fault flag |
| oscillation | the controller's oscillation index (the RMS of the sensed force above |
|  | 5 Hz, `control.oscillation`) above `oscillation_limit` for `oscillation_duration` |

The oscillation rule is the evaluation's criterion of an oscillating interaction, run
online with the same threshold and duration: the passive variable law stays below it
on every stress draw measured, and a person fighting the robot, or a coupling that rings,
stops it. Its clock starts again after a trip (the controller is not stepped while
stopped, and its state, index included, restarts with the reset).

The grip rule's limit: the sensed force is not the person's pull, it also carries the
load's inertia (a 5 kg plank decelerating with the admittance at 3 m/s^2 reads 15 N
after the person has let go). A release while the load is slow or steady shows as the
drop the rule looks for; a release while the robot decelerates hard does not, and on
the simulated robot the rule did not catch one (measured: docs/robot.md). Compensating the
inertia (the pull = F_sensed + m a_load) needs the load's measured acceleration: not
done; the commanded acceleration, differenced at the control rate, was too noisy.

A trip starts `SafeStop`'s ramp: the last command sent is scaled linearly to zero, every
drive reaching zero at the same instant, in T = min(max_i |u_i| / a_i, `ramp_time_max`)
(a_i the wheel or joint deceleration): the motion keeps its direction while it stops,
and no drive decelerates faster than its bound unless that bound cannot meet
`ramp_time_max`. Then the robot's own stop, and the latch: zero commands until `reset`,
which is refused while any rule still trips. `Supervisor` makes these decisions for the
loop (`jaxwbc.deploy.loop`), which only reads, steps, sends and logs what it answers.
"""

from __future__ import annotations

import bisect
import collections
import dataclasses
import math

import numpy as np

from jaxwbc.control import oscillation
from jaxwbc.control.robot import N_WHEELS
from jaxwbc.deploy.interface import SENSORS, Reading, RobotCommand
from jaxwbc.errors import ConfigError

RULES = (
    "stale-wrench", "stale-joints", "stale-base", "non-finite", "wrench-limit", "grip-lost",
    "command-ack", "comm-loss", "deadline", "controller-fault", "oscillation",
)  # fmt: skip


STALL_PERIODS = 10
"""A stall of the machine shorter than this many control periods is not a fault: a
non-real-time kernel stalls a process by 5-15 ms now and then (measured on the simulated
robot, docs/robot.md), and every sample the loop reads, every command the drives wait
for, ages by the stall alike. It is the default of the deadline rule, of the drives'
acknowledgement and the least default sensor-age bound; a longer stall, or a loop that
cannot hold its rate, trips."""


@dataclasses.dataclass(frozen=True)
class WatchdogConfig:
    """Thresholds of the rules (seconds unless said). `None` bounds are set from the period."""

    # default: `STALL_PERIODS` control periods, or, in a `RealTimeLoop`, 3 times the
    # oldest sample its warm-up saw (the pace the robot keeps), whichever is longer. A
    # MiR pose at 10-20 Hz needs ~0.15 s: set `base_max_age` for the installation.
    wrench_max_age: float | None = None
    joints_max_age: float | None = None
    base_max_age: float | None = None
    force_limit: float = 80.0  # N: three times the simulated person's most comfortable pull
    torque_limit: float = 200.0  # N m about the tool: force_limit at the plank's far end
    grip_force_from: float = 10.0  # N
    grip_force_to: float = 2.0  # N
    grip_window: float = 0.25  # s: a person slowing to a stop takes longer than this
    grip_filter: float = 0.05  # s: time constant of the low-pass on |F|
    command_ack_max_age: float | None = None  # default: STALL_PERIODS control periods
    comm_timeout: float | None = None  # default: 5 control periods
    deadline_misses: int = STALL_PERIODS
    controller_faults: int = 3
    oscillation_limit: float = oscillation.DETECTION_THRESHOLD  # N
    oscillation_duration: float = oscillation.SUSTAINED_SECONDS
    wheel_deceleration: float = 20.0  # rad/s^2 (1.25 m/s^2 at the MiR100's wheels)
    joint_deceleration: float = 4.0  # rad/s^2
    ramp_time_max: float = 0.5

    @classmethod
    def from_dict(cls, table: dict, source: str = "watchdog") -> WatchdogConfig:
        names = {f.name for f in dataclasses.fields(cls)}
        for key, value in table.items():
            if key not in names:
                raise ConfigError(
                    f"{source}.{key}", value, f"unknown key; allowed: {sorted(names)}"
                )
            if isinstance(value, bool) or not isinstance(value, int | float):
                raise ConfigError(f"{source}.{key}", value, "must be a number")
            if not (math.isfinite(value) and value > 0):
                raise ConfigError(f"{source}.{key}", value, "must be a finite number > 0")
        config = cls(**table)
        if config.grip_force_to >= config.grip_force_from:
            raise ConfigError(
                f"{source}.grip_force_to", config.grip_force_to, "must be < grip_force_from"
            )
        return config

    def resolved(self, period: float) -> WatchdogConfig:
        """The config with every `None` bound set from the control period."""
        stall = STALL_PERIODS * period
        defaults = {
            "wrench_max_age": stall, "joints_max_age": stall, "base_max_age": stall,
            "command_ack_max_age": stall, "comm_timeout": 5 * period,
        }  # fmt: skip
        return dataclasses.replace(
            self, **{k: v for k, v in defaults.items() if getattr(self, k) is None}
        )


class Watchdog:
    """Evaluates the rules once per cycle; `check` returns the (rule, detail) that trip."""

    def __init__(self, config: WatchdogConfig, period: float):
        self.config = config.resolved(period)
        self._given = config
        self._forces: collections.deque[tuple[float, float]] = collections.deque()
        self._filtered = 0.0
        self._period = period
        self._alpha = 1.0 - math.exp(-period / self.config.grip_filter)
        self._misses = 0
        self._faults = 0
        self._oscillating_since: float | None = None
        self._oscillating_for = 0.0
        self._last_read = -math.inf
        self._last_send = -math.inf
        self._read_failing = self._send_failing = False
        self._sent: collections.deque[float] = collections.deque(maxlen=4096)

    def age_bounds(self) -> dict[str, float]:
        """{"wrench" | "joints" | "base": the age bound of that sensor, s}."""
        return {sensor: getattr(self.config, f"{sensor}_max_age") for sensor in SENSORS}

    def derive_age_bounds(self, ages: dict[str, float], margin: float) -> None:
        """Set the sensor-age bounds the config left at `None` to `margin` times the
        oldest sample seen per sensor (`ages`, s), and never below `STALL_PERIODS`."""
        stall = STALL_PERIODS * self._period
        derived = {
            f"{sensor}_max_age": max(stall, margin * ages[sensor])
            for sensor in SENSORS
            if getattr(self._given, f"{sensor}_max_age") is None
        }
        self.config = dataclasses.replace(self.config, **derived)

    def note_read(self, now: float, ok: bool) -> None:
        self._read_failing = not ok
        if ok:
            self._last_read = now

    def note_send(self, now: float, ok: bool) -> None:
        self._send_failing = not ok
        if ok:
            self._last_send = now
            self._sent.append(now)

    def note_cycle(self, missed: bool, periods_lost: int = 0) -> None:
        """One cycle's deadline: a stall that loses whole periods counts each of them, so
        one long stall trips as surely as several late cycles."""
        self._misses = self._misses + 1 + periods_lost if missed or periods_lost else 0

    def clear_counts(self) -> None:
        """Forget consecutive misses and faults: a trip has stopped what caused them."""
        self._misses = self._faults = 0
        self._oscillating_since, self._oscillating_for = None, 0.0

    def note_controller(self, fault: bool, now: float, oscillation_index: float = 0.0) -> None:
        """One step's fault flag and oscillation index (N; not a number counts as above)."""
        self._faults = self._faults + 1 if fault else 0
        if oscillation_index <= self.config.oscillation_limit:
            self._oscillating_since, self._oscillating_for = None, 0.0
        else:
            if self._oscillating_since is None:
                self._oscillating_since = now
            self._oscillating_for = now - self._oscillating_since

    def start(self, now: float) -> None:
        """The clock of the comm-loss rule starts now (a connection just made)."""
        self._last_read = self._last_send = now

    def _newest_send_before(self, stamp: float) -> float:
        """The newest successful send at or before `stamp` (-inf if none)."""
        index = bisect.bisect_right(self._sent, stamp)  # send times only increase
        return self._sent[index - 1] if index else -math.inf

    def check(self, now: float, reading: Reading | None, checks=None) -> list[tuple[str, str]]:
        """The rules that trip now. `checks`: the reading's (finite 1/0, |force|,
        |torque|), where the controller's compiled step computed them on this reading
        (`control.live.reading_checks`); else computed here."""
        c = self.config
        trips = []
        for what, failing, since in (
            ("read", self._read_failing, self._last_read),
            ("send", self._send_failing, self._last_send),
        ):
            if failing and now - since > c.comm_timeout:
                trips.append(("comm-loss", f"no successful {what} for {_ms(now - since)} "
                              f"> {_ms(c.comm_timeout)}"))  # fmt: skip
                break
        if self._misses >= c.deadline_misses:
            trips.append(("deadline", f"{self._misses} consecutive cycles past the deadline"))
        if self._faults >= c.controller_faults:
            trips.append(("controller-fault", f"{self._faults} consecutive faulted steps"))
        if self._oscillating_for >= c.oscillation_duration:
            trips.append(("oscillation", f"oscillation index above {c.oscillation_limit:g} N "
                          f"for {self._oscillating_for:.2f} s"))  # fmt: skip
        if reading is None:
            return trips
        for sensor in SENSORS:
            bound = getattr(c, f"{sensor}_max_age")
            age = now - reading.stamps[sensor]
            if not age <= bound:
                trips.append((f"stale-{sensor}", f"{sensor} {_ms(age)} old > {_ms(bound)}"))
            elif age < -self._period:  # a stamp on another clock would never look stale
                trips.append((f"stale-{sensor}", f"{sensor} stamped {_ms(-age)} in the future: "
                              "not time.perf_counter()"))  # fmt: skip
        if checks is None:
            finite = reading.finite()
            force = float(np.linalg.norm(reading.wrench[:3]))
            torque = float(np.linalg.norm(reading.wrench[3:]))
        else:
            finite, force, torque = checks[0] == 1.0, float(checks[1]), float(checks[2])
        if not finite:
            trips.append(("non-finite", "a reading is NaN or infinite"))
            return trips
        if force > c.force_limit or torque > c.torque_limit:
            trips.append(("wrench-limit", f"|F| = {force:.1f} N (limit {c.force_limit:g}), "
                          f"|tau| = {torque:.1f} N m (limit {c.torque_limit:g})"))  # fmt: skip
        self._filtered += self._alpha * (force - self._filtered)
        # the window's maximum as a deque of decreasing values (each sample enters and
        # leaves once): a max over the whole window every cycle was half of this check
        while self._forces and self._forces[-1][1] <= self._filtered:
            self._forces.pop()
        self._forces.append((now, self._filtered))
        while now - self._forces[0][0] > c.grip_window:  # the newest sample always stays
            self._forces.popleft()
        if self._filtered < c.grip_force_to and self._forces[0][1] > c.grip_force_from:
            trips.append(("grip-lost", f"the pull fell to {self._filtered:.2f} N from above "
                          f"{c.grip_force_from:g} N within {_ms(c.grip_window)}"))  # fmt: skip
        # The drives' acknowledgement is judged at the reading's own sample time, against
        # what had been sent by then: a loop that stalls is the deadline rule's business.
        sampled = reading.stamps["joints"]
        acknowledged = reading.command_stamp
        if math.isnan(acknowledged):  # none applied yet: count from the first one sent
            acknowledged = self._sent[0] if self._sent else math.inf
        unacknowledged = self._newest_send_before(sampled) - acknowledged
        if unacknowledged > c.command_ack_max_age:
            trips.append(("command-ack", f"commands sent for {_ms(unacknowledged)} after the "
                          f"last one applied > {_ms(c.command_ack_max_age)}"))  # fmt: skip
        return trips


def _ms(seconds: float) -> str:
    return f"{1e3 * seconds:.1f} ms"


RUNNING, RAMPING, LATCHED = "running", "ramping", "latched"


class SafeStop:
    """The ramp to zero after a trip, and the latch that holds zero until `reset`."""

    def __init__(self, config: WatchdogConfig):
        self.config = config
        self.mode = RUNNING
        self._from = RobotCommand.zero().vector()
        self._start = 0.0
        self.ramp_time = 0.0

    def trip(self, now: float, last_sent: RobotCommand) -> None:
        """Start the ramp from the last command sent (no-op when already stopping)."""
        if self.mode != RUNNING:
            return
        u = np.nan_to_num(last_sent.vector(), nan=0.0, posinf=0.0, neginf=0.0)
        deceleration = np.full(u.shape, self.config.joint_deceleration)
        deceleration[:N_WHEELS] = self.config.wheel_deceleration
        self.ramp_time = float(min(np.max(np.abs(u) / deceleration), self.config.ramp_time_max))
        self._from, self._start = u, now
        self.mode = RAMPING if self.ramp_time > 0 else LATCHED

    def command(self, now: float) -> RobotCommand:
        """What to send while stopping: the ramp, then zeros."""
        if self.mode == RAMPING:
            fraction = 1.0 - (now - self._start) / self.ramp_time
            if fraction <= 0.0:
                self.mode = LATCHED
            else:
                return RobotCommand.from_vector(fraction * self._from)
        return RobotCommand.zero()

    def reset(self) -> None:
        self.mode = RUNNING


Event = tuple[float, str, str, str]
"""(clock s, kind, rule, detail): one `/jaxwbc/event` of the run's log."""


class Supervisor:
    """What a run does about trips, resets and its end: every decision between the
    watchdog's rules and the command sent, as a state machine of host values with no
    clock, robot or log of its own. The loop asks it and carries out what it answers
    (the events to log, a robot stop to call), so that each decision is tested alone.

    - `trip`: the first trip while running starts `SafeStop`'s ramp from the last command
      sent; a rule is logged when it trips the run, or newly while already stopping.
    - `stopping_command`: the ramp, then zeros; the robot's own stop once it latches.
    - `reset`: the latch is cleared only when latched, not ending and no rule trips; the
      controller then restarts from rest (`take_restart`), as at the start of a run.
    - `end`: the end of the run ramps to zero as a trip does; the run is over once
      latched, or one period past the longest ramp.
    """

    def __init__(self, config: WatchdogConfig):
        self.safe_stop = SafeStop(config)
        self.active_rules: set[str] = set()
        self.ending: float | None = None  # when the end of the run began (its ramp)
        self.robot_stopped = False  # since the last latch
        self._restart = True  # the controller's next step restarts it from rest

    @property
    def running(self) -> bool:
        return self.safe_stop.mode == RUNNING

    @property
    def mode(self) -> str:
        return self.safe_stop.mode

    def take_restart(self) -> bool:
        """Whether the controller's step now restarts it from rest (then no longer)."""
        restart, self._restart = self._restart, False
        return restart

    def trip(self, now: float, trips, last_sent: RobotCommand) -> tuple[bool, list]:
        """(whether this stopped a running controller, the [(rule, detail)] to log)."""
        stopped_now = self.running
        if stopped_now:
            self.safe_stop.trip(now, last_sent)
            self.robot_stopped, self._restart = False, True
        logged = [(rule, detail) for rule, detail in trips
                  if stopped_now or rule not in self.active_rules]  # fmt: skip
        self.active_rules = {rule for rule, _ in trips}
        return stopped_now, logged

    def stopping_command(self, now: float) -> tuple[RobotCommand, bool]:
        """(what to send while stopped, whether to call the robot's own stop now)."""
        command = self.safe_stop.command(now)
        stop_robot = self.safe_stop.mode == LATCHED and not self.robot_stopped
        self.robot_stopped |= stop_robot
        return command, stop_robot

    def reset(self, now: float, trips) -> list[Event]:
        """A reset asked for at `now` with `trips` the rules tripping then: the events."""
        if self.running:
            return []
        if self.ending is not None or self.safe_stop.mode != LATCHED:
            why = "the run is ending" if self.ending is not None else "still ramping to zero"
            return [(now, "reset-refused", "", why)]
        if trips:
            return [(now, "reset-refused", ",".join(r for r, _ in trips), "rules still trip")]
        self.safe_stop.reset()
        self.active_rules = set()
        return [(now, "reset", "", "latch cleared; the controller restarts from rest")]

    def end(self, now: float, last_sent: RobotCommand) -> list[Event]:
        """The end of the run begins at `now` (once): the ramp to zero, if running."""
        if self.ending is not None:
            return []
        self.ending = now
        if not self.running:
            return []
        self.safe_stop.trip(now, last_sent)
        self.robot_stopped = False
        return [(now, "stop", "", "the end of the run: ramping to zero")]

    def finished(self, now: float, period: float) -> bool:
        """Whether the run, ending, is over at `now`."""
        return self.ending is not None and (
            self.safe_stop.mode == LATCHED
            or now - self.ending > self.safe_stop.config.ramp_time_max + period
        )
