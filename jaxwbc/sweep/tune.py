"""Tuning of the controller through the whole closed loop: a population of starts
descended by gradient (optax); the baselines are `jaxwbc.sweep.search`, and
`jaxwbc.sweep.tune_run` runs either, writing the outputs below.

A run's loss (`loss_of_metrics`, the one definition: the descent, the baselines and the
ranking of a sweep by `--sweep DIR` all use it) is

    w_effort effort_mean + w_tracking tracking_error_rms
    + w_tank softplus((eps + tank_margin - tank_min) / tank_margin)   (tank depletion)
    + w_violation (sum of the worst CBF violations)                    (slack use)
    + w_faults qp_faults
    + w_oscillation max(0, oscillation_index_max - 3 N)                (ringing)
    + sum over the spec's [loss] table of weight x metric (a time metric of a run that
      did not finish counts the whole duration),

and a setting's loss over a batch of operator draws is robust (`robust_loss`): the mean
plus w_cvar times the CVaR, the mean of the worst `cvar_share` of the draws, so that a
setting good on average but ringing with one operator in fifty loses. The gradient goes
through the QP's implicit gradient, rematerialised per control step (`jax.checkpoint`),
so memory stays bounded for 20-30 s rollouts. (`qp_faults` is a count: its gradient is
zero; it only shows in the value.)

The tuned coordinates (`COORDINATES`, at most 18): the four adaptation gains and the
law's lag, the clamps of M and D as multiples of M_f and D_f, the linear mass floor as a
share of the held load's mass, R1 and R2, the four barrier gains and the wheel and joint
blocks of the cost weights W. Every optimiser step stays
valid by construction (`Coordinate`: sigmoid, softplus, 1 + softplus, R2 = R1 +
softplus). The descent is safeguarded: the gradient's global norm is clipped, the
learning rate follows a cosine schedule to a tenth, a start whose loss is non-finite or
above `divergence` times its first one is restarted from its best point (after
`restarts` restarts it is dropped and held there), and every start's loss at its start
and its end on the same selection draws is reported, with the starts that ended above.

Spec (TOML, read by `TuneSpec.load`; no file: `DEFAULT_SPEC`), every key optional:

    scenario = "straight"      # built-in name or scenario file
    plant = "kinematic"        # "mjx", or a list: ["kinematic", "mjx"] runs every draw
                               # on each, and the robust loss spans all their runs
    duration = 6.0             # s: override the scenario's duration
    sensor_delay = 0.0         # s, whole control periods: every reading that old (tune
                               # for a robot whose F/T and joint streams arrive late); a
                               # list, [0.0, 0.004], runs every draw at each delay (on
                               # each plant), and the robust loss spans all their runs
    tune = ["alpha_a", "alpha_d", "beta", "eta"]   # names of COORDINATES
    steps = 30
    learning_rate = 0.05       # in the unconstrained coordinates z (peak of the schedule)
    optimizer = "adam"         # "adam" or "sgd"
    schedule = "cosine"        # or "constant"
    clip_norm = 1.0            # global norm of the gradient in z
    divergence = 10.0          # restart a start above this many times its first loss
    restarts = 2               # ... this many times, then drop it
    randomisations = 4         # operator draws per step (new draws every step)
    population = 1             # starts descended at once (Halton over [start.NAME])
    selection_draws = 8        # draws on which the final starts are compared
    method = "cmaes"           # what writes tuned_params.json: "gradient", or a baseline
                               # of jaxwbc.sweep.search ("halton", "random", "cmaes");
                               # CMA-ES by default: it won at equal compute (docs/results.md)
    budget = 1e5               # simulated s of a baseline run alone (default: the
                               # population's compute at GRADIENT_COST)
    held_out = 8               # draws never used in training, for the final report
    evaluation_draws = 0       # held-out draws of the final paired evaluation
    seed = 0
    [weights]
    effort = 1.0
    tracking = 10.0
    tank = 10.0
    violation = 1e3
    faults = 1.0
    tank_margin = 0.5          # J
    oscillation = 10.0         # per N of the index above the evaluation's threshold
    cvar = 1.0                 # weight of the CVaR ...
    cvar_share = 0.1           # ... of this share of the worst draws
    [loss]                     # extra terms: any scalar Metrics field and its weight
    effort_impulse = 0.1
    [start.alpha_a]            # the box of a coordinate's starts (and of the baselines)
    low = 0.5
    high = 20.0

Output directory: checkpoint.npz (z, optimiser state, the safeguard's state, step, loss
history, written atomically after every step; `--resume` continues from it),
tuned_params.json (loadable by `jaxwbc export --params`), report.json (loss curve, tuned
values, the population's starts and ends, restarts and drops, its compute, held-out
metrics of the defaults (`Params.default()`), the best sweep setting if `--sweep DIR` is
given, and the tuned setting), loss.png, with `evaluation_draws` evaluation/ (`jaxwbc evaluate`'s
files), and with `--baselines` comparison.json and comparison.md.
"""

from __future__ import annotations

import csv
import dataclasses
import functools
import io
import json
import math
import time
from collections.abc import Mapping
from pathlib import Path

import jax
import jax.numpy as jnp
import numpy as np

