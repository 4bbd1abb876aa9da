"""Sweep specifications: which `Params` fields vary, how, over which scenario.

A spec is data (TOML, read by `SweepSpec.load`; `jaxwbc.spec_file`), validated eagerly:
an unknown key, an unknown or non-scalar `Params` field, an empty range or a setting
that `Params.validate` rejects raises `jaxwbc.ConfigError` naming it, before anything is
compiled. Without a file, the sweep is `DEFAULT_SPEC`. Every key:

    scenario = "corridor"       # built-in name or path of a scenario TOML file
    plant = "kinematic"         # or "mjx"
    design = "halton"           # "grid", "halton" (space-filling) or "latin"
    settings = 1024             # number of settings (grid: the product of the counts)
    randomisations = 1          # operator randomisations per setting (mean of metrics)
    seed = 0
    chunk = 256                 # settings per compiled batch (a multiple of the devices)
    duration = 26.0             # optional: override the scenario's duration (s)
    [vary.alpha_a]              # one table per varied field
    low = 0.0
    high = 30.0
    scale = "linear"            # or "log" (low > 0)
    count = 4                   # grid only: values per axis
    [vary.beta]
    values = [0.2, 0.5, 0.8]    # explicit values (grid only)
    [fixed]                     # optional: other Params overrides for every setting
    eta = 0.3
"""

from __future__ import annotations

import dataclasses
import itertools

import jax
import jax.numpy as jnp
import numpy as np

from jaxwbc import tables
from jaxwbc.control.controller import Params
from jaxwbc.errors import ConfigError
from jaxwbc.sim.plants import DEFAULT_PLANT, PLANTS
from jaxwbc.spec_file import SpecFile

DESIGNS = ("grid", "halton", "latin")
_TOP_KEYS = {
    "scenario", "plant", "design", "settings", "randomisations", "seed", "chunk",
    "duration", "vary", "fixed",
}  # fmt: skip
_VARY_KEYS = {"low", "high", "scale", "count", "values"}

DEFAULT_SPEC = """
# The default sweep: the four adaptation gains on the shuttle, ten stops with 90 degree
# turns walked by the goal-directed operator (where the gains matter: on the corridor
# with the scripted operator the mean effort spanned only 7.7-8.7 N over the settings).
scenario = "shuttle"
plant = "kinematic"
design = "halton"
settings = 512
randomisations = 1
seed = 0
chunk = 256

[vary.alpha_a]
low = 0.0
high = 20.0
[vary.alpha_d]
low = 0.0
high = 40.0
[vary.beta]
low = 0.05
high = 0.95
[vary.eta]
low = 0.02
high = 2.0
scale = "log"
"""


@dataclasses.dataclass(frozen=True)
class Axis:
    """One varied field: either a range (low, high, scale) or explicit values."""

    field: str
    low: float | None = None
    high: float | None = None
    scale: str = "linear"
    count: int | None = None
    values: tuple[float, ...] | None = None

    def from_unit(self, u: np.ndarray) -> np.ndarray:
        """Map points of [0, 1) onto the axis."""
        if self.scale == "log":
            return np.exp(np.log(self.low) + u * (np.log(self.high) - np.log(self.low)))
        return self.low + u * (self.high - self.low)

    def grid(self) -> np.ndarray:
        if self.values is not None:
            return np.asarray(self.values, np.float64)
        return self.from_unit(np.linspace(0.0, 1.0, self.count))


@dataclasses.dataclass(frozen=True)
class SweepSpec(SpecFile):
    KEY = "vary"
    DEFAULT = DEFAULT_SPEC

    scenario: str
    plant: str
    design: str
    settings: int
    randomisations: int
    seed: int
    chunk: int
    duration: float | None
    axes: tuple[Axis, ...]
    fixed: dict

    @classmethod
    def from_dict(cls, data: dict, source: str = "sweep spec") -> SweepSpec:
        return _from_dict(data, source)

    def design_points(self) -> dict[str, np.ndarray]:
        """{field: (settings,) values} of every varied field."""
        d = len(self.axes)
        if self.design == "grid":
            columns = [axis.grid() for axis in self.axes]
            points = np.array(list(itertools.product(*columns)), np.float64).reshape(-1, d)
            return {axis.field: points[:, i] for i, axis in enumerate(self.axes)}
        if self.design == "halton":
            unit = halton(self.settings, d, self.seed)
        else:
            unit = latin_hypercube(self.settings, d, self.seed)
        return {axis.field: axis.from_unit(unit[:, i]) for i, axis in enumerate(self.axes)}


