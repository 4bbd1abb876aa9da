"""The one mechanism behind the sweep, tuning and evaluation specs.

A spec is a frozen dataclass that subclasses `SpecFile`. It is read from TOML (`load`,
`loads`; a file of another kind is named by `tables.require_kind`) and validated eagerly
by its `from_dict`, which raises a one-line `ConfigError`
naming the key (through `tables.Table`). Without a file, `load(None)` reads the class's
built-in `DEFAULT` text, so the default run goes through the same validation as a user's
file. A spec is compared and recorded by its canonical JSON text (`to_json`: what
`--resume` compares, a sweep directory's spec.json, the SHA-256 in `run.json`), and
`from_json` rebuilds the same spec from it.
"""

from __future__ import annotations

import dataclasses
import json
import types
import typing
from pathlib import Path
from typing import ClassVar

from jaxwbc import files, tables


class SpecFile:
    KEY: ClassVar[str]  # the key only a file of this kind has (`tables.SPEC_KINDS`)
    KIND: ClassVar[str]  # the noun of its errors, from `tables.SPEC_KINDS`: "sweep spec"
    DEFAULT: ClassVar[str]  # the TOML text of the built-in default spec

    def __init_subclass__(cls, **kwargs):
        super().__init_subclass__(**kwargs)
        cls.KIND = tables.SPEC_KINDS[cls.KEY][0]

    @classmethod
    def from_dict(cls, data: dict, source: str):
        """The validated spec of a parsed TOML table."""
        raise NotImplementedError

    @classmethod
    def loads(cls, text: str, source: str | None = None):
        source = cls.KIND if source is None else source
        data = files.parse_toml(text, source)
        tables.require_kind(data, cls.KEY, source)
        return cls.from_dict(data, source)

    @classmethod
    def load(cls, path: str | Path | None):
        """The spec in the file at `path`, or the built-in default when `path` is None."""
        if path is None:
            return cls.loads(cls.DEFAULT, f"default {cls.KIND}")
        return cls.loads(files.read_text(path, cls.KIND), str(path))

    def to_json(self) -> str:
        return json.dumps(dataclasses.asdict(self), sort_keys=True)

    @classmethod
    def from_json(cls, text: str, source: str = "spec.json"):
        """The spec whose `to_json` is `text` (JSON lists back to the fields' tuples)."""
        return _rebuild(cls, files.parse_json(text, source))


def _rebuild(kind, value):
    """`value` (parsed JSON) as the annotated type `kind`: dataclasses field by field,
    tuples element by element, optional fields None or their type."""
    if value is None:
        return None
    if dataclasses.is_dataclass(kind):
        hints = typing.get_type_hints(kind)
        return kind(**{
            field.name: _rebuild(hints[field.name], value[field.name])
            for field in dataclasses.fields(kind) if field.init
        })  # fmt: skip
    origin, args = typing.get_origin(kind), typing.get_args(kind)
    if origin in (typing.Union, types.UnionType):
        return _rebuild(next(arg for arg in args if arg is not type(None)), value)
    if origin is tuple:
        if len(args) == 2 and args[1] is Ellipsis:
            return tuple(_rebuild(args[0], item) for item in value)
        return tuple(_rebuild(arg, item) for arg, item in zip(args, value, strict=True))
    return value
