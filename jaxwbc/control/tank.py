"""Energy tank that keeps the time-varying admittance passive.

The tank stores T (J). Through its power port it exchanges with the robot the work the
operator's wrench F_e does on the tool's *measured* motion (paper eq. tankadmbalance:
dT/dt = gamma^T F_e with gamma the implemented velocity). When the operator pushes along
the motion the tank fills; a motion against the operator's wrench, which is what a
time-varying admittance can produce, draws from it. Passivity holds as long as T >= eps
(Secchi & Ferraguti 2019), which the QP enforces with one hard row, in the discrete form
of the paper's integral constraint:

    T_k + dt F_e . J_m qdot >= eps        i.e.   (dt J_m^T F_e) . qdot >= eps - T_k.

The row predicts with the command; the tank is charged with what happened (`port_work`):
at step k, T_k = min(T_max, T_{k-1} + W_k) with W_k the work of the reading held over the
last period, F_{k-1}, on the tool's displacement from the pose of step k-1 to that of step
k (forward kinematics of the measured joints and base pose). Counting the command
instead lets energy in unseen wherever the robot does not move as commanded: on MJX,
after a release, the commanded twist took 18.8 J from the operator while the measured
one gave 31 J out. On a plant that tracks exactly (the kinematic one) the two agree to
second order in dt. Energy above T_max is not stored (a full tank would otherwise let a
long push bank enough energy to hide any later non-passive behaviour); what is cut off
is reported.

Passivity at the port, the inequality the energy audit checks (`sim.metrics`): with W
the work the operator does on the robot, sum W = T(t) - T(0) + clipped, so the energy
given out, minus the energy taken, is T(0) - T(t) - clipped <= T(0) - eps.

qdot = 0 always satisfies the row while T_k >= eps, which keeps the QP feasible by
construction. The lower bound is taken as min(eps - T_k, 0): the same row whenever
T_k >= eps, and, when an untracked motion has left T_k below eps, a row that lets the
robot draw nothing more from the operator's side.

At the tank's floor the row binds; projecting the admittance's twist onto it in the
joint-space metric W gives lateral and yaw components that the admittance does not hold,
and the next reading answers them: a period-2 loop at the control rate (4e5 m/s^3 of
jerk at the far end). So the admittance's own velocity is scaled down along its
direction first (`energy_limited_scale`): its command then satisfies the row by itself,
the admittance state follows the implemented twist, and the scaling, by s in [0, 1],
only removes kinetic energy from the admittance (S -> s^2 S).
"""

from __future__ import annotations

import jax
import jax.numpy as jnp

from jaxwbc.control.fields import ParamGroup, group, param


@group
class TankParams(ParamGroup):
    """The tank's bounds (flat names `tank_energy_min`, ...): eps = 0.5 J, 5 J at the
    start, 10 J at most."""

    prefix = "tank_"

    energy_min: jax.Array = param(0.5, unit="J", gt=0, doc="eps, the least energy (passivity)")
    energy_init: jax.Array = param(5.0, unit="J", gt="energy_min", doc="the energy at `init`")
    energy_max: jax.Array = param(
        10.0, unit="J", ge="energy_init", doc="energy above it is not stored"
    )


def passivity_row(params: TankParams, energy, wrench, jacobian, dt) -> tuple[jax.Array, jax.Array]:
    """(normal (8,), lower ()) of the hard tank row normal . qdot >= lower."""
    normal = dt * jnp.sum(wrench[:, None] * jacobian, axis=0)
    return normal, jnp.minimum(params.energy_min - energy, 0.0)


def update(params: TankParams, energy, work) -> tuple[jax.Array, jax.Array]:
    """(new energy, energy cut off at T_max) after the port exchanged `work` (J)."""
    filled = energy + work
    new_energy = jnp.minimum(filled, params.energy_max)
    return new_energy, filled - new_energy


def port_work(wrench, displacement) -> jax.Array:
    """J: the work of `wrench` (force, torque about the tool point), held over a period,
    on the tool's measured `displacement` over it (`kinematics.displacement`)."""
    return jnp.sum(wrench * displacement)


def energy_limited_scale(params: TankParams, energy, predicted_work) -> jax.Array:
    """s in [0, 1]: the largest scaling of a command that would do `predicted_work` (J,
    negative when it gives energy out) on the port that keeps T + s W >= eps."""
    budget = jnp.maximum(energy - params.energy_min, 0.0)
    given = jnp.maximum(-predicted_work, 0.0)
    short = given > budget
    return jnp.where(short, budget / jnp.where(short, given, 1.0), 1.0)