from jaxwbc import files, tables
from jaxwbc.control.controller import Params
from jaxwbc.control.oscillation import DETECTION_THRESHOLD
from jaxwbc.errors import ConfigError
from jaxwbc.sim import loop
from jaxwbc.sim import scenario as scenario_lib
from jaxwbc.sim.batch import devices_for, draw_keys, split_over
from jaxwbc.sim.metrics import Metrics
from jaxwbc.sim.plants import DEFAULT_PLANT, PLANTS, make_plant
from jaxwbc.spec_file import SpecFile
from jaxwbc.sweep import spec as sweep_spec_lib
from jaxwbc.sweep.spec import halton

_KEYS = {"scenario", "plant", "duration", "sensor_delay", "tune", "steps", "learning_rate",
         "optimizer",
         "randomisations", "held_out", "seed", "weights", "loss", "population", "start",
         "evaluation_draws", "clip_norm", "schedule", "divergence", "restarts",
         "selection_draws", "method", "budget"}  # fmt: skip
METHODS = ("gradient", "halton", "random", "cmaes")
GRADIENT_COST = 8.6
"""A gradient rollout's cost in forward rollouts, for a search run alone without a
`budget`: measured by `sweeps/tune_robust.toml`'s run (16 starts x 6 draws of 10 s, two
cores shared with other runs, 2026-12-17; 5.3 on 0.6 s rollouts). On an idle machine it
was 5.9 there and 6.6 on the shuttle (2026-12-22), so a search alone gets somewhat more
than the population's compute; a run with `--baselines` measures its own."""
_WEIGHTS = {"effort": 1.0, "tracking": 10.0, "tank": 10.0, "violation": 1e3, "faults": 1.0,
            "tank_margin": 0.5, "oscillation": 10.0, "cvar": 1.0,
            "cvar_share": 0.1}  # fmt: skip


@dataclasses.dataclass(frozen=True)
class Coordinate:
    """One tuned coordinate: the `Params` field it sets, the box its starts (and the
    baselines' search) are placed in, and the map from an unconstrained z that keeps
    every setting valid whatever z is.

    `bound` is "positive" (softplus(z)), "unit" (sigmoid(z), in (0, 1)), "above_one"
    (1 + softplus(z)) or "outer_radius" (R1 + softplus(z) when R1 is tuned too, so
    R1 < R2). A coordinate `relative_to` another field is a multiple of it, set on every
    entry (the clamps of M and D as multiples of M_f and D_f: below 1 for a lower clamp,
    above for an upper one, which is what `Params` requires). One with `entries` sets
    those entries of a vector field (the wheel and the joint blocks of W).
    """

    field: str
    low: float
    high: float
    bound: str = "positive"
    relative_to: str | None = None
    entries: tuple[int, ...] | None = None
    unit: str = ""


_WHEELS, _JOINTS = (0, 1), (2, 3, 4, 5, 6, 7)
_M_F, _D_F = "mass_default", "damping_default"
COORDINATES = {
    "alpha_a": Coordinate("alpha_a", 0.5, 20.0, unit="N s^3/m^2"),
    "alpha_d": Coordinate("alpha_d", 0.5, 40.0, unit="N s^3/m^2"),
    "beta": Coordinate("beta", 0.05, 0.95, "unit"),
    "eta": Coordinate("eta", 0.02, 2.0),
    "smoothing": Coordinate("smoothing", 0.002, 0.05, unit="s"),
    "mass_min": Coordinate("mass_min", 0.1, 0.9, "unit", _M_F, unit="x M_f"),
    "mass_max": Coordinate("mass_max", 1.5, 6.0, "above_one", _M_F, unit="x M_f"),
    "damping_min": Coordinate("damping_min", 0.1, 0.9, "unit", _D_F, unit="x D_f"),
    "damping_max": Coordinate("damping_max", 1.5, 8.0, "above_one", _D_F, unit="x D_f"),
    "load_mass_floor": Coordinate("load_mass_floor", 0.3, 1.2, unit="x load mass"),
    "inner_radius": Coordinate("inner_radius", 0.3, 0.45, unit="m"),
    "outer_radius": Coordinate("outer_radius", 0.9, 1.2, "outer_radius", unit="m"),
    "gain_safety": Coordinate("gain_safety", 0.5, 5.0, unit="1/s"),
    "gain_inner_cylinder": Coordinate("gain_inner_cylinder", 1.0, 10.0, unit="1/s"),
    "gain_outer_cylinder": Coordinate("gain_outer_cylinder", 1.0, 10.0, unit="1/s"),
    "gain_joint_limits": Coordinate("gain_joint_limits", 1.0, 10.0, unit="1/s"),
    "wheel_weight": Coordinate("qdot_weight", 0.0005, 0.02, entries=_WHEELS),
    "joint_weight": Coordinate("qdot_weight", 0.5, 2.0, entries=_JOINTS),
}
TUNABLE = tuple(COORDINATES)
START_RANGES = {name: (c.low, c.high) for name, c in COORDINATES.items()}


