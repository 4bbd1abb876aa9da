"""Parameter files: `Params` as JSON (or TOML) that people edit and tools exchange.

`tune` writes its result with `write`, `export --params` and `evaluate --params` read it
with `read`, and an exported artifact's header holds the same `to_json` form. The file
is a table per parameter group, each giving any subset of its fields:

    {"admittance": {"alpha_a": 11.5, "beta": 0.22}, "tank": {"energy_min": 0.5}}

Flat names (`alpha_a`, `tank_energy_min`) and dotted ones (`admittance.alpha_a`) are
accepted at the top level too; a TOML file may put everything under a `[params]` table.
Fields not given keep their defaults; an unknown name or a bad value raises
`ConfigError` naming it.
"""

from __future__ import annotations

import json
from collections.abc import Mapping
from pathlib import Path

import numpy as np

from jaxwbc import files
from jaxwbc.control.controller import Params
from jaxwbc.errors import ConfigError


def to_json(params) -> dict:
    """{group: {field: value}} of every field of `params` (lists for arrays)."""
    table = {}
    for flat_name, (group_name, field) in Params.names().items():
        value = params.get(flat_name)
        table.setdefault(group_name, {})[field] = (
            value if isinstance(value, bool) else np.asarray(value).tolist()
        )
    return table


def overrides(data: object, source: str) -> dict:
    """The flat {name: value} overrides of a parsed parameter table (module docstring)."""
    if not isinstance(data, Mapping):
        raise ConfigError(source, type(data).__name__, "a table of Params fields")
    if "params" in data and isinstance(data["params"], Mapping) and len(data) == 1:
        data = data["params"]
    flat = {}
    for key, value in data.items():
        if key in Params.GROUPS and isinstance(value, Mapping):
            for field, field_value in value.items():
                flat[f"{key}.{field}"] = field_value
        else:
            flat[key] = value
    for name, value in flat.items():
        Params.resolve(name, value)
    return flat


def from_json(data: object, dtype=None, source: str = "params"):
    """`Params.default` with the overrides of a parsed table."""
    return Params.default(dtype, **overrides(data, source))


def read(path: str | Path, dtype=None):
    """`Params` from a JSON or TOML parameter file (module docstring)."""
    path = Path(path)
    if path.suffix == ".toml":
        data = files.read_toml(path, "parameter file")
    else:
        data = files.read_json(path, "parameter file")
    return from_json(data, dtype, str(path))


def write(path: str | Path, params) -> Path:
    """Write `params` as JSON (atomically); `read` gives them back exactly."""
    return files.atomic_write(path, json.dumps(to_json(params), indent=1) + "\n")
