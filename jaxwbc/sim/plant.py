"""The plant contract: what turns the controller's speed commands into motion and an
F/T reading, written down once for every implementation.

    state = plant.init(base_pose, q_arm)
    sense = plant.observe(state)                       # Sense: poses and far-end motion
    wrench = plant.wrench(state, sense, hand_force)    # (N_TWIST,) what the controller reads
    state = plant.step(state, command, hand_force, dt) # apply the command for dt

A plant is a pytree (a registered dataclass: its model and geometry are leaves, its
indices static) and its state is a pytree, so the loop can `jit`, `vmap` and
differentiate through it. `hand_force` (3,) is the operator's force on the plank's far
end, world frame, held over the control period. The wrench is world-frame force, then
torque about the tool point, with the plank's weight removed (a calibrated F/T).

The implementations, by name (`jaxwbc.sim.plants`: `PLANTS`, `make_plant`):
- "kinematic": `jaxwbc.sim.kinematic_plant.KinematicPlant`, perfect velocity tracking
  and a massless plank for the sensor (the paper's assumptions: its robot declares no
  load, so a controller that compensates the load's inertia compensates nothing);
- "mjx": `jaxwbc.sim.mjx_plant.MjxPlant`, the shipped MJCF in MuJoCo MJX.
"""

from __future__ import annotations

from typing import Any, NamedTuple, Protocol, runtime_checkable

import jax
import jax.numpy as jnp

from jaxwbc.control.controller import Command
from jaxwbc.control.robot import Robot

PlantState = Any
"""A plant's own state: any pytree (`KinematicState`, `MjxState`)."""


class Sense(NamedTuple):
    """What the plant reports about its configuration (world frame)."""

    base_pose: jax.Array  # (3,) x, y, theta
    q_arm: jax.Array  # (N_JOINTS,) rad
    p_tool: jax.Array  # (3,) m: grasp point
    p_end: jax.Array  # (3,) m: plank far end (the operator's hand)
    v_end: jax.Array  # (3,) m/s
    qdot: jax.Array  # (N_QDOT,) rad/s: measured wheel and joint speeds


@runtime_checkable
class Plant(Protocol):
    """The contract of the module docstring."""

    robot: Robot

    def init(self, base_pose: jax.Array, q_arm: jax.Array) -> PlantState:
        """The state at rest in the given configuration."""
        ...

    def observe(self, state: PlantState) -> Sense:
        """Poses and the far end's motion in `state`."""
        ...

    def wrench(self, state: PlantState, sense: Sense, hand_force: jax.Array) -> jax.Array:
        """(N_TWIST,) the calibrated F/T reading the controller gets."""
        ...

    def step(
        self, state: PlantState, command: Command, hand_force: jax.Array, dt: float
    ) -> PlantState:
        """Apply `command` for `dt` (a static float) with `hand_force` held."""
        ...


def transported_wrench(p_tool: jax.Array, p_end: jax.Array, force: jax.Array) -> jax.Array:
    """(N_TWIST,) the force `force` at `p_end` as a wrench about `p_tool` (force, torque)."""
    return jnp.concatenate([force, jnp.cross(p_end - p_tool, force)])