_DEFAULT_TUNE = ("alpha_a", "alpha_d", "beta", "eta")
DEFAULT_SPEC = """
# The default tuning: the four adaptation gains on a straight walk; every other key takes
# its default (the module docstring).
tune = ["alpha_a", "alpha_d", "beta", "eta"]
"""


@dataclasses.dataclass(frozen=True)
class TuneSpec(SpecFile):
    KEY = "tune"
    DEFAULT = DEFAULT_SPEC

    scenario: str = "straight"
    plants: tuple[str, ...] = (DEFAULT_PLANT,)  # every draw runs on each
    duration: float | None = 6.0
    # s: the age of every reading (`Scenario.replace`); every draw runs at each
    sensor_delay: tuple[float, ...] = (0.0,)
    tune: tuple[str, ...] = _DEFAULT_TUNE
    steps: int = 30
    learning_rate: float = 0.05
    optimizer: str = "adam"
    randomisations: int = 4
    held_out: int = 8
    seed: int = 0
    weights: tuple[tuple[str, float], ...] = tuple(sorted(_WEIGHTS.items()))
    loss: tuple[tuple[str, float], ...] = ()  # extra terms: (Metrics field, weight)
    population: int = 1  # starts descended at once (1: from the defaults)
    # (coordinate, low, high) of the starts and of the baselines' search, one per `tune`
    start: tuple[tuple[str, float, float], ...] = tuple(
        (name, *START_RANGES[name]) for name in _DEFAULT_TUNE
    )
    evaluation_draws: int = 0  # held-out draws of the final paired evaluation (0: none)
    clip_norm: float = 1.0  # the gradient's global norm is clipped to this (in z)
    schedule: str = "cosine"  # the learning rate: "cosine" (to a tenth) or "constant"
    divergence: float = 10.0  # a start above this many times its first loss diverged
    restarts: int = 2  # restarts from its best point before a diverging start is dropped
    selection_draws: int = 8  # draws on which the final starts are compared
    method: str = "cmaes"  # what writes tuned_params.json: "gradient" or a baseline
    budget: float | None = None  # simulated s of a baseline run alone (None: the
    #   population's steps x starts x draws x runs per draw x duration x GRADIENT_COST)

    @classmethod
    def from_dict(cls, data: dict, source: str = "tuning spec") -> TuneSpec:
        return _from_dict(data, source)

    @property
    def runs_per_draw(self) -> int:
        """Rollouts of one operator draw: one per plant and reading delay."""
        return len(self.plants) * len(self.sensor_delay)


def _from_dict(data: dict, source: str) -> TuneSpec:
    top = tables.Table(data, allowed=_KEYS)
    raw = top.get("tune", list(TuneSpec.tune))
    if not isinstance(raw, list) or not raw or len(set(map(str, raw))) != len(raw):
        raise ConfigError("tune", raw, "a non-empty list of distinct fields")
    for name in raw:
        if name not in TUNABLE:
            raise ConfigError("tune", name, f"coordinates among {TUNABLE}")
    weights_table = top.table("weights", _WEIGHTS)
    weights = {key: weights_table.number(key, default, ge=0) for key, default in _WEIGHTS.items()}
    if weights["tank_margin"] <= 0:
        raise ConfigError("weights.tank_margin", weights["tank_margin"], "must be > 0 (J)")
    if not 0 < weights["cvar_share"] <= 1:
        raise ConfigError("weights.cvar_share", weights["cvar_share"], "must be in (0, 1]")
    duration = top.get("duration", TuneSpec.duration)

    scalar_metrics = [
        n for n in Metrics._fields if n not in ("joint_speed_peak", "wheel_speed_peak")
    ]
    loss_table = top.table("loss", scalar_metrics)
    loss = tuple(sorted((k, loss_table.number(k, None, ge=0)) for k in loss_table.data))
    population = top.integer("population", 1, ge=1)
    start_table = top.table("start", raw)
    start = []
    for name in raw:
        low, high = START_RANGES[name]
        if name in start_table:
            bounds = tables.Table(start_table.get(name), f"start.{name}.", {"low", "high"})
            low, high = bounds.number("low", low), bounds.number("high", high)
            if not low < high:
                raise ConfigError(f"start.{name}.high", high, f"must be > low = {low}")
            bound = COORDINATES[name].bound
            if bound == "unit" and not 0 < low < high < 1:
                raise ConfigError(f"start.{name}", [low, high], "must lie inside (0, 1)")
            if bound == "above_one" and low <= 1:
                raise ConfigError(f"start.{name}.low", low, "must be > 1")
            if bound == "positive" and low <= 0:
                raise ConfigError(f"start.{name}.low", low, "must be > 0")
        start.append((name, low, high))
    return TuneSpec(
        scenario=top.string("scenario", TuneSpec.scenario),
        plants=_plants(top.get("plant", DEFAULT_PLANT), PLANTS),
        duration=None if duration is None else top.number("duration", duration, gt=0),
        sensor_delay=_delays(top.get("sensor_delay", 0.0)),
        tune=tuple(raw),
        steps=top.integer("steps", TuneSpec.steps, ge=1),
        learning_rate=top.number("learning_rate", TuneSpec.learning_rate, gt=0),
        optimizer=top.choice("optimizer", TuneSpec.optimizer, ("adam", "sgd")),
        randomisations=top.integer("randomisations", TuneSpec.randomisations, ge=1),
        held_out=top.integer("held_out", TuneSpec.held_out, ge=1),
        seed=top.integer("seed", TuneSpec.seed, ge=0),
        weights=tuple(sorted(weights.items())),
        loss=loss,
        population=population,
        start=tuple(start),
        evaluation_draws=top.integer("evaluation_draws", 0, ge=0),
        clip_norm=top.number("clip_norm", TuneSpec.clip_norm, gt=0),
        schedule=top.choice("schedule", TuneSpec.schedule, ("cosine", "constant")),
        divergence=top.number("divergence", TuneSpec.divergence, gt=1),
        restarts=top.integer("restarts", TuneSpec.restarts, ge=0),
        selection_draws=top.integer("selection_draws", TuneSpec.selection_draws, ge=1),
        method=top.choice("method", TuneSpec.method, METHODS),
        budget=top.optional_number("budget", gt=0),
    )


