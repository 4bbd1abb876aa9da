"""Scenarios: what the operator does, where the obstacles are, how long and how fine.

A scenario is data (a TOML file, see `sims/`), validated eagerly in Python: an unknown
key or a bad value raises `jaxwbc.ConfigError` naming the key. The built-in scenarios
(`corridor`, `obstacle`, `outreach`, `straight`, `shuttle`, `impulse`, `stress`) are TOML
files shipped in `jaxwbc/assets/` (the files in `sims/` are copies for users to edit).

File format (every key optional unless marked; units SI):

    name = "corridor"
    duration = 26.0          # s, rounded up to a whole number of log intervals
    dt = 0.002               # s, control period (physics substeps: dt / 0.002)
    log_every = 10           # control steps per logged sample
    sensor_delay = 0.0       # s, whole control periods: the age of every reading the
                             # controller gets (the operator and the metrics see now)
    [start]
    base_pose = [0, 0, 0]    # x, y, theta of the wheel-axis mid-point
    q_arm = [...]            # 6 joint angles; default Robot.q_home (plank forward)
    [operator]
    model = "scripted"       # or "goal_directed", "impulse" (see jaxwbc.sim.operator)
    waypoints = [[x, y], [x, y, dz], ...]  # required: hand waypoints; dz is the height
                             # above the plank end's starting height (default 0)
    pauses = [...]           # s after each waypoint (one per waypoint, or one for all)
    speed = 0.8              # m/s mean speed of each minimum-jerk segment
    start_delay = 1.0        # s before the first segment
    stiffness = 400.0        # N/m hand stiffness (scalar or [x, y, z])
    damping = 20.0           # N s/m hand damping (scalar or [x, y, z])
    goal_tolerance = 0.1     # m: completed when the far end stays this close to the goal
    reaction_delay = 0.175   # s (goal_directed): age of what the operator perceives
    force_limit = 25.0       # N (goal_directed): most hand force
    impulse_force = [15, 0, 0]  # N (impulse): the push, from start_delay ...
    impulse_duration = 0.5   # s (impulse): ... for this long, then release
    [randomise]              # per-rollout draws when a key is passed to `rollout`
    stiffness_scale = [0.5, 2.0]
    damping_scale = [0.5, 1.5]
    speed_scale = [0.8, 1.2]
    waypoint_jitter = 0.05   # m
    reaction_delay = [0.15, 0.2]  # s
    [[obstacles]]            # at most MAX_OBSTACLES, seen by the CBFs only (no collision)
    position = [x, y, z]
"""

from __future__ import annotations

import dataclasses
import functools
import importlib.resources
import math
from pathlib import Path

import jax
import jax.numpy as jnp
import numpy as np

from jaxwbc import files, tables
from jaxwbc.control.pytree import as_dtype, static_field
from jaxwbc.control.robot import N_JOINTS, Robot
from jaxwbc.errors import ConfigError
from jaxwbc.sim import operator as operator_lib

BUILTIN = ("corridor", "obstacle", "outreach", "straight", "shuttle", "impulse", "stress")
MAX_OBSTACLES = 4
PHYSICS_TIMESTEP = 0.002  # s: the shipped model's timestep

_TOP_KEYS = {
    "name", "duration", "dt", "log_every", "sensor_delay", "start", "operator", "randomise",
    "obstacles",
}  # fmt: skip
MAX_SENSOR_DELAY = 0.05
"""s: the oldest reading a scenario may give the controller (25 periods at 2 ms)."""
_START_KEYS = {"base_pose", "q_arm"}
_OPERATOR_KEYS = {
    "model", "waypoints", "pauses", "speed", "start_delay", "stiffness", "damping",
    "goal_tolerance", "reaction_delay", "force_limit", "impulse_force", "impulse_duration",
}  # fmt: skip
_RANDOMISE_KEYS = {
    "stiffness_scale", "damping_scale", "speed_scale", "waypoint_jitter", "reaction_delay",
}  # fmt: skip
_OBSTACLE_KEYS = {"position"}


