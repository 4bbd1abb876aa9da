"""Parameter files: what `jaxwbc tune` writes and `jaxwbc export --params` reads round
trips to the bit, the flat, dotted and nested spellings of a field read the same, and an
unknown field is refused by name."""

from __future__ import annotations

import jax
import jax.numpy as jnp
import pytest

import jaxwbc
from jaxwbc import params_file


def test_a_params_file_round_trips_to_the_bit(tmp_path):
    tuned = jaxwbc.Params.default(jnp.float64, alpha_a=11.4812345678901, beta=0.2240000001)
    again = params_file.read(params_file.write(tmp_path / "p.json", tuned), jnp.float64)
    assert jax.tree.all(jax.tree.map(lambda a, b: bool(jnp.all(a == b)), tuned, again))


def test_flat_dotted_and_nested_names_read_the_same_and_unknown_ones_are_refused(tmp_path):
    path = tmp_path / "p.json"
    path.write_text('{"alpha_a": 2.0, "admittance.beta": 0.3, "tank": {"energy_max": 12.0}}')
    read = params_file.read(path, jnp.float64)
    assert (float(read.admittance.alpha_a), float(read.admittance.beta)) == (2.0, 0.3)
    assert float(read.tank.energy_max) == 12.0
    path.write_text('{"alpha_b": 1.0}')
    with pytest.raises(jaxwbc.ConfigError, match=r"Params\.alpha_b"):
        params_file.read(path)
