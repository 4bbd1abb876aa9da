"""Closed-loop simulation: MuJoCo model, plants, simulated operator, scenarios, rollout.

The public names are loaded lazily (importing `jaxwbc.sim` does not start jax, so the
CLI can set XLA flags first):

    from jaxwbc import sim
    scenario = sim.load_scenario("corridor")        # or a path to a TOML file
    metrics, log = sim.rollout(scenario, jaxwbc.Params.default(), plant="kinematic")
"""

from __future__ import annotations

import importlib

_LAZY = {
    "rollout": ("jaxwbc.sim.rollout", "rollout"),
    "Metrics": ("jaxwbc.sim.rollout", "Metrics"),
    "Log": ("jaxwbc.sim.rollout", "Log"),
    "make_plant": ("jaxwbc.sim.rollout", "make_plant"),
    "Scenario": ("jaxwbc.sim.scenario", "Scenario"),
    "load_scenario": ("jaxwbc.sim.scenario", "load"),
    "builtin_scenario": ("jaxwbc.sim.scenario", "builtin"),
    "KinematicPlant": ("jaxwbc.sim.plant", "KinematicPlant"),
    "MjxPlant": ("jaxwbc.sim.plant", "MjxPlant"),
    "Operator": ("jaxwbc.sim.operator", "Operator"),
}

__all__ = sorted(_LAZY)


def __getattr__(name: str):
    if name not in _LAZY:
        raise AttributeError(f"module 'jaxwbc.sim' has no attribute {name!r}")
    module, attribute = _LAZY[name]
    return getattr(importlib.import_module(module), attribute)


def __dir__():
    return sorted(__all__)
