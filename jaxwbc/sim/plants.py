"""The plants by name: what every command, spec and function builds its plant from.

The registry sits above the contract (`jaxwbc.sim.plant`) and its implementations, so
neither needs the other's module to name or build a plant.
"""

from __future__ import annotations

from jaxwbc.control.robot import Robot
from jaxwbc.errors import ConfigError
from jaxwbc.sim.kinematic_plant import KinematicPlant
from jaxwbc.sim.plant import Plant

PLANTS = ("kinematic", "mjx")
DEFAULT_PLANT = "kinematic"
"""The plant every command and function uses unless told otherwise: the fast one that
`sweep`, `tune` and the tests were measured on."""


def make_plant(plant: str | Plant = DEFAULT_PLANT, robot: Robot | None = None) -> Plant:
    """A plant from its name (`PLANTS`), or a `Plant` object (returned as is)."""
    if not isinstance(plant, str):
        if not isinstance(plant, Plant):
            raise ConfigError("plant", type(plant).__name__, f"a Plant or one of {PLANTS}")
        return plant
    robot = robot if robot is not None else Robot.mir100_ur10e()
    if plant == "kinematic":
        # the paper's assumption: the sensor reads the hand force exactly (no load inertia)
        return KinematicPlant(robot.without_load())
    if plant == "mjx":
        from jaxwbc.sim.mjx_plant import MjxPlant  # imports mujoco: only when asked for

        return MjxPlant.create(robot)
    raise ConfigError("plant", plant, f"one of {PLANTS}")