@jax.tree_util.register_dataclass
@dataclasses.dataclass(frozen=True)
class Scenario:
    """A closed-loop experiment (a pytree: sizes static, everything else array leaves).

    Attributes:
        base_pose: (3,) initial base pose.
        q_arm: (6,) initial arm joints.
        operator: the nominal operator; its waypoints' z is the height above the plank
            end's starting height (made absolute by `rollout`).
        randomisation: ranges of the per-rollout draws.
        obstacles: (MAX_OBSTACLES, 3) obstacle points, world frame.
        obstacle_mask: (MAX_OBSTACLES,) bool.
        goal_tolerance: () m.
        operator_model: static, one of `operator.MODELS`.
        name: static.
        dt: static control period, s.
        n_steps: static number of control steps (a multiple of log_every).
        log_every: static control steps per logged sample.
        sensor_delay_steps: static control periods by which every reading the controller
            gets is old (a real robot's F/T and joint streams arrive milliseconds late).
    """

    base_pose: jax.Array
    q_arm: jax.Array
    operator: operator_lib.Operator
    randomisation: operator_lib.Randomisation
    obstacles: jax.Array
    obstacle_mask: jax.Array
    goal_tolerance: jax.Array
    operator_model: str = static_field("scripted")
    name: str = static_field("scenario")
    dt: float = static_field(0.002)
    n_steps: int = static_field(1000)
    log_every: int = static_field(10)
    sensor_delay_steps: int = static_field(0)

    @property
    def duration(self) -> float:
        return self.n_steps * self.dt

    @property
    def n_log(self) -> int:
        return self.n_steps // self.log_every

    def replace(self, **changes) -> Scenario:
        """A copy with fields changed; `duration=` sets n_steps (rounded up) and
        `sensor_delay=` (s) sensor_delay_steps."""
        if "sensor_delay" in changes:
            dt = changes.get("dt", self.dt)
            changes["sensor_delay_steps"] = _delay_steps(changes.pop("sensor_delay"), dt)
        if "duration" in changes:
            duration = changes.pop("duration")
            dt = changes.get("dt", self.dt)
            log_every = changes.get("log_every", self.log_every)
            changes["n_steps"] = _steps(duration, dt, log_every, "duration")
        return dataclasses.replace(self, **changes)


def _delay_steps(delay, dt) -> int:
    steps = round(delay / dt)
    if not (0.0 <= delay <= MAX_SENSOR_DELAY) or abs(steps * dt - delay) > 1e-9:
        raise ConfigError("sensor_delay", delay, f"must be a whole number of control periods "
                          f"(dt = {dt} s) in [0, {MAX_SENSOR_DELAY}] s")  # fmt: skip
    return steps


def _steps(duration, dt, log_every, field) -> int:
    blocks = math.ceil(round(duration / (dt * log_every), 9))
    if blocks < 1:
        raise ConfigError(field, duration, "must be > 0")
    return blocks * log_every


