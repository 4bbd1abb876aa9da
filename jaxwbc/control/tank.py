"""Energy tank that keeps the time-varying admittance passive.

The tank stores T (J). Through its power port it exchanges with the robot the power
the operator's wrench F_e does on the commanded tool twist, F_e . J_m qdot (paper eq.
tankadmbalance: dT/dt = gamma^T F_e with gamma = J_m qdot the implemented velocity).
When the operator pushes along the motion the tank fills; a motion against the
operator's wrench, which is what a time-varying admittance can produce, draws from it.
Passivity holds as long as T >= eps (Secchi & Ferraguti 2019), which the QP enforces
with one hard row, in the discrete form of the paper's integral constraint:

    T_k + dt F_e . J_m qdot >= eps        i.e.   (dt J_m^T F_e) . qdot >= eps - T_k.

After the solve, T_{k+1} = min(T_max, T_k + dt F_e . J_m qdot): energy above T_max is
not stored (a full tank would otherwise let a long push bank enough energy to hide any
later non-passive behaviour); what is cut off is reported.

qdot = 0 always satisfies the row while T_k >= eps, which keeps the QP feasible by
construction. The lower bound is taken as min(eps - T_k, 0): the same row whenever
T_k >= eps, and never asking more than qdot = 0 can give when rounding in the solve has
left T_k a few ulps below eps.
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


def update(params: TankParams, energy, power, dt) -> tuple[jax.Array, jax.Array]:
    """(new energy, energy cut off at T_max) after exchanging `power` (W) for dt."""
    filled = energy + dt * power
    new_energy = jnp.minimum(filled, params.energy_max)
    return new_energy, filled - new_energy