def _delays(value) -> tuple[float, ...]:
    """The spec's `sensor_delay`: one number >= 0 (s) or a non-empty list of distinct ones."""
    delays = value if isinstance(value, list) else [value]
    if (
        not delays
        or any(isinstance(d, bool) or not isinstance(d, int | float) for d in delays)
        or not all(math.isfinite(d) and d >= 0 for d in delays)
        or len(set(delays)) != len(delays)
    ):
        raise ConfigError("sensor_delay", value, "a number >= 0 (s) or a list of distinct ones")
    return tuple(float(d) for d in delays)


def _plants(value, options: tuple[str, ...]) -> tuple[str, ...]:
    """The spec's `plant`: one name or a non-empty list of distinct names."""
    names = [value] if isinstance(value, str) else value
    if (
        not isinstance(names, list)
        or not names
        or len(set(map(str, names))) != len(names)
        or any(name not in options for name in names)
    ):
        raise ConfigError("plant", value, f"one of {options} or a list of distinct ones")
    return tuple(names)


# --- reparameterisation ------------------------------------------------------------------


def _softplus_inverse(y):
    return y + np.log(-np.expm1(-y))


def coordinate_value(name: str, params) -> float:
    """The value of coordinate `name` in `params` (a multiple for a relative one: that of
    the first entry)."""
    coordinate = COORDINATES[name]
    value = np.asarray(params.get(coordinate.field), np.float64)
    if coordinate.relative_to is not None:
        return float(value.reshape(-1)[0] / np.asarray(params.get(coordinate.relative_to))[0])
    if coordinate.entries is not None:
        return float(value[coordinate.entries[0]])
    return float(value)


def _z_of_value(spec: TuneSpec, name: str, value: float, inner_radius: float) -> float:
    bound = COORDINATES[name].bound
    if bound == "unit":
        return float(np.log(value / (1 - value)))
    if bound == "above_one":
        return float(_softplus_inverse(max(value - 1, 1e-6)))
    if bound == "outer_radius" and "inner_radius" in spec.tune:
        return float(_softplus_inverse(value - inner_radius))
    return float(_softplus_inverse(max(value, 1e-6)))


def to_unconstrained(spec: TuneSpec, params) -> np.ndarray:
    """z such that `from_unconstrained(spec, z, params)` returns `params`' tuned values."""
    inner = coordinate_value("inner_radius", params)
    return np.asarray([_z_of_value(spec, n, coordinate_value(n, params), inner)
                       for n in spec.tune])  # fmt: skip


def values_to_unconstrained(spec: TuneSpec, values: np.ndarray) -> np.ndarray:
    """(..., tuned) z of coordinate values (a box point of the starts or the baselines)."""
    values = np.asarray(values, np.float64)
    flat = values.reshape(-1, len(spec.tune))
    inner = spec.tune.index("inner_radius") if "inner_radius" in spec.tune else None
    z = np.empty_like(flat)
    for row, point in enumerate(flat):
        if inner is not None and "outer_radius" in spec.tune:
            outer = spec.tune.index("outer_radius")
            point = point.copy()
            point[outer] = max(point[outer], point[inner] + 0.05)
        r1 = point[inner] if inner is not None else 0.0
        z[row] = [_z_of_value(spec, n, v, r1) for n, v in zip(spec.tune, point, strict=True)]
    return z.reshape(values.shape)


def start_box(spec: TuneSpec) -> tuple[np.ndarray, np.ndarray]:
    """(low, high) of the coordinates' boxes: where starts and the baselines search."""
    return (np.array([low for _, low, _ in spec.start]),
            np.array([high for _, _, high in spec.start]))  # fmt: skip


def population_starts(spec: TuneSpec, params) -> np.ndarray:
    """(population, tuned) starting z: the defaults for a population of 1, else
    scrambled Halton points over the `start` ranges (each start a valid setting)."""
    if spec.population == 1:
        return to_unconstrained(spec, params)[None, :]

    low, high = start_box(spec)
    unit = halton(spec.population, len(spec.tune), spec.seed)
    return values_to_unconstrained(spec, low + unit * (high - low))


