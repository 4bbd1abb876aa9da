"""Sweep specifications: which `Params` fields vary, how, over which scenario.

A spec is data (TOML), validated eagerly: an unknown key, an unknown or non-scalar
`Params` field, an empty range or a setting that `Params.validate` rejects raises
`jaxwbc.ConfigError` naming it, before anything is compiled.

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
import json
import tomllib
from pathlib import Path

import numpy as np

from jaxwbc.errors import ConfigError

DESIGNS = ("grid", "halton", "latin")
PLANTS = ("kinematic", "mjx")
_TOP_KEYS = {
    "scenario", "plant", "design", "settings", "randomisations", "seed", "chunk",
    "duration", "vary", "fixed",
}  # fmt: skip
_VARY_KEYS = {"low", "high", "scale", "count", "values"}

DEFAULT_SPEC = """
# The default sweep: the paper's corridor over the four adaptation gains.
scenario = "corridor"
plant = "kinematic"
design = "halton"
settings = 1024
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
class Spec:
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

    def to_json(self) -> str:
        """Canonical text of the spec: what `--resume` compares."""
        return json.dumps(dataclasses.asdict(self), sort_keys=True)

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
    """(n, d) scrambled Halton points in [0, 1): prime bases, a random shift per seed."""
    primes = [2, 3, 5, 7, 11, 13, 17, 19, 23, 29, 31, 37, 41, 43, 47, 53][:d]
    if len(primes) < d:
        raise ConfigError("vary", d, "at most 16 varied fields for the halton design")
    points = np.empty((n, d))
    for j, base in enumerate(primes):
        for i in range(n):
            f, r, k = 1.0, 0.0, i + 1
            while k > 0:
                f /= base
                r += f * (k % base)
                k //= base
            points[i, j] = r
    shift = np.random.default_rng(seed).random(d)  # Cranley-Patterson rotation
    return (points + shift) % 1.0


def latin_hypercube(n: int, d: int, seed: int) -> np.ndarray:
    """(n, d) Latin hypercube: one point in each of n strata per axis, jittered."""
    rng = np.random.default_rng(seed)
    strata = np.stack([rng.permutation(n) for _ in range(d)], axis=1)
    return (strata + rng.random((n, d))) / n


def _scalar_fields() -> set[str]:
    from jaxwbc.control.controller import Params

    params = Params.default()
    return {
        f.name
        for f in dataclasses.fields(Params)
        if not f.metadata.get("static") and np.ndim(getattr(params, f.name)) == 0
    }


def _int(table, key, default, low):
    value = table.get(key, default)
    if not isinstance(value, int) or isinstance(value, bool) or value < low:
        raise ConfigError(key, value, f"an integer >= {low}")
    return value


def from_dict(data: dict) -> Spec:
    """Validate a parsed spec; every error names its key."""
    unknown = set(data) - _TOP_KEYS
    if unknown:
        raise ConfigError(sorted(unknown)[0], data[sorted(unknown)[0]], "not a sweep spec key")
    plant = data.get("plant", "kinematic")
    if plant not in PLANTS:
        raise ConfigError("plant", plant, f"one of {PLANTS}")
    design = data.get("design", "halton")
    if design not in DESIGNS:
        raise ConfigError("design", design, f"one of {DESIGNS}")
    vary = data.get("vary", {})
    if not isinstance(vary, dict) or not vary:
        raise ConfigError("vary", vary, "at least one [vary.FIELD] table")
    scalar = _scalar_fields()
    axes = []
    for field, table in vary.items():
        where = f"vary.{field}"
        if field not in scalar:
            raise ConfigError(where, field, "a scalar Params field (e.g. alpha_a, beta, eta)")
        if not isinstance(table, dict) or set(table) - _VARY_KEYS:
            raise ConfigError(where, table, f"a table with keys among {sorted(_VARY_KEYS)}")
        if "values" in table:
            values = tuple(float(v) for v in table["values"])
            if not values:
                raise ConfigError(f"{where}.values", [], "a non-empty list")
            if design != "grid":
                raise ConfigError(f"{where}.values", values, "explicit values need design = grid")
            axes.append(Axis(field, values=values))
            continue
        if "low" not in table or "high" not in table:
            raise ConfigError(where, table, "low and high (or values)")
        low, high = float(table["low"]), float(table["high"])
        if not low < high:
            raise ConfigError(f"{where}.high", high, f"must be > low = {low} (empty range)")
        scale = table.get("scale", "linear")
        if scale not in ("linear", "log") or (scale == "log" and low <= 0):
            raise ConfigError(f"{where}.scale", scale, "linear, or log with low > 0")
        count = None
        if design == "grid":
            count = _int(table, "count", 4, 2)
        axes.append(Axis(field, low, high, scale, count))
    settings = _int(data, "settings", 1024, 1)
    if design == "grid":
        settings = int(np.prod([len(axis.grid()) for axis in axes]))
    duration = data.get("duration")
    if duration is not None and not (isinstance(duration, int | float) and duration > 0):
        raise ConfigError("duration", duration, "a number of seconds > 0")
    fixed = data.get("fixed", {})
    if not isinstance(fixed, dict):
        raise ConfigError("fixed", fixed, "a table of Params overrides")
    spec = Spec(
        scenario=str(data.get("scenario", "corridor")),
        plant=plant,
        design=design,
        settings=settings,
        randomisations=_int(data, "randomisations", 1, 1),
        seed=_int(data, "seed", 0, 0),
        chunk=_int(data, "chunk", 256, 1),
        duration=None if duration is None else float(duration),
        axes=tuple(axes),
        fixed=dict(fixed),
    )
    batch_params(spec)  # every setting must pass Params validation, now
    return spec


def loads(text: str) -> Spec:
    try:
        data = tomllib.loads(text)
    except tomllib.TOMLDecodeError as error:
        raise ConfigError("spec", str(error), "valid TOML") from error
    return from_dict(data)


def load(path: str | Path | None) -> Spec:
    """A spec file, or the built-in default sweep when `path` is None."""
    if path is None:
        return loads(DEFAULT_SPEC)
    return loads(Path(path).read_text())


def batch_params(spec: Spec, dtype=None):
    """(settings,) batch of validated `Params`: the defaults, `fixed`, then each point."""
    import jax
    import jax.numpy as jnp

    from jaxwbc.control.controller import Params

    base = Params.default(dtype, **spec.fixed)
    points = spec.design_points()
    batch = jax.tree.map(lambda x: jnp.broadcast_to(x, (spec.settings, *jnp.shape(x))), base)
    batch = dataclasses.replace(
        batch, **{name: jnp.asarray(values, batch.alpha_a.dtype) for name, values in points.items()}
    )
    return batch.validate()