def from_dict(data: dict, dtype=None, source: str = "scenario") -> Scenario:
    """Build and validate a scenario from a parsed TOML table."""
    tables.require_kind(data, "operator", source)
    top = tables.Table(data, allowed=_TOP_KEYS)
    name = top.string("name", "scenario")
    dt = top.number("dt", 0.002, gt=0.0, le=0.1)
    substeps = dt / PHYSICS_TIMESTEP
    if abs(substeps - round(substeps)) > 1e-9:
        raise ConfigError("dt", dt, f"must be a whole multiple of {PHYSICS_TIMESTEP} s")
    log_every = top.integer("log_every", 10, ge=1)
    duration = top.number("duration", 10.0, gt=0.0, le=600.0)
    n_steps = _steps(duration, dt, log_every, "duration")
    sensor_delay_steps = _delay_steps(top.number("sensor_delay", 0.0), dt)

    start = top.table("start", _START_KEYS)
    base_pose = start.array("base_pose", [0.0, 0.0, 0.0], (3,))
    q_home = np.asarray(Robot.mir100_ur10e(np.float64).q_home, np.float64)
    q_arm = start.array("q_arm", q_home, (N_JOINTS,))

    if "operator" not in top:
        raise ConfigError("operator", None, "a [operator] table with waypoints is required")
    op = top.table("operator", _OPERATOR_KEYS)
    if "waypoints" not in op:
        raise ConfigError("operator.waypoints", None, "required: a list of [x, y] or [x, y, dz]")
    raw = op.get("waypoints")
    if not isinstance(raw, list) or not raw:
        raise ConfigError("operator.waypoints", raw, "must be a non-empty list of points")
    points = []
    for i, point in enumerate(raw):
        if not isinstance(point, list) or len(point) not in (2, 3):
            raise ConfigError(f"operator.waypoints[{i}]", point, "must be [x, y] or [x, y, dz]")
        points.append(
            tables.Table({"": [*point, 0.0][:3]}, f"operator.waypoints[{i}]").array("", None, (3,))
        )
    waypoints = np.stack(points)
    n = len(points)
    pauses = op.get("pauses", 0.0)
    if isinstance(pauses, int | float) and not isinstance(pauses, bool):
        pauses = [pauses] * n
    pauses = tables.Table({"pauses": pauses}, "operator.").array("pauses", None, (n,))
    if np.any(pauses < 0):
        raise ConfigError("operator.pauses", pauses.tolist(), "must be >= 0")
    speed = op.number("speed", 0.8, gt=0.0, le=3.0)
    start_delay = op.number("start_delay", 1.0, ge=0.0)
    stiffness = op.array("stiffness", operator_lib.DEFAULT_STIFFNESS, (3,), positive=True)
    damping = op.array("damping", operator_lib.DEFAULT_DAMPING, (3,), positive=True)
    goal_tolerance = op.number("goal_tolerance", 0.1, gt=0.0)
    model = op.choice("model", "scripted", operator_lib.MODELS)
    reaction_delay = op.number(
        "reaction_delay", operator_lib.DEFAULT_REACTION_DELAY, ge=0.0, le=0.25
    )
    force_limit = op.number("force_limit", operator_lib.DEFAULT_FORCE_LIMIT, gt=0.0)
    impulse_force = op.array("impulse_force", [15.0, 0.0, 0.0], (3,))
    impulse_duration = op.number("impulse_duration", 0.5, ge=0.0)
    if reaction_delay / dt > operator_lib.DELAY_SLOTS - 1:
        raise ConfigError("operator.reaction_delay", reaction_delay,
                          f"at most {operator_lib.DELAY_SLOTS - 1} control periods")  # fmt: skip

    rand = top.table("randomise", _RANDOMISE_KEYS)
    stiffness_scale = rand.interval("stiffness_scale", [1.0, 1.0], 1e-3)
    damping_scale = rand.interval("damping_scale", [1.0, 1.0], 1e-3)
    speed_scale = rand.interval("speed_scale", [1.0, 1.0], 1e-3)
    jitter = rand.number("waypoint_jitter", 0.0, ge=0.0)
    delay_range = rand.interval("reaction_delay", [reaction_delay, reaction_delay], 0.0)
    if delay_range[1] / dt > operator_lib.DELAY_SLOTS - 1:
        raise ConfigError("randomise.reaction_delay", delay_range.tolist(),
                          f"at most {operator_lib.DELAY_SLOTS - 1} control periods")  # fmt: skip

    obstacles_raw = top.get("obstacles", [])
    if not isinstance(obstacles_raw, list) or len(obstacles_raw) > MAX_OBSTACLES:
        raise ConfigError("obstacles", obstacles_raw, f"at most {MAX_OBSTACLES} [[obstacles]]")
    obstacles = np.zeros((MAX_OBSTACLES, 3))
    mask = np.zeros(MAX_OBSTACLES, bool)
    for i, table in enumerate(obstacles_raw):
        obstacle = tables.Table(table, f"obstacles[{i}].", _OBSTACLE_KEYS)
        if "position" not in obstacle:
            raise ConfigError(f"obstacles[{i}].position", None, "required: [x, y, z]")
        obstacles[i] = obstacle.array("position", None, (3,))
        mask[i] = True

    dtype = dtype or jnp.result_type(float)
    f = functools.partial(as_dtype, dtype=dtype)
    return Scenario(
        base_pose=f(base_pose),
        q_arm=f(q_arm),
        operator=operator_lib.Operator(
            stiffness=f(stiffness),
            damping=f(damping),
            speed=f(speed),
            start_delay=f(start_delay),
            waypoints=f(waypoints),
            pauses=f(pauses),
            reaction_delay=f(reaction_delay),
            force_limit=f(force_limit),
            impulse_force=f(impulse_force),
            impulse_duration=f(impulse_duration),
        ),
        randomisation=operator_lib.Randomisation(
            stiffness_scale=f(stiffness_scale),
            damping_scale=f(damping_scale),
            speed_scale=f(speed_scale),
            waypoint_jitter=f(jitter),
            reaction_delay=f(delay_range),
        ),
        obstacles=f(obstacles),
        obstacle_mask=jnp.asarray(mask),
        goal_tolerance=f(goal_tolerance),
        operator_model=model,
        name=name,
        dt=dt,
        n_steps=n_steps,
        log_every=log_every,
        sensor_delay_steps=sensor_delay_steps,
    )


def loads(text: str, dtype=None, source: str = "scenario") -> Scenario:
    """Parse TOML text into a validated scenario."""
    return from_dict(files.parse_toml(text, source), dtype, source)


def load(path_or_name: str | Path, dtype=None, **overrides) -> Scenario:
    """A scenario from a TOML file, or a built-in one by name (see `BUILTIN`), with the
    `overrides` a spec gives that are not None (`Scenario.replace`'s keywords:
    `duration`, `sensor_delay`, `operator_model`)."""
    if str(path_or_name) in BUILTIN:
        scenario = builtin(str(path_or_name), dtype)
    else:
        path = Path(path_or_name)
        if not path.exists():
            raise ConfigError("scenario", str(path_or_name), f"no such file, nor one of {BUILTIN}")
        scenario = loads(files.read_text(path, "scenario file"), dtype, str(path))
    changes = {key: value for key, value in overrides.items() if value is not None}
    return scenario.replace(**changes) if changes else scenario


def builtin_text(name: str) -> str:
    """The TOML text of a built-in scenario."""
    if name not in BUILTIN:
        raise ConfigError("scenario", name, f"built-in scenarios are {BUILTIN}")
    return (importlib.resources.files("jaxwbc") / "assets" / f"{name}.toml").read_text()


def builtin(name: str, dtype=None) -> Scenario:
    """A built-in scenario, one of `BUILTIN`."""
    return loads(builtin_text(name), dtype)
