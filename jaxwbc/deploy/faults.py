"""Faults injected into the simulated robot: `--inject KIND@SECONDS[+DURATION]`.

Each kind is what a real installation can suffer, and each has the watchdog rule that
must catch it (`RULE`), so that the tests and the table of docs/robot.md are one list.
"""

from __future__ import annotations

import dataclasses
import math

from jaxwbc.errors import ConfigError

# fault kind -> the watchdog rule that must trip on it
RULE = {
    "stale-wrench": "stale-wrench",  # the F/T stream freezes (its stamp stops advancing)
    "stale-base": "stale-base",  # the base pose stops arriving
    "stale-joints": "stale-joints",  # the joint positions stop arriving
    "nan-wrench": "non-finite",  # the F/T driver reports NaN
    "wrench-spike": "wrench-limit",  # a knock on the sensor or the plank caught
    "grip-loss": "grip-lost",  # the person lets go of the plank
    "drop-commands": "command-ack",  # the drives stop applying the commands sent
    "comm-loss": "comm-loss",  # the connection is lost: no reading, no command
    "shaking": "oscillation",  # the plank is shaken: a coupling that rings, a person fighting
}
KINDS = tuple(RULE)
# How long a fault lasts when the flag gives no +DURATION: a spike is a spike, the
# rest persist to the end of the run.
DEFAULT_DURATION = {"wrench-spike": 0.02}
SPIKE_FORCE = 250.0  # N along world x: well above any pull a person makes
# The shaking's force on the plank (at its centre of mass) along world x: 8 Hz, above a person's
# voluntary bandwidth. 25 N: with the load's mass floor the robot gives way less and the
# 15 N first used raised the index past 3 N only ~0.15 s after the window's 0.5 s
SHAKE_FORCE, SHAKE_HZ = 25.0, 8.0


@dataclasses.dataclass(frozen=True)
class Fault:
    kind: str
    at: float  # s after the robot's start
    duration: float = math.inf

    def active(self, time: float) -> bool:
        return self.at <= time < self.at + self.duration


def parse(text: str) -> Fault:
    """`KIND@SECONDS[+DURATION]` -> Fault, with a one-line error naming what is allowed."""
    kind, sep, when = text.partition("@")
    if not sep or kind not in RULE:
        raise ConfigError("--inject", text, f"must be KIND@SECONDS[+DURATION], KIND in {KINDS}")
    at, plus, duration = when.partition("+")
    try:
        start = float(at)
        length = float(duration) if plus else DEFAULT_DURATION.get(kind, math.inf)
    except ValueError:
        raise ConfigError("--inject", text, "SECONDS and DURATION must be numbers") from None
    if not (math.isfinite(start) and start >= 0) or not length > 0:
        raise ConfigError("--inject", text, "SECONDS must be >= 0 and DURATION > 0")
    return Fault(kind, start, length)