def from_unconstrained(spec: TuneSpec, z, params):
    """`params` with the tuned coordinates set from z: always a valid setting."""
    dtype = params.admittance.alpha_a.dtype
    values = {}
    for i, name in enumerate(spec.tune):
        bound = COORDINATES[name].bound
        if bound == "unit":
            values[name] = jax.nn.sigmoid(z[i])
        elif bound == "above_one":
            values[name] = 1 + jax.nn.softplus(z[i])
        else:
            values[name] = jax.nn.softplus(z[i])
    if "outer_radius" in values and "inner_radius" in values:
        values["outer_radius"] = values["inner_radius"] + values["outer_radius"]
    fields = {}
    for name, value in values.items():
        coordinate = COORDINATES[name]
        value = jnp.asarray(value, dtype)
        if coordinate.relative_to is not None:
            fields[coordinate.field] = value * params.get(coordinate.relative_to)
        elif coordinate.entries is not None:
            current = fields.get(coordinate.field, params.get(coordinate.field))
            fields[coordinate.field] = current.at[jnp.asarray(coordinate.entries)].set(value)
        else:
            fields[coordinate.field] = value
    return params.replace(**fields)


# --- loss ----------------------------------------------------------------------------


def loss_of_metrics(spec: TuneSpec, metrics: Mapping, energy_min, duration):
    """The loss of runs from their metrics: the module docstring's sum plus the spec's
    `[loss]` terms. The one definition of a run's loss: the descent applies it to a
    rollout's `Metrics` (traced), `best_sweep` to a sweep's results.csv columns
    (elementwise), and `robust_loss` combines it over draws.

    Args:
        spec: the tuning spec (its `weights` and `loss`).
        metrics: {Metrics field: value}, each a scalar or a (settings,) column.
        energy_min: J, the tank's floor eps, broadcastable to the metrics.
        duration: s, what a time metric of a run that did not finish (inf) counts.

    Returns:
        The loss, shaped as the metrics.
    """

    w = dict(spec.weights)
    get = lambda name: jnp.asarray(metrics[name])  # noqa: E731
    dtype = get("effort_mean").dtype
    violation = sum(get(f"violation_{barrier}") for barrier in
                    ("safety", "inner_cylinder", "outer_cylinder", "joint_limits"))  # fmt: skip
    margin = w["tank_margin"]
    depletion = jax.nn.softplus((energy_min + margin - get("tank_min")) / margin)
    # the observer's index above the evaluation's threshold: a draw that rings pays for
    # every newton of it, so one operator in fifty who shakes the plank shows in the loss
    ringing = jnp.maximum(get("oscillation_index_max").astype(dtype) - DETECTION_THRESHOLD, 0)
    loss = (w["effort"] * get("effort_mean") + w["tracking"] * get("tracking_error_rms")
            + w["tank"] * depletion + w["violation"] * violation
            + w["faults"] * get("qp_faults").astype(dtype)
            + w["oscillation"] * ringing)  # fmt: skip
    for name, weight in spec.loss:
        value = get(name).astype(dtype)
        # not finished (inf) counts as the whole run; a never-entered stop as 0
        value = jnp.where(jnp.isfinite(value), value, duration)
        loss = loss + weight * value
    return loss


def robust_loss(spec: TuneSpec, losses):
    """The loss of a setting over draws, `losses` (..., draws): their mean plus `cvar`
    times their CVaR, the mean of the worst `cvar_share` of them (at least one), so that
    a setting good on average but bad with a few operators loses."""
    w = dict(spec.weights)
    n = losses.shape[-1]
    worst = jnp.sort(losses, axis=-1)[..., n - cvar_count(spec, n) :]
    return jnp.mean(losses, axis=-1) + w["cvar"] * jnp.mean(worst, axis=-1)


def cvar_count(spec: TuneSpec, draws: int) -> int:
    """How many of `draws` losses the CVaR averages."""
    return max(1, math.ceil(dict(spec.weights)["cvar_share"] * draws - 1e-9))


def make_loss(spec: TuneSpec):
    """(loss(z, keys), loss_of_params(params, keys), the defaults): each returns
    (the robust loss over the keys' operators, (each draw's loss, their metrics))."""

    simulations = _simulations(spec)
    base = Params.default()

    def one(params, key, scenario, plant):
        metrics = loop.rollout(scenario, params, plant, key, checkpoint=True)[0]
        loss = loss_of_metrics(spec, metrics._asdict(), params.tank.energy_min, scenario.duration)
        return loss, metrics

    def loss_of_params(params, keys):
        # the draws of every plant and delay in one batch: plant-major, then delay, so a
        # draw's runs are `len(keys)` apart, and the CVaR is over the worst runs of all
        runs = [jax.vmap(lambda key, s=scenario, p=plant: one(params, key, s, p))(keys)
                for scenario, plant in simulations]  # fmt: skip
        losses, metrics = jax.tree.map(lambda *x: jax.numpy.concatenate(x), *runs)
        return robust_loss(spec, losses), (losses, metrics)

    def loss(z, keys):
        return loss_of_params(from_unconstrained(spec, z, base), keys)

    return loss, loss_of_params, base


