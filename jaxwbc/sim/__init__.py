"""Closed-loop simulation: plants, the simulated operator, scenarios, the loop, metrics.

    from jaxwbc import sim
    scenario = sim.load_scenario("corridor")        # or a path to a TOML file
    metrics, log = sim.rollout(scenario, jaxwbc.Params.default(), plant="kinematic")

Modules, one job each:
    plant            the Plant contract
    kinematic_plant  perfect velocity tracking (the paper's assumption)
    mjx_plant        the shipped MJCF in MuJoCo MJX
    plants           the plants by name: `PLANTS`, `make_plant`
    model            the MJCF, generated from `Robot`
    operator         the simulated person: reference path and hand impedance
    scenario         scenario files (TOML) and the built-in ones
    loop             the closed loop as one `lax.scan`: `rollout`, `start`, `advance`
    metrics          the per-rollout metrics, as running accumulators
    batch            `vmap` over a batch, split over the local XLA devices; padding, keys
    plots, command   the figures and the `jaxwbc simulate` command

Importing it imports jax but starts no backend, so `jaxwbc.runtime.configure` still
works afterwards; `mujoco` is imported when an MJX plant is made.
"""

from jaxwbc.sim.batch import batched
from jaxwbc.sim.kinematic_plant import KinematicPlant
from jaxwbc.sim.loop import Carry, Log, advance, finish, rollout, start
from jaxwbc.sim.metrics import Metrics
from jaxwbc.sim.operator import Operator
from jaxwbc.sim.plant import Plant, Sense
from jaxwbc.sim.plants import DEFAULT_PLANT, PLANTS, make_plant
from jaxwbc.sim.scenario import BUILTIN, Scenario
from jaxwbc.sim.scenario import builtin as builtin_scenario
from jaxwbc.sim.scenario import load as load_scenario

__all__ = [
    "BUILTIN",
    "DEFAULT_PLANT",
    "PLANTS",
    "Carry",
    "KinematicPlant",
    "Log",
    "Metrics",
    "MjxPlant",
    "Operator",
    "Plant",
    "Scenario",
    "Sense",
    "advance",
    "batched",
    "builtin_scenario",
    "finish",
    "load_scenario",
    "make_plant",
    "rollout",
    "start",
]


def __getattr__(name: str):
    # MjxPlant imports mujoco.mjx: load it only when asked for.
    if name == "MjxPlant":
        from jaxwbc.sim.mjx_plant import MjxPlant

        return MjxPlant
    raise AttributeError(f"module 'jaxwbc.sim' has no attribute {name!r}")
