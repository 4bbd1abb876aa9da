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
inertial wrench of the motion it commanded one period earlier (`Robot.load_*`: the
plank's mass, centre of mass and inertia; the command's twist and its change), which the
servos carry out within the period, so that it reads the hand's wrench. The MJX
plant's and the simulated robot's readings carry the term; the kinematic plant's
massless plank does not, and its robot declares no load. Two choices, both measured:
- The commanded motion, not the measured one: the measured acceleration is a second
  difference of poses, and on the real-time loop's simulated robot (sensor ages and
  period jitter of milliseconds) its noise made the reading exceed the watchdog's 80 N.
- Scaled by the share of the command the measured motion shows (`tracked_share`, in
  [0, 1]): compensating a motion that did not happen (the robot blocked, or the drives
  saturated) would be a positive feedback of gain m / M; with the share, a robot that
  does not move gets no compensation.

It holds the robot still; it does not make it stable in motion. With a 15 N push on the
plank for 1.5 s on the shipped model, `Params.paper()` and `paper_twist` with the
compensation grew into an oscillation (index 1300-1700 N, reading 175-200 N RMS) and drove
the tank below zero, while `paper_twist` and the default preset without it stayed calm
(index 1.15 N). The acceleration the servos give the load within a period is not the
commanded one (the wheels' and joints' servos lag it), and m (a_cmd - a) enters a loop of
gain m / M > 1. So only `paper` uses it: with W = I its motion is the arm's, which cannot
stand still without it, and which cannot then take a push either
(`tests/test_stability.py`). What the other presets do instead is render enough of the
load's inertia: the adapted linear mass never falls below a share of the load's mass
(`admittance.mass_floor`), which holds with readings milliseconds late.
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


def tracked_share(moved: jax.Array, commanded: jax.Array) -> jax.Array:
    """() in [0, 1]: how much of the `commanded` displacement (6,) the `moved` one shows,
    the projection of one on the other (0 when nothing was commanded)."""
    norm = jnp.sum(commanded * commanded)
    tiny = jnp.finfo(commanded.dtype).tiny
    share = jnp.sum(moved * commanded) / jnp.maximum(norm, tiny)
    return jnp.where(norm > tiny, jnp.clip(share, 0.0, 1.0), 0.0)
