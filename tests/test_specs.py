"""The three spec kinds (sweep, tuning, evaluation) behave as one mechanism: the built-in
default is a spec text read like a user's file, the canonical JSON rebuilds the same
spec, and a file of another kind is named, not parsed key by key."""

from __future__ import annotations

import dataclasses
from pathlib import Path

import pytest

import jaxwbc
from jaxwbc import files, tables
from jaxwbc.evaluate.spec import EvaluationSpec
from jaxwbc.spec_file import SpecFile
from jaxwbc.sweep import tune as tune_lib
from jaxwbc.sweep.spec import SweepSpec
from jaxwbc.sweep.tune import TuneSpec

ROOT = Path(__file__).resolve().parents[1]
KINDS = (SweepSpec, TuneSpec, EvaluationSpec)
CHECKED_IN = sorted([*ROOT.glob("sweeps/*.toml"), *ROOT.glob("evaluations/*.toml")])


def _kind_of_file(path: Path) -> type[SpecFile]:
    key = tables.kind_of(files.read_toml(path))
    return next(kind for kind in KINDS if kind.KEY == key)


@pytest.mark.parametrize("kind", KINDS, ids=lambda k: k.__name__)
def test_the_default_is_a_spec_text_and_its_json_rebuilds_it(kind):
    default = kind.load(None)
    assert default == kind.loads(kind.DEFAULT)
    assert type(default) is kind and dataclasses.is_dataclass(default)
    rebuilt = kind.from_json(default.to_json())
    assert rebuilt == default and rebuilt.to_json() == default.to_json()


@pytest.mark.parametrize("path", CHECKED_IN, ids=lambda p: p.name)
def test_every_checked_in_spec_rebuilds_from_its_json(path):
    spec = _kind_of_file(path).load(path)
    assert type(spec).from_json(spec.to_json()) == spec


def test_the_default_tuning_searches_every_tuned_coordinate():
    """The default tuning's method is a baseline searching the start box: a default
    built from the dataclass's fields alone had an empty box (no coordinate to search)."""
    spec = TuneSpec.load(None)
    assert TuneSpec() == spec  # the dataclass's own defaults are the default spec's
    low, high = tune_lib.start_box(spec)
    assert spec.method in ("cmaes", "halton", "random") and len(spec.tune) == 4
    assert low.shape == high.shape == (len(spec.tune),)
    assert all(low < high)


@pytest.mark.parametrize("kind", KINDS, ids=lambda k: k.__name__)
def test_a_file_of_another_kind_is_named(kind, tmp_path):
    other = next(k for k in KINDS if k is not kind)
    path = tmp_path / "other.toml"
    path.write_text(other.DEFAULT)
    with pytest.raises(jaxwbc.ConfigError) as error:
        kind.load(path)
    assert error.value.field == str(path)
    assert other.KIND in str(error.value.value) and kind.KIND in error.value.allowed
