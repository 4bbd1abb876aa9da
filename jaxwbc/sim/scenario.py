"""Scenarios: what the operator does, where the obstacles are, how long and how fine.

A scenario is data (a TOML file, see `sims/`), validated eagerly in Python: an unknown
key or a bad value raises `jaxwbc.ConfigError` naming the key. The built-in scenarios
(`corridor`, `obstacle`, `outreach`, `straight`) are TOML files shipped in
`jaxwbc/assets/` (the files in `sims/` are copies for users to edit).

File format (every key optional unless marked; units SI):

    name = "corridor"
    duration = 26.0          # s, rounded up to a whole number of log intervals
    dt = 0.002               # s, control period (physics substeps: dt / 0.002)
    log_every = 10           # control steps per logged sample
    [start]
    base_pose = [0, 0, 0]    # x, y, theta of the wheel-axis mid-point
    q_arm = [...]            # 6 joint angles; default Robot.q_home (plank forward)
    [operator]
    waypoints = [[x, y], [x, y, dz], ...]  # required: hand waypoints; dz is the height
                             # above the plank end's starting height (default 0)
    pauses = [...]           # s after each waypoint (one per waypoint, or one for all)
    speed = 0.8              # m/s mean speed of each minimum-jerk segment
    start_delay = 1.0        # s before the first segment
    stiffness = 400.0        # N/m hand stiffness (scalar or [x, y, z])
    damping = 20.0           # N s/m hand damping (scalar or [x, y, z])
    goal_tolerance = 0.1     # m: completed when the far end stays this close to the goal
    [randomise]              # per-rollout draws when a key is passed to `rollout`
    stiffness_scale = [0.5, 2.0]
    damping_scale = [0.5, 1.5]
    speed_scale = [0.8, 1.2]
    waypoint_jitter = 0.05   # m
    [[obstacles]]            # at most MAX_OBSTACLES, seen by the CBFs only (no collision)
    position = [x, y, z]
"""

from __future__ import annotations

import dataclasses
import functools
import importlib.resources
import math
import tomllib
from pathlib import Path

import jax
import jax.numpy as jnp
import numpy as np

from jaxwbc.control.pytree import as_dtype, static_field
from jaxwbc.errors import ConfigError
from jaxwbc.sim import operator as operator_lib

BUILTIN = ("corridor", "obstacle", "outreach", "straight")
MAX_OBSTACLES = 4
PHYSICS_TIMESTEP = 0.002  # s: the shipped model's timestep

