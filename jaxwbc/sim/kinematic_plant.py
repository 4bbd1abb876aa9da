"""The kinematic plant: the paper's assumption of perfect velocity tracking.

Joints integrate q += dt qdot, the base moves on the exact unicycle arc, and the plank
is rigid and massless for the sensor, so the reading is the hand force transported to
the tool, (F_h, (p_end - p_tool) x F_h), with no delay. Its robot should declare no
load (`make_plant` strips it, `Robot.without_load`): a controller that compensates a
declared load's inertia (`jaxwbc.control.load`) would add a force this reading does not
carry. It implements `jaxwbc.sim.plant.Plant`.
"""

from __future__ import annotations

import dataclasses
from typing import NamedTuple

import jax
import jax.numpy as jnp

from jaxwbc.control import kinematics
from jaxwbc.control.robot import N_QDOT, Robot
from jaxwbc.sim.plant import Sense, transported_wrench


class KinematicState(NamedTuple):
    base_pose: jax.Array  # (3,)
    q_arm: jax.Array  # (N_JOINTS,)
    qdot: jax.Array  # (N_QDOT,) last applied command


@jax.tree_util.register_dataclass
@dataclasses.dataclass(frozen=True)
class KinematicPlant:
    """Perfect velocity tracking (see the module docstring)."""

    robot: Robot

    def init(self, base_pose, q_arm) -> KinematicState:
        return KinematicState(base_pose, q_arm, jnp.zeros((N_QDOT,), base_pose.dtype))

    def observe(self, state: KinematicState) -> Sense:
        kin, offset = kinematics.far_end(self.robot, state.base_pose, state.q_arm)
        J_end = kinematics.offset_point_jacobian(kin.jacobian, offset)
        return Sense(
            base_pose=state.base_pose,
            q_arm=state.q_arm,
            p_tool=kin.p_world_tool,
            p_end=kin.p_world_tool + offset,
            v_end=J_end @ state.qdot,
            qdot=state.qdot,
        )

    def wrench(self, state, sense: Sense, hand_force) -> jax.Array:
        del state
        return transported_wrench(sense.p_tool, sense.p_end, hand_force)

    def step(self, state: KinematicState, command, hand_force, dt) -> KinematicState:
        del hand_force
        qdot = jnp.concatenate([command.wheel_speeds, command.joint_speeds])
        return KinematicState(
            base_pose=kinematics.integrate_base(
                self.robot, state.base_pose, command.wheel_speeds, dt
            ),
            q_arm=state.q_arm + dt * command.joint_speeds,
            qdot=qdot,
        )
