"""The evaluation spec: which controllers' preset, which plant, how many paired draws, on
which scenarios.

Spec (TOML; every key optional):

    preset = "default"          # or "paper": Params.paper() (W = I, arm-only row, vector law),
                                # or "paper_twist": Params.paper_twist() (W = I over (v, omega))
    plant = "kinematic"         # or "mjx"
    draws = 100
    seed = 0
    resamples = 2000            # bootstrap resamples
    segment_lengths = [0.125, 0.25, 0.5, 1, 2, 4]   # m; [] for none (a file's default)
    [[scenarios]]
    name = "corridor"           # built-in name or scenario file
    operator = "goal_directed"  # optional: override the scenario's operator model
    duration = 30.0             # optional: override its duration (s)
    sensor_delay = 0.004        # optional: the age of every reading the controller gets
                                # (s, whole control periods; a robot's sensor latency)
"""

from __future__ import annotations

import dataclasses

from jaxwbc import tables
from jaxwbc.control.controller import Params
from jaxwbc.errors import ConfigError
from jaxwbc.sim import operator as operator_lib
from jaxwbc.sim import scenario as scenario_lib
from jaxwbc.sim.plants import PLANTS
from jaxwbc.spec_file import SpecFile

PRESETS = {"default": Params.default, "paper": Params.paper, "paper_twist": Params.paper_twist}
DEFAULT_SPEC = """
# The default evaluation: corridor and shuttle with the goal-directed operator, and the
# impulse test, on the kinematic plant, and the benefit against segment duration.
preset = "default"
plant = "kinematic"
draws = 100
seed = 0
segment_lengths = [0.125, 0.25, 0.5, 1.0, 2.0, 4.0]   # m
[[scenarios]]
name = "corridor"
operator = "goal_directed"
duration = 30.0
[[scenarios]]
name = "shuttle"
[[scenarios]]
name = "impulse"
"""
_TOP_KEYS = {"preset", "plant", "draws", "seed", "resamples", "scenarios", "segment_lengths"}
_SCENARIO_KEYS = {"name", "operator", "duration", "sensor_delay"}


@dataclasses.dataclass(frozen=True)
class EvaluatedScenario:
    """One `[[scenarios]]` entry: a scenario and what the spec overrides of it."""

    name: str
    operator: str | None = None
    duration: float | None = None
    sensor_delay: float | None = None

    def load(self):
        """The `Scenario`, with the overrides applied (raises `ConfigError` on a bad one)."""
        return scenario_lib.load(
            self.name, operator_model=self.operator, duration=self.duration,
            sensor_delay=self.sensor_delay,
        )  # fmt: skip


@dataclasses.dataclass(frozen=True)
class EvaluationSpec(SpecFile):
    KEY = "scenarios"
    DEFAULT = DEFAULT_SPEC

    scenarios: tuple[EvaluatedScenario, ...]
    preset: str = "default"
    plant: str = "kinematic"
    draws: int = 100
    seed: int = 0
    resamples: int = 2000
    segment_lengths: tuple[float, ...] = ()

    @classmethod
    def from_dict(cls, data: dict, source: str = "evaluation spec") -> EvaluationSpec:
        top = tables.Table(data, allowed=_TOP_KEYS)
        raw = top.get("scenarios", [])
        if not isinstance(raw, list) or not raw:
            raise ConfigError("scenarios", raw, "at least one [[scenarios]] table")
        scenarios = []
        for i, item in enumerate(raw):
            table = tables.Table(item, f"scenarios[{i}].", _SCENARIO_KEYS)
            if "name" not in table:
                raise ConfigError(f"scenarios[{i}].name", None, "required: a scenario name or file")
            scenarios.append(EvaluatedScenario(
                name=table.string("name", None),
                operator=table.choice("operator", None, (None, *operator_lib.MODELS)),
                duration=table.optional_number("duration", gt=0),
                sensor_delay=table.optional_number("sensor_delay", ge=0),
            ))  # fmt: skip
        return cls(
            scenarios=tuple(scenarios),
            preset=top.choice("preset", cls.preset, tuple(PRESETS)),
            plant=top.choice("plant", cls.plant, PLANTS),
            draws=top.integer("draws", cls.draws, ge=2),
            seed=top.integer("seed", cls.seed, ge=0),
            resamples=top.integer("resamples", cls.resamples, ge=100),
            segment_lengths=_lengths(top),
        )


def _lengths(top) -> tuple[float, ...]:
    raw = top.get("segment_lengths", [])
    if not isinstance(raw, list):
        raise ConfigError("segment_lengths", raw, "a list of lengths in metres (or [])")
    return tuple(tables.Table({"length": v}, f"segment_lengths[{i}].").number("length", None,
                                                                               gt=0, le=6.0)
                 for i, v in enumerate(raw))  # fmt: skip