_TOP_KEYS = {"name", "duration", "dt", "log_every", "start", "operator", "randomise", "obstacles"}
_START_KEYS = {"base_pose", "q_arm"}
_OPERATOR_KEYS = {
    "waypoints", "pauses", "speed", "start_delay", "stiffness", "damping", "goal_tolerance",
}  # fmt: skip
_RANDOMISE_KEYS = {"stiffness_scale", "damping_scale", "speed_scale", "waypoint_jitter"}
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
        name: static.
        dt: static control period, s.
        n_steps: static number of control steps (a multiple of log_every).
        log_every: static control steps per logged sample.
    """

    base_pose: jax.Array
    q_arm: jax.Array
    operator: operator_lib.Operator
    randomisation: operator_lib.Randomisation
    obstacles: jax.Array
    obstacle_mask: jax.Array
    goal_tolerance: jax.Array
    name: str = static_field("scenario")
    dt: float = static_field(0.002)
    n_steps: int = static_field(1000)
    log_every: int = static_field(10)

    @property
    def duration(self) -> float:
        return self.n_steps * self.dt

    @property
    def n_log(self) -> int:
        return self.n_steps // self.log_every

    def replace(self, **changes) -> Scenario:
        """A copy with fields changed; `duration=` sets n_steps (rounded up)."""
        if "duration" in changes:
            duration = changes.pop("duration")
            dt = changes.get("dt", self.dt)
            log_every = changes.get("log_every", self.log_every)
            changes["n_steps"] = _steps(duration, dt, log_every, "duration")
        return dataclasses.replace(self, **changes)


def _steps(duration, dt, log_every, field) -> int:
    blocks = math.ceil(round(duration / (dt * log_every), 9))
    if blocks < 1:
        raise ConfigError(field, duration, "must be > 0")
    return blocks * log_every


def _number(table, key, default, where, *, low=None, high=None, integer=False):
    value = table.get(key, default)
    name = f"{where}{key}"
    if isinstance(value, bool) or not isinstance(value, int | float):
        raise ConfigError(name, value, "must be a number")
    if integer and int(value) != value:
        raise ConfigError(name, value, "must be an integer")
    if not math.isfinite(value):
        raise ConfigError(name, value, "must be finite")
    if low is not None and not value > low:
        raise ConfigError(name, value, f"must be > {low}")
    if high is not None and not value <= high:
        raise ConfigError(name, value, f"must be <= {high}")
    return int(value) if integer else float(value)


def _array(table, key, default, where, shape, *, positive=False):
    value = table.get(key, default)
    name = f"{where}{key}"
    try:
        array = np.asarray(value, dtype=np.float64)
    except (TypeError, ValueError):
        raise ConfigError(name, value, f"must be numbers of shape {shape}") from None
    if shape == (3,) and array.shape == ():
        array = np.full(3, float(array))
    if array.shape != shape:
        raise ConfigError(name, value, f"must have shape {shape}")
    if not np.all(np.isfinite(array)):
        raise ConfigError(name, value, "must be finite")
    if positive and not np.all(array > 0):
        raise ConfigError(name, value, "must be > 0")
    return array


def _check_keys(table, allowed, where):
    if not isinstance(table, dict):
        raise ConfigError(where.rstrip("."), table, "must be a table")
    for key in table:
        if key not in allowed:
            raise ConfigError(
                f"{where}{key}", table[key], f"unknown key; allowed: {sorted(allowed)}"
            )


def _range(table, key, default, where, low):
    bounds = _array(table, key, default, where, (2,))
    if not (low <= bounds[0] <= bounds[1]):
        raise ConfigError(
            f"{where}{key}", bounds.tolist(), f"must be [low, high], {low} <= low <= high"
        )
    return bounds


def from_dict(data: dict, dtype=None) -> Scenario:
    """Build and validate a scenario from a parsed TOML table."""
    from jaxwbc.control.robot import Robot

    _check_keys(data, _TOP_KEYS, "")
    name = data.get("name", "scenario")
    if not isinstance(name, str):
        raise ConfigError("name", name, "must be a string")
    dt = _number(data, "dt", 0.002, "", low=0.0, high=0.1)
    substeps = dt / PHYSICS_TIMESTEP
    if abs(substeps - round(substeps)) > 1e-9:
        raise ConfigError("dt", dt, f"must be a whole multiple of {PHYSICS_TIMESTEP} s")
    log_every = _number(data, "log_every", 10, "", low=0, integer=True)
    duration = _number(data, "duration", 10.0, "", low=0.0, high=600.0)
    n_steps = _steps(duration, dt, log_every, "duration")

    start = data.get("start", {})
    _check_keys(start, _START_KEYS, "start.")
    base_pose = _array(start, "base_pose", [0.0, 0.0, 0.0], "start.", (3,))
    q_home = np.asarray(Robot.mir100_ur10e(np.float64).q_home, np.float64)
    q_arm = _array(start, "q_arm", q_home, "start.", (6,))

    op = data.get("operator")
    if op is None:
        raise ConfigError("operator", None, "a [operator] table with waypoints is required")
    _check_keys(op, _OPERATOR_KEYS, "operator.")
    if "waypoints" not in op:
        raise ConfigError("operator.waypoints", None, "required: a list of [x, y] or [x, y, dz]")
    raw = op["waypoints"]
    if not isinstance(raw, list) or not raw:
        raise ConfigError("operator.waypoints", raw, "must be a non-empty list of points")
    points = []
    for i, point in enumerate(raw):
        if not isinstance(point, list) or len(point) not in (2, 3):
            raise ConfigError(f"operator.waypoints[{i}]", point, "must be [x, y] or [x, y, dz]")
        points.append(_array({"p": [*point, 0.0][:3]}, "p", None, f"operator.waypoints[{i}]", (3,)))
    waypoints = np.stack(points)
    n = len(points)
    pauses = op.get("pauses", 0.0)
    if isinstance(pauses, int | float) and not isinstance(pauses, bool):
        pauses = [pauses] * n
    pauses = _array({"pauses": pauses}, "pauses", None, "operator.", (n,))
    if np.any(pauses < 0):
        raise ConfigError("operator.pauses", pauses.tolist(), "must be >= 0")
    speed = _number(op, "speed", 0.8, "operator.", low=0.0, high=3.0)
    start_delay = _number(op, "start_delay", 1.0, "operator.", low=-1e-12)
    stiffness = _array(op, "stiffness", operator_lib.DEFAULT_STIFFNESS, "operator.", (3,),
                       positive=True)  # fmt: skip
    damping = _array(op, "damping", operator_lib.DEFAULT_DAMPING, "operator.", (3,),
                     positive=True)  # fmt: skip
    goal_tolerance = _number(op, "goal_tolerance", 0.1, "operator.", low=0.0)

    rand = data.get("randomise", {})
    _check_keys(rand, _RANDOMISE_KEYS, "randomise.")
    stiffness_scale = _range(rand, "stiffness_scale", [1.0, 1.0], "randomise.", 1e-3)
    damping_scale = _range(rand, "damping_scale", [1.0, 1.0], "randomise.", 1e-3)
    speed_scale = _range(rand, "speed_scale", [1.0, 1.0], "randomise.", 1e-3)
    jitter = _number(rand, "waypoint_jitter", 0.0, "randomise.", low=-1e-12)

    obstacles_raw = data.get("obstacles", [])
    if not isinstance(obstacles_raw, list) or len(obstacles_raw) > MAX_OBSTACLES:
        raise ConfigError("obstacles", obstacles_raw, f"at most {MAX_OBSTACLES} [[obstacles]]")
    obstacles = np.zeros((MAX_OBSTACLES, 3))
    mask = np.zeros(MAX_OBSTACLES, bool)
    for i, table in enumerate(obstacles_raw):
        where = f"obstacles[{i}]."
        _check_keys(table, _OBSTACLE_KEYS, where)
        if "position" not in table:
            raise ConfigError(f"{where}position", None, "required: [x, y, z]")
        obstacles[i] = _array(table, "position", None, where, (3,))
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
        ),
        randomisation=operator_lib.Randomisation(
            stiffness_scale=f(stiffness_scale),
            damping_scale=f(damping_scale),
            speed_scale=f(speed_scale),
            waypoint_jitter=f(jitter),
        ),
        obstacles=f(obstacles),
        obstacle_mask=jnp.asarray(mask),
        goal_tolerance=f(goal_tolerance),
        name=name,
        dt=dt,
        n_steps=n_steps,
        log_every=log_every,
    )


def loads(text: str, dtype=None) -> Scenario:
    """Parse TOML text into a validated scenario."""
    try:
        data = tomllib.loads(text)
    except tomllib.TOMLDecodeError as error:
        raise ConfigError("scenario", str(error), "must be valid TOML") from None
    return from_dict(data, dtype)


def load(path_or_name: str | Path, dtype=None) -> Scenario:
    """A scenario from a TOML file, or a built-in one by name (see `BUILTIN`)."""
    if str(path_or_name) in BUILTIN:
        return builtin(str(path_or_name), dtype)
    path = Path(path_or_name)
    if not path.is_file():
        raise ConfigError("scenario", str(path_or_name), f"not a file nor one of {BUILTIN}")
    return loads(path.read_text(), dtype)


def builtin_text(name: str) -> str:
    """The TOML text of a built-in scenario."""
    if name not in BUILTIN:
        raise ConfigError("scenario", name, f"built-in scenarios are {BUILTIN}")
    return (importlib.resources.files("jaxwbc") / "assets" / f"{name}.toml").read_text()


def builtin(name: str, dtype=None) -> Scenario:
    """A built-in scenario: `corridor`, `obstacle`, `outreach` or `straight`."""
    return loads(builtin_text(name), dtype)
