"""Declared fields: each parameter is written down once, with its default, shape, unit
and allowed range, and every table (defaults, shapes, checks, documentation) is read
from that one declaration.

A group is a frozen dataclass registered as a pytree (`@group`) whose fields are
declared with `param(...)` (an array leaf: `vmap` and `grad` reach it) or `flag(...)` (a
static bool: it changes the compiled graph, so it is not traced). `ParamGroup` gives
every group `default(dtype, **overrides)`, `validate()` and `declarations()`; a group
relation to another field is a bound too: `param(..., gt="inner_radius")` says R2 > R1.

Validation is eager, in Python, and batch-aware: leaves may carry leading batch axes (a
sweep's settings), each setting is checked, and the error names the first offending
value. Traced leaves (inside `jit`) are skipped: validate before tracing.
"""

from __future__ import annotations

import dataclasses
from collections.abc import Callable
from typing import ClassVar

import jax
import jax.numpy as jnp
import numpy as np

from jaxwbc.control.pytree import as_dtype, static_field
from jaxwbc.errors import ConfigError


@dataclasses.dataclass(frozen=True)
class Declaration:
    """What a field is: default, trailing shape, unit, bounds, meaning.

    A bound is a number, or the name of another field of the group (a relation,
    checked elementwise against that field's value).
    """

    default: object
    shape: tuple[int, ...] = ()
    unit: str = ""
    gt: float | str | None = None
    ge: float | str | None = None
    lt: float | str | None = None
    le: float | str | None = None
    doc: str = ""

    def bounds(self) -> list[tuple[str, float | str]]:
        """[(operator, bound)] of the bounds given, in the order gt, ge, lt, le."""
        pairs = (("gt", ">"), ("ge", ">="), ("lt", "<"), ("le", "<="))
        return [(op, getattr(self, key)) for key, op in pairs if getattr(self, key) is not None]

    def numeric_range(self) -> str | None:
        """The numeric bounds as a user reads them ("must be in (0, 1)"), or None."""
        numeric = [(op, b) for op, b in self.bounds() if not isinstance(b, str)]
        if len(numeric) == 2 and numeric[0][0].startswith(">") and numeric[1][0].startswith("<"):
            (low_op, low), (high_op, high) = numeric
            left, right = "(" if low_op == ">" else "[", ")" if high_op == "<" else "]"
            return f"must be in {left}{low:g}, {high:g}{right}"
        return " and ".join(f"must be {op} {b:g}" for op, b in numeric) or None


_COMPARE = {">": np.greater, ">=": np.greater_equal, "<": np.less, "<=": np.less_equal}


def param(default, *, shape=(), unit="", gt=None, ge=None, lt=None, le=None, doc=""):
    """Declare an array field (a pytree leaf) of a group."""
    declaration = Declaration(default, tuple(shape), unit, gt, ge, lt, le, doc)
    return dataclasses.field(metadata={"declaration": declaration})


def flag(default: bool | str, doc: str = "", options: tuple = (True, False)):
    """Declare a static field of a group (it selects the compiled graph): a bool, or one
    of `options` (strings)."""
    field = static_field(default)
    metadata = {**field.metadata, "doc": doc, "options": tuple(options)}
    return dataclasses.field(default=default, metadata=metadata)


def group(cls):
    """Make `cls` a frozen dataclass registered as a pytree (flags static)."""
    return jax.tree_util.register_dataclass(dataclasses.dataclass(frozen=True)(cls))


def worst(value: np.ndarray, ok: np.ndarray):
    """The first offending entry, so a message shows a value and not a whole batch."""
    return np.broadcast_to(value, np.shape(ok))[~np.asarray(ok)].ravel()[0].item()


class ParamGroup:
    """Defaults and validation for a group of declared fields (module docstring).

    `prefix` makes the group's flat names, unique across `Params` (the names sweep and
    tuning specs use): `tank_` + `energy_min` is `tank_energy_min`.
    """

    prefix: ClassVar[str] = ""

    @classmethod
    def declarations(cls) -> dict[str, Declaration]:
        return {
            f.name: f.metadata["declaration"]
            for f in dataclasses.fields(cls)
            if "declaration" in f.metadata
        }

    @classmethod
    def flags(cls) -> dict[str, bool | str]:
        return {f.name: f.default for f in dataclasses.fields(cls) if f.metadata.get("static")}

    @classmethod
    def default(cls, dtype=None, **overrides):
        """The declared defaults, with `overrides` (field names) applied, validated."""
        return cls.build(dtype, **overrides).validate()

    @classmethod
    def build(cls, dtype=None, **overrides):
        """`default` without the validation (for a composite that validates itself)."""
        dtype = dtype or jnp.result_type(float)
        declarations, flags = cls.declarations(), cls.flags()
        for name, value in overrides.items():
            if name not in declarations and name not in flags:
                raise ConfigError(f"{cls.__name__}.{name}", value, f"not a field of {cls.__name__}")
        arrays = {
            name: as_dtype(overrides.get(name, d.default), dtype)
            for name, d in declarations.items()
        }
        return cls(**arrays, **{k: v for k, v in overrides.items() if k in flags})

    def validate(self, where: str | None = None, names: Callable[[str], str] | None = None):
        """Check every field (module docstring); raise `ConfigError` naming the field.

        Args:
            where: the prefix of field names in messages (default "ClassName.").
            names: maps a field name to the name a message shows (default: itself).
        """
        where = f"{type(self).__name__}." if where is None else where
        names = names or (lambda name: name)
        label = lambda name: f"{where}{names(name)}"  # noqa: E731
        values = {}
        options = {f.name: f.metadata["options"] for f in dataclasses.fields(self)
                   if "options" in f.metadata}  # fmt: skip
        for name in type(self).flags():
            value, allowed = getattr(self, name), options[name]
            if allowed == (True, False):
                if not isinstance(value, bool):
                    raise ConfigError(label(name), value, "must be a bool")
            elif not (isinstance(value, str) and value in allowed):
                raise ConfigError(label(name), value, f"one of {allowed}")
        for name, declaration in type(self).declarations().items():
            leaf = getattr(self, name)
            if isinstance(leaf, jax.core.Tracer):
                return self
            value = np.asarray(leaf, dtype=np.float64)
            shape = declaration.shape
            if value.ndim < len(shape) or value.shape[value.ndim - len(shape) :] != shape:
                raise ConfigError(label(name), value.shape, f"shape must end in {shape}")
            if not np.all(np.isfinite(value)):
                raise ConfigError(label(name), value.tolist(), "must be finite")
            ok = np.ones(value.shape, bool)
            for op, bound in declaration.bounds():
                if not isinstance(bound, str):
                    ok &= _COMPARE[op](value, bound)
            if not np.all(ok):
                raise ConfigError(label(name), worst(value, ok), declaration.numeric_range())
            values[name] = value
        for name, declaration in type(self).declarations().items():  # relations, once all are read
            for op, bound in declaration.bounds():
                if isinstance(bound, str):
                    ok = _COMPARE[op](values[name], values[bound])
                    if not np.all(ok):
                        raise ConfigError(
                            label(name), worst(values[name], ok), f"must be {op} {names(bound)}"
                        )
        return self