def _simulations(spec: TuneSpec) -> list:
    """[(scenario, plant)] that every draw runs: each plant at each reading delay,
    plant-major."""
    scenarios = [scenario_lib.load(spec.scenario, duration=spec.duration, sensor_delay=delay)
                 for delay in spec.sensor_delay]  # fmt: skip
    plants = [make_plant(name) for name in spec.plants]  # one MJX model, not one per delay
    return [(scenario, plant) for plant in plants for scenario in scenarios]


# key streams: training draws, held-out draws, selection draws, the baselines' draws
TRAIN, HELD_OUT, SELECTION, SEARCH = 0, 1, 2, 3


def _keys(spec: TuneSpec, purpose: int, index: int, count: int):
    return draw_keys(spec.seed, purpose, index, count=count)


def _optimizer(spec: TuneSpec):
    """Clipped (global norm, in z) then Adam or SGD on the spec's schedule."""
    import optax

    rate = spec.learning_rate
    if spec.schedule == "cosine":
        rate = optax.cosine_decay_schedule(spec.learning_rate, spec.steps, alpha=0.1)
    step = optax.sgd(rate) if spec.optimizer == "sgd" else optax.adam(rate)
    return optax.chain(optax.clip_by_global_norm(spec.clip_norm), step)


def _save_checkpoint(path: Path, spec: TuneSpec, z, opt_state, step, history, guard) -> None:
    leaves = jax.tree.leaves(opt_state)
    optimiser = {f"opt_{i}": np.asarray(leaf) for i, leaf in enumerate(leaves)}
    files.atomic_savez(path, spec=np.asarray(spec.to_json()), z=np.asarray(z), step=step,
                       history=np.asarray(history, np.float64),
                       guard=np.asarray(json.dumps(guard.to_json())), best_z=guard.best_z,
                       **optimiser)  # fmt: skip


@functools.cache
def _compiled(spec: TuneSpec, devices: tuple | None = None):
    """(loss, base params, jitted update, optimizer, jitted forward): one compile per spec
    and process. The starts are split over `devices` (default: the most of the local
    devices that split the population evenly)."""
    loss_fn, _, base = make_loss(spec)
    optimizer = _optimizer(spec)

    def total(z, keys):
        values = jax.vmap(lambda one: loss_fn(one, keys)[0])(z)
        return jnp.sum(values), values

    def step(z, opt_state, keys):
        # Every start takes its own step on the same draws. The starts do not interact,
        # so the gradient of their sum is each start's own gradient (bit for bit, measured),
        # and batching before differentiating spares the tracing of the differentiated
        # loop's batching, whose scans find their batched carries by fixed points.
        (_, values), grad = jax.value_and_grad(total, has_aux=True)(z, keys)
        updates, opt_state = jax.vmap(optimizer.update)(grad, opt_state, z)
        return z + updates, opt_state, values

    # the robust loss and each draw's loss of a batch of settings (no gradient)
    def losses(z, keys):
        return jax.vmap(lambda one: (lambda r: (r[0], r[1][0]))(loss_fn(one, keys)))(z)

    # One XLA CPU device runs on about one core: the starts are split over the devices
    # (`jaxwbc tune` makes one per core), each device descending its share on all draws.
    devices = devices_for(spec.population) if devices is None else list(devices)
    update = split_over(step, devices, whole=(2,))
    forward = split_over(losses, devices, whole=(1,))
    return loss_fn, base, update, optimizer, forward


@dataclasses.dataclass
class _Guard:
    """The population's safeguard: each start's best point and loss so far, its first
    loss, its restarts, whether it was dropped, and what happened (the report's log)."""

    best_z: np.ndarray
    best_loss: np.ndarray
    first_loss: np.ndarray
    restarts: np.ndarray
    dropped: np.ndarray
    events: list

    @classmethod
    def start(cls, z) -> _Guard:
        n = len(z)
        return cls(np.array(z, np.float64), np.full(n, np.inf), np.full(n, np.nan),
                   np.zeros(n, np.int64), np.zeros(n, bool), [])  # fmt: skip

    def to_json(self) -> dict:
        return {"best_loss": self.best_loss.tolist(), "first_loss": self.first_loss.tolist(),
                "restarts": self.restarts.tolist(), "dropped": self.dropped.tolist(),
                "events": self.events}  # fmt: skip

    @classmethod
    def from_saved(cls, saved) -> _Guard:
        data = files.parse_json(str(saved["guard"]), "checkpoint.npz guard")
        return cls(np.asarray(saved["best_z"]), np.asarray(data["best_loss"], np.float64),
                   np.asarray(data["first_loss"], np.float64),
                   np.asarray(data["restarts"], np.int64), np.asarray(data["dropped"], bool),
                   data["events"])  # fmt: skip

    def check(self, spec: TuneSpec, step: int, z_before, value, z_after) -> np.ndarray:
        """Record the step's losses (of `z_before`); return the starts to reset to their
        best point: a non-finite loss or step, or a loss above `divergence` times the
        start's first one. A start reset more than `restarts` times is dropped (held at
        its best point from then on)."""
        value = np.asarray(value, np.float64)
        first = np.isnan(self.first_loss)
        self.first_loss[first] = value[first]
        improved = np.isfinite(value) & (value < self.best_loss) & ~self.dropped
        self.best_loss[improved] = value[improved]
        self.best_z[improved] = np.asarray(z_before)[improved]
        bad = ~np.isfinite(value) | ~np.all(np.isfinite(np.asarray(z_after)), axis=1)
        bad |= value > spec.divergence * np.abs(self.first_loss)
        bad &= ~self.dropped
        for i in np.flatnonzero(bad):
            self.restarts[i] += 1
            drop = self.restarts[i] > spec.restarts
            self.dropped[i] |= drop
            action = "dropped" if drop else "restarted from its best"
            self.events.append({"step": step, "start": int(i), "loss": float(value[i]),
                                "action": action})  # fmt: skip
        return bad | self.dropped


