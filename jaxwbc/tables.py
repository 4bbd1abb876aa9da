"""Validation of the tables users write (scenario, sweep, tuning and evaluation files).

Every spec validates through it (the spec classes share `spec_file.SpecFile`): a `Table`
wraps a parsed TOML table, refuses unknown keys, and reads each value with a typed
accessor that raises `ConfigError` naming the dotted key (`operator.speed`,
`vary.beta.high`), the value and what is allowed, before anything is traced or compiled.
A spec written for another command is recognised by its distinctive keys and named
(`kind_of`), so `jaxwbc sweep tune.toml` says to run `jaxwbc tune` instead of listing
unknown keys.
"""

from __future__ import annotations

import math
from collections.abc import Iterable, Mapping

import numpy as np

from jaxwbc.errors import ConfigError

# The key that only a file of each kind has, and the command that reads it.
SPEC_KINDS = {
    "vary": ("sweep spec", "jaxwbc sweep"),
    "tune": ("tuning spec", "jaxwbc tune"),
    "operator": ("scenario", "jaxwbc simulate, or `scenario = PATH` in a spec"),
    "scenarios": ("evaluation spec", "jaxwbc evaluate"),
}


def kind_of(data: Mapping) -> str | None:
    """The key of `SPEC_KINDS` whose file kind `data` is, or None."""
    return next((key for key in SPEC_KINDS if key in data), None)


def require_kind(data: Mapping, key: str, source: str) -> None:
    """Raise a one-line error when `data` is a file of another kind than `key`'s."""
    found = kind_of(data)
    if found is not None and found != key:
        kind, command = SPEC_KINDS[found]
        wanted = SPEC_KINDS[key][0]
        article = lambda noun: "an" if noun[0] in "aeiou" else "a"  # noqa: E731
        raise ConfigError(
            source,
            f"{article(kind)} {kind}",
            f"expected {article(wanted)} {wanted}; run it with {command}",
        )


class Table:
    """A parsed table under validation; `where` is its dotted prefix ("" at the top)."""

    def __init__(self, data: object, where: str = "", allowed: Iterable[str] | None = None):
        if not isinstance(data, Mapping):
            raise ConfigError(where.rstrip(".") or "table", data, "must be a table")
        self.data = dict(data)
        self.where = where
        if allowed is not None:
            allowed = set(allowed)
            for key, value in self.data.items():
                if key not in allowed:
                    raise ConfigError(
                        self.name(key), value, f"unknown key; allowed: {sorted(allowed)}"
                    )

    def name(self, key: str) -> str:
        return f"{self.where}{key}"

    def __contains__(self, key: str) -> bool:
        return key in self.data

    def get(self, key: str, default=None):
        return self.data.get(key, default)

    def table(self, key: str, allowed: Iterable[str] | None = None) -> Table:
        """The sub-table `key` (empty when absent)."""
        return Table(self.data.get(key, {}), f"{self.name(key)}.", allowed)

    def number(self, key: str, default, *, gt=None, ge=None, lt=None, le=None) -> float:
        """A finite real number within the bounds given (`gt`: > , `ge`: >=, ...)."""
        value = self.data.get(key, default)
        if isinstance(value, bool) or not isinstance(value, int | float):
            raise ConfigError(self.name(key), value, "must be a number")
        if not math.isfinite(value):
            raise ConfigError(self.name(key), value, "must be finite")
        _check_bounds(self.name(key), value, gt, ge, lt, le)
        return float(value)

    def optional_number(self, key: str, **bounds) -> float | None:
        return None if self.data.get(key) is None else self.number(key, None, **bounds)

    def integer(self, key: str, default, *, ge=None, le=None) -> int:
        """A whole number (an int, or a float with no fractional part) within the bounds."""
        value = self.data.get(key, default)
        if isinstance(value, bool) or not isinstance(value, int | float) or value != int(value):
            raise ConfigError(self.name(key), value, "must be an integer")
        _check_bounds(self.name(key), value, None, ge, None, le)
        return int(value)

    def string(self, key: str, default) -> str:
        value = self.data.get(key, default)
        if not isinstance(value, str):
            raise ConfigError(self.name(key), value, "must be a string")
        return value

    def choice(self, key: str, default, options: Iterable[str]) -> str:
        options = tuple(options)
        value = self.data.get(key, default)
        if value not in options:
            raise ConfigError(self.name(key), value, f"one of {options}")
        return value

    def array(self, key: str, default, shape: tuple[int, ...], *, positive=False) -> np.ndarray:
        """Finite numbers of `shape` (a scalar fills a (3,) vector)."""
        value = self.data.get(key, default)
        name = self.name(key)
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

    def interval(self, key: str, default, low: float) -> np.ndarray:
        """[low, high] with `low` <= low <= high."""
        bounds = self.array(key, default, (2,))
        if not (low <= bounds[0] <= bounds[1]):
            raise ConfigError(
                self.name(key), bounds.tolist(), f"must be [low, high], {low} <= low <= high"
            )
        return bounds


def _check_bounds(name, value, gt, ge, lt, le) -> None:
    for bound, ok, text in (
        (gt, lambda b: value > b, "must be > {}"),
        (ge, lambda b: value >= b, "must be >= {}"),
        (lt, lambda b: value < b, "must be < {}"),
        (le, lambda b: value <= b, "must be <= {}"),
    ):
        if bound is not None and not ok(bound):
            raise ConfigError(name, value, text.format(bound))
