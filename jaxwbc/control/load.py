"""The held load's inertia in the F/T reading, and its compensation.

The sensor sits between the flange and the plank, so it reads the hand's wrench less what
the plank's own inertia takes: with the plank a rigid body of mass m, centre of mass c
from the tool point and inertia I_t about the tool point (world frame), moving with the
tool's twist (v, w) and its rate (a, alpha),

    reading = (F_h, tau_h) - (m (a + alpha x c + w x (w x c)),
                              I_t alpha + w x (I_t w) + m c x a).

An admittance that renders less inertia than the load (M_f = 4 kg and the angular 10 kg
m^2 against the paper's 5 kg plank, 10.4 kg m^2 about the grasp) and reads that wrench
one period late closes a loop of gain m / M > 1 through the servos: measured on MJX,
`Params.paper()` at rest with no hand force read a reading that flipped sign every step,
growing to 354 N, and the tank filled by 5 J from nothing. The controller adds back the
inertial wrench of the tool's *measured* motion over the last period (`Robot.load_*`:
the plank's mass, centre of mass and inertia; the twist from the last two poses, its
rate from the last three), so that it reads the hand's wrench; the kinematic plant puts
the same term in its reading, from the motion it carries out. The measured motion and
not the commanded one: a compensation of the commanded acceleration is a positive
feedback of gain m / M wherever the robot does not follow (blocked, saturated), which
the measured one cannot be.
"""

from __future__ import annotations

import jax
import jax.numpy as jnp

from jaxwbc.control.robot import Robot


def inertial_wrench(robot: Robot, R_world_tool, twist, twist_rate) -> jax.Array:
    """(6,) the wrench (force, torque about the tool point; world) the load's inertia
    takes from the sensor in the motion (`twist`, `twist_rate`) of the tool."""
    mass = robot.load_mass
    com = R_world_tool @ robot.load_com_tool
    inertia_com = (R_world_tool * robot.load_inertia_tool[None, :]) @ R_world_tool.T
    inertia_tool = inertia_com + mass * (jnp.dot(com, com) * jnp.eye(3) - jnp.outer(com, com))
    acceleration, angular_acceleration = twist_rate[:3], twist_rate[3:]
    omega = twist[3:]
    force = mass * (
        acceleration
        + jnp.cross(angular_acceleration, com)
        + jnp.cross(omega, jnp.cross(omega, com))
    )
    torque = (
        inertia_tool @ angular_acceleration
        + jnp.cross(omega, inertia_tool @ omega)
        + mass * jnp.cross(com, acceleration)
    )
    return jnp.concatenate([force, torque])