def _descend(spec: TuneSpec, out: Path, resume: bool, progress: bool):
    """The gradient population, checkpointed every step: (report, its pick, history)."""
    from tqdm import tqdm

    _, base, update, optimizer, forward = _compiled(spec)
    z = jnp.asarray(population_starts(spec, base))
    starts = np.asarray(z)
    opt_state = jax.vmap(optimizer.init)(z)
    step, history, guard, seconds = 0, [], _Guard.start(starts), 0.0
    checkpoint = out / "checkpoint.npz"
    if checkpoint.exists():
        if not resume:
            raise ConfigError("--out", str(out), "holds a tuning already: pass --resume")
        saved = np.load(checkpoint)
        if str(saved["spec"]) != spec.to_json():
            raise ConfigError("--resume", str(out), "the spec differs from the checkpoint's")
        z = jnp.asarray(saved["z"])
        treedef = jax.tree.structure(opt_state)
        opt_state = jax.tree.unflatten(
            treedef, [jnp.asarray(saved[f"opt_{i}"]) for i in range(treedef.num_leaves)]
        )
        step, history = int(saved["step"]), list(saved["history"])
        guard = _Guard.from_saved(saved)

    bar = tqdm(total=spec.steps, initial=step, unit="step", disable=not progress)
    step_seconds = []
    while step < spec.steps:
        began = time.perf_counter()
        z_after, state_after, value = update(
            z, opt_state, _keys(spec, TRAIN, step, spec.randomisations)
        )
        value = np.asarray(value, np.float64)
        step_seconds.append(time.perf_counter() - began)
        reset = guard.check(spec, step, z, value, z_after)
        if reset.any():
            fresh = jax.vmap(optimizer.init)(jnp.asarray(guard.best_z))
            keep = jnp.asarray(~reset)
            z_after = jnp.where(keep[:, None], z_after, jnp.asarray(guard.best_z))
            state_after = jax.tree.map(functools.partial(_where_rows, keep), state_after, fresh)
        z, opt_state = z_after, state_after
        step += 1
        history.append(value.tolist())
        _save_checkpoint(checkpoint, spec, z, opt_state, step, history, guard)
        bar.update(1)
        bar.set_postfix(loss=f"{float(np.nanmin(value)):.4g}")
    bar.close()
    seconds = float(np.sum(step_seconds))

    # every start, where it began and where it ended, on the same selection draws
    selection_keys = _keys(spec, SELECTION, 0, spec.selection_draws)
    initial_loss = np.asarray(forward(jnp.asarray(starts), selection_keys)[0], np.float64)
    began = time.perf_counter()  # the second call: compiled, so a forward pass's cost
    final_loss = np.asarray(forward(z, selection_keys)[0], np.float64)
    forward_seconds = time.perf_counter() - began
    finite = np.where(np.isfinite(final_loss), final_loss, np.inf)
    best = int(np.argmin(finite))
    tuned = from_unconstrained(spec, z[best], base).validate()
    curve = [float(np.nanmin(losses)) for losses in history]
    report = {"loss": curve, "tuned": {n: coordinate_value(n, tuned) for n in spec.tune}}
    above = [int(i) for i in np.flatnonzero(~(final_loss <= initial_loss))]
    report["population"] = {
        "starts": spec.population,
        "best_start": best,
        "selection_loss": {"initial": initial_loss.tolist(), "final": final_loss.tolist()},
        "ended_above_start": above,
        "restarts": guard.events,
        "dropped": [int(i) for i in np.flatnonzero(guard.dropped)],
    }  # fmt: skip
    if spec.population > 1:
        optima = [from_unconstrained(spec, z[i], base) for i in range(len(z))]
        values = {n: [coordinate_value(n, o) for o in optima] for n in spec.tune}
        report["population"]["optima"] = {
            n: {"min": min(v), "median": float(np.median(v)), "max": max(v)}
            for n, v in values.items()
        }
    report["compute"] = _compute(spec, step_seconds, forward_seconds, seconds)
    return report, tuned, history


def _where_rows(keep, new, old):
    """`new` where `keep` (one flag per start, the leading axis), else `old`."""
    return jnp.where(keep.reshape((-1,) + (1,) * (new.ndim - 1)), new, old)