def halton(n: int, d: int, seed: int) -> np.ndarray:
    """(n, d) Halton points in [0, 1) with Owen scrambling (`scipy.stats.qmc`), per seed."""
    from scipy.stats import qmc

    return qmc.Halton(d, scramble=True, rng=np.random.default_rng(seed)).random(n)


def latin_hypercube(n: int, d: int, seed: int) -> np.ndarray:
    """(n, d) Latin hypercube: one point in each of n strata per axis (`scipy.stats.qmc`)."""
    from scipy.stats import qmc

    return qmc.LatinHypercube(d, rng=np.random.default_rng(seed)).random(n)


def _from_dict(data: dict, source: str) -> SweepSpec:
    """Validate a parsed spec; every error names its key."""
    top = tables.Table(data, allowed=_TOP_KEYS)
    plant = top.choice("plant", DEFAULT_PLANT, PLANTS)
    design = top.choice("design", "halton", DESIGNS)
    vary = top.get("vary", {})
    if not isinstance(vary, dict) or not vary:
        raise ConfigError("vary", vary, "at least one [vary.FIELD] table")
    scalar = Params.scalar_names()
    axes = []
    for field, value in vary.items():
        where = f"vary.{field}"
        field = _scalar_field(field, scalar, where)
        table = tables.Table(value, f"{where}.", _VARY_KEYS)
        if "values" in table:
            raw = table.get("values")
            if not isinstance(raw, list) or not raw:
                raise ConfigError(f"{where}.values", raw, "a non-empty list")
            values = tuple(
                tables.Table({"value": v}, f"{where}.values[{i}].").number("value", None)
                for i, v in enumerate(raw)
            )
            if design != "grid":
                raise ConfigError(f"{where}.values", values, "explicit values need design = grid")
            axes.append(Axis(field, values=values))
            continue
        if "low" not in table or "high" not in table:
            raise ConfigError(where, value, "low and high (or values)")
        low = table.number("low", None)
        high = table.number("high", None)
        if not low < high:
            raise ConfigError(f"{where}.high", high, f"must be > low = {low} (empty range)")
        scale = table.get("scale", "linear")
        if scale not in ("linear", "log") or (scale == "log" and low <= 0):
            raise ConfigError(f"{where}.scale", scale, "linear, or log with low > 0")
        count = table.integer("count", 4, ge=2) if design == "grid" else None
        axes.append(Axis(field, low, high, scale, count))
    settings = top.integer("settings", 1024, ge=1)
    if design == "grid":
        settings = int(np.prod([len(axis.grid()) for axis in axes]))
    fixed = top.get("fixed", {})
    if not isinstance(fixed, dict):
        raise ConfigError("fixed", fixed, "a table of Params overrides")
    spec = SweepSpec(
        scenario=top.string("scenario", "corridor"),
        plant=plant,
        design=design,
        settings=settings,
        randomisations=top.integer("randomisations", 1, ge=1),
        seed=top.integer("seed", 0, ge=0),
        chunk=top.integer("chunk", 256, ge=1),
        duration=top.optional_number("duration", gt=0),
        axes=tuple(axes),
        fixed=dict(fixed),
    )
    batch_params(spec)  # every setting must pass Params validation, now
    return spec


def _scalar_field(name: str, scalar: tuple[str, ...], where: str) -> str:
    """The flat name of a scalar `Params` field given by its flat or dotted name."""
    try:
        flat = Params.flat_name(*Params.resolve(name, name))
    except ConfigError:
        flat = None
    if flat not in scalar:
        raise ConfigError(where, name, "a scalar Params field (e.g. alpha_a, beta, eta)")
    return flat


def batch_params(spec: SweepSpec, dtype=None):
    """(settings,) batch of validated `Params`: the defaults, `fixed`, then each point."""

    base = Params.default(dtype, **spec.fixed)
    points = spec.design_points()
    batch = jax.tree.map(lambda x: jnp.broadcast_to(x, (spec.settings, *jnp.shape(x))), base)
    dtype = base.admittance.alpha_a.dtype
    batch = batch.replace(**{name: jnp.asarray(values, dtype) for name, values in points.items()})
    return batch.validate()