def _compute(spec: TuneSpec, step_seconds, forward_seconds: float, seconds: float) -> dict:
    """The gradient population's compute in simulated seconds: every rollout's duration,
    a gradient pass at its cost relative to a forward pass measured in this run (a step's
    wall time per rollout over the selection's), and the two selection passes."""
    duration, runs = _duration(spec.scenario, spec.duration), spec.runs_per_draw
    per_gradient = (np.median(step_seconds[1:] or step_seconds or [np.nan])
                    / (spec.population * spec.randomisations * runs))  # fmt: skip
    per_forward = forward_seconds / (spec.population * spec.selection_draws * runs)
    ratio = float(per_gradient / per_forward) if per_forward > 0 else float("nan")
    gradient_runs = spec.steps * spec.population * spec.randomisations * runs
    forward_runs = 2 * spec.population * spec.selection_draws * runs
    return {
        "gradient_cost": ratio,  # one gradient rollout in forward rollouts
        "gradient_rollouts": gradient_runs,
        "forward_rollouts": forward_runs,
        "simulated_seconds": float(duration * (gradient_runs * ratio + forward_runs)),
        "wall_seconds": seconds + 2 * forward_seconds,
    }


def best_sweep(spec: TuneSpec, sweep: str | Path):
    """(Params, record) of the finished sweep's setting that minimises `spec`'s loss.

    The loss is `loss_of_metrics` on the sweep's results.csv columns, so the sweep is
    ranked by what the tuning minimises. A sweep's metrics are means over its
    randomisations (one: the nominal operator), so with more than one the sweep's value
    is the loss of the mean metrics: the same as the mean loss for the linear terms, not
    for the tank penalty or a run that did not finish. The sweep must have run the same
    scenario, duration and plant as `spec` (else `ConfigError` naming both). Read before
    the first optimiser step, so a wrong `--sweep DIR` fails at once.
    """

    folder = Path(sweep)
    text = files.read_text(folder / "spec.json", "sweep spec (is --sweep a sweep directory?)")
    swept = sweep_spec_lib.SweepSpec.from_json(text)
    theirs = _runs(swept.scenario, swept.duration, swept.plant)
    ours = _runs(spec.scenario, spec.duration, spec.plants, spec.sensor_delay)
    if theirs != ours:
        raise ConfigError(
            "--sweep",
            str(sweep),
            f"the sweep ran {theirs}, the tuning spec runs {ours}; rank a sweep of the same runs",
        )
    columns = _read_columns(folder / "results.csv", swept.settings)
    batch = sweep_spec_lib.batch_params(swept)
    eps, duration = np.asarray(batch.tank.energy_min), _duration(spec.scenario, spec.duration)
    losses = np.asarray(loss_of_metrics(spec, columns, eps, duration))
    if not np.isfinite(losses).any():
        raise ConfigError("--sweep", str(sweep), "no setting with a finite loss")
    pick = int(np.nanargmin(np.where(np.isfinite(losses), losses, np.nan)))
    params = jax.tree.map(lambda x: x[pick], batch)
    record = {"directory": str(sweep), "settings": swept.settings, "setting": pick,
              "loss": float(losses[pick]),
              **{axis.field: float(params.get(axis.field)) for axis in swept.axes}}  # fmt: skip
    return params, record


def _duration(scenario: str, duration: float | None) -> float:
    """s: a spec's duration, or its scenario's when the spec does not override it."""
    return float(scenario_lib.load(scenario).duration if duration is None else duration)


def _runs(
    scenario: str, duration: float | None, plant: str | tuple[str, ...], sensor_delay=(0.0,)
) -> str:
    """What a spec simulates, in words: the scenario, its duration (s), the plant(s), the
    readings' delays (a sweep's are present)."""
    return (f"scenario {scenario!r} for {_duration(scenario, duration):g} s on the "
            f"{_runs_on(plant)}{_delays_in_words(sensor_delay)}")  # fmt: skip


def _delays_in_words(sensor_delay) -> str:
    """' with readings 0 and 4 ms old' ('' where every reading is present)."""
    ages = " and ".join(f"{1e3 * d:g}" for d in sensor_delay)
    return f" with readings {ages} ms old" if any(sensor_delay) else ""


def _runs_on(plant: str | tuple[str, ...] | list[str]) -> str:
    """'kinematic plant', 'kinematic and mjx plants'."""
    names = [plant] if isinstance(plant, str) else list(plant)
    return " and ".join(names) + (" plant" if len(names) == 1 else " plants")


def _read_columns(path: Path, settings: int) -> dict[str, np.ndarray]:
    """{column: (settings,) float64} of a finished sweep's results.csv."""
    rows = list(csv.DictReader(io.StringIO(files.read_text(path, "sweep results"))))
    if len(rows) != settings:
        raise ConfigError("--sweep", str(path.parent), f"{len(rows)} of {settings} settings: "
                          "finish it first (jaxwbc sweep --resume)")  # fmt: skip
    return {name: np.array([float(row[name]) for row in rows]) for name in rows[0]}


@functools.cache
def held_out_loss(spec: TuneSpec):
    """Jitted params -> (robust loss, (each draw's loss, metrics)) on the held-out draws,
    which training never sees: one compile per spec and process, shared by the tuning's
    report and the baselines' table."""
    keys = _keys(spec, HELD_OUT, 0, spec.held_out)
    loss_of_params = make_loss(spec)[1]
    return jax.jit(lambda params: loss_of_params(params, keys))
