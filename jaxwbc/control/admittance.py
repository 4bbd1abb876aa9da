"""Variable admittance: intention detection, mass/damping adaptation, integration.

Per task axis i (three linear, three angular, world frame) the admittance is
M_i xdd_i + D_i xd_i = F_i. Its mass and damping follow the operator's intention
(paper eqs. damping_adapt and inertia_adapt, after Lecours et al. 2012). Two readings
of the law (`AdmittanceParams.adaptation`):
- "per_axis" (the default): each axis has its own intention (sign of xdd_i xd_i) and
  its own |xdd_i|, so D is anisotropic and depends on the heading;
- "vector" (the paper as printed): one intention from the sign of xdd . xd over the
  whole task vector, and the vector's magnitude |xdd| (all six axes, mixed units, as
  printed) in every axis' law.
With |xdd| standing for the per-axis or the vector magnitude:

- accelerating when the desired acceleration and the velocity agree in sign:
      D_i = D_f,i - alpha_a |xdd_i|,      M_i = M_f,i D_i / D_f,i
  (the mass follows the damping with the constant ratio M_f / D_f: both drop, so the
  operator feels a lighter, freer load while speeding up);
- decelerating otherwise:
      D_i = D_f,i + alpha_d |xdd_i|,
      M_i = (M_f,i / D_f,i) (1 - beta (1 - exp(-eta (D_i - D_f,i)))) D_i
  (damping rises to help stopping, while the ratio M/D falls smoothly from M_f/D_f
  towards (1 - beta) M_f/D_f, at a rate set by eta, so the load does not feel heavier).
  The paper prints M on the right-hand side; it is the default M_f (Lecours et al.),
  otherwise the law would compound from step to step.
Both are then clamped to [damping_min, damping_max] and [mass_min, mass_max].

Discrete-time choices:
- The desired acceleration that reveals the intention is the one the operator asks of
  the nominal admittance, xdd_d = (F_k - D_f xd_k) / M_f, from the current wrench and
  velocity. Evaluating it with the adapted M and D instead (or taking the previous
  step's acceleration) closes a positive loop — lower D, higher acceleration, lower D
  — which from rest has no equilibrium once F > D_f^2 (M_f / D_f) / (4 alpha_a)
  (20 N / alpha_a with the paper's M_f, D_f): measured, a constant 15 N push then
  limit-cycled between the damping bounds for alpha_a from 1 to 10 and
  pushes of 15 to 30 N. With xdd_d the law is
  explicit and the constant-push equilibrium xd = F / D_f is stable.
- Accelerating when xdd_d xd >= 0: a push from rest (xd = 0) is the start of an
  acceleration, so it meets the lowered damping; with no push at rest |xdd_d| = 0 and
  D = D_f in either branch.
- M follows the unclamped D of its branch; then both are clamped.
- Integration holds F, M and D constant over the step and integrates exactly
  (zero-order hold): xd_{k+1} = e^{-a} xd_k + (dt / M) phi(a) F with a = D dt / M and
  phi(a) = (1 - e^{-a}) / a. The factor e^{-a} lies in (0, 1) for every M > 0, D > 0 and
  dt > 0, so the scheme is unconditionally stable and never overshoots the steady state
  F / D, unlike explicit Euler (unstable for dt > 2 M / D) — the adapted M can be small.
  xdd_k = (xd_{k+1} - xd_k) / dt is the mean acceleration over the step.
"""

from __future__ import annotations

from typing import NamedTuple

import jax
import jax.numpy as jnp

from jaxwbc.control.fields import ParamGroup, flag, group, param
from jaxwbc.control.robot import N_TWIST

ACCELERATING = 1
DECELERATING = -1
ADAPTATIONS = ("per_axis", "vector")

_LINEAR_ANGULAR = "kg (x, y, z), kg m^2 (roll, pitch, yaw)"
_DAMPING_UNIT = "N s/m (x, y, z), N m s/rad (roll, pitch, yaw)"


@group
class AdmittanceParams(ParamGroup):
    """The admittance and its adaptation gains (task axes x, y, z, roll, pitch, yaw).

    Defaults: the paper gives M_f = 4 kg and D_f = 20 N s/m. The rest is ours:
    - angular M_f = 10 kg m^2, D_f = 50 N m s/rad (the linear axes' 0.2 s ratio): a
      10 N sideways pull at the far end of the 2.5 m plank (25 N m) turns it at
      0.5 rad/s, a walking-pace turn;
    - alpha_a = 10, alpha_d = 20 N s^3/m^2, beta = 0.5, eta = 0.2 (Lecours et al. 2012
      report gains of this order): a desired acceleration of 1 m/s^2 halves the damping
      when speeding up and doubles it when stopping;
    - mass and damping may vary between 1/4 and 4 times their defaults.
    """

    mass_default: jax.Array = param(
        [4.0, 4.0, 4.0, 10.0, 10.0, 10.0], shape=(N_TWIST,), unit=_LINEAR_ANGULAR, gt=0,
        doc="M_f, the nominal (fixed-admittance) mass",
    )  # fmt: skip
    damping_default: jax.Array = param(
        [20.0, 20.0, 20.0, 50.0, 50.0, 50.0], shape=(N_TWIST,), unit=_DAMPING_UNIT, gt=0,
        doc="D_f, the nominal damping",
    )  # fmt: skip
    alpha_a: jax.Array = param(
        10.0, unit="N s^3/m^2", ge=0, doc="damping decrease per |xdd| when accelerating"
    )
    alpha_d: jax.Array = param(
        20.0, unit="N s^3/m^2", ge=0, doc="damping increase per |xdd| when decelerating"
    )
    beta: jax.Array = param(
        0.5, gt=0, lt=1, doc="the decelerating M/D ratio tends to (1 - beta) M_f/D_f"
    )
    eta: jax.Array = param(0.2, gt=0, doc="smoothness of that change, per unit of damping change")
    mass_min: jax.Array = param(
        [1.0, 1.0, 1.0, 2.5, 2.5, 2.5], shape=(N_TWIST,), unit=_LINEAR_ANGULAR, gt=0,
        le="mass_default", doc="lower clamp of the adapted mass",
    )  # fmt: skip
    mass_max: jax.Array = param(
        [16.0, 16.0, 16.0, 40.0, 40.0, 40.0], shape=(N_TWIST,), unit=_LINEAR_ANGULAR,
        ge="mass_default", doc="upper clamp of the adapted mass",
    )  # fmt: skip
    damping_min: jax.Array = param(
        [5.0, 5.0, 5.0, 12.5, 12.5, 12.5], shape=(N_TWIST,), unit=_DAMPING_UNIT, gt=0,
        le="damping_default", doc="lower clamp of the adapted damping",
    )  # fmt: skip
    damping_max: jax.Array = param(
        [80.0, 80.0, 80.0, 200.0, 200.0, 200.0], shape=(N_TWIST,), unit=_DAMPING_UNIT,
        ge="damping_default", doc="upper clamp of the adapted damping",
    )  # fmt: skip
    adaptation: str = flag(
        "per_axis", "per_axis: each task axis its own intention and |xdd_i|; vector: the "
        "paper's printed law, one intention from xdd . xd and |xdd| on every axis",
        options=ADAPTATIONS,
    )  # fmt: skip


class Adaptation(NamedTuple):
    """Adapted admittance parameters for one step."""

    mass: jax.Array  # (N_TWIST,) kg or kg m^2
    damping: jax.Array  # (N_TWIST,) N s/m or N m s/rad
    intention: jax.Array  # (N_TWIST,) int32: ACCELERATING or DECELERATING


def desired_acceleration(
    params: AdmittanceParams, velocity: jax.Array, force: jax.Array
) -> jax.Array:
    """(N_TWIST,) the acceleration the operator asks for: (F - D_f xd) / M_f."""
    return (force - params.damping_default * velocity) / params.mass_default


def adapt(params: AdmittanceParams, velocity: jax.Array, force: jax.Array) -> Adaptation:
    """Mass and damping from the intention of each axis (module docstring)."""
    mass_f, damping_f = params.mass_default, params.damping_default
    acceleration = desired_acceleration(params, velocity, force)
    if params.adaptation == "vector":  # static: the paper's law as printed
        shape = jnp.shape(acceleration)
        accelerating = jnp.broadcast_to(jnp.sum(acceleration * velocity) >= 0, shape)
        norm = jnp.sqrt(jnp.sum(acceleration * acceleration) + jnp.finfo(acceleration.dtype).tiny)
        magnitude = jnp.broadcast_to(norm, shape)
    else:
        accelerating = acceleration * velocity >= 0
        magnitude = jnp.abs(acceleration)
    damping_acc = damping_f - params.alpha_a * magnitude
    damping_dec = damping_f + params.alpha_d * magnitude
    ratio = mass_f / damping_f
    mass_acc = ratio * damping_acc
    mass_dec = (
        ratio * (1 - params.beta * (1 - jnp.exp(-params.eta * (damping_dec - damping_f))))
    ) * damping_dec
    damping = jnp.where(accelerating, damping_acc, damping_dec)
    mass = jnp.where(accelerating, mass_acc, mass_dec)
    return Adaptation(
        mass=jnp.clip(mass, params.mass_min, params.mass_max),
        damping=jnp.clip(damping, params.damping_min, params.damping_max),
        intention=jnp.where(accelerating, ACCELERATING, DECELERATING).astype(jnp.int32),
    )


def _phi(a: jax.Array) -> jax.Array:
    """(1 - e^{-a}) / a, smooth through a = 0 (series below 1e-4, where it is exact)."""
    small = a < 1e-4
    safe = jnp.where(small, 1.0, a)
    return jnp.where(small, 1 - a / 2 + a * a / 6, -jnp.expm1(-safe) / safe)


def integrate(
    mass: jax.Array, damping: jax.Array, velocity: jax.Array, force: jax.Array, dt
) -> tuple[jax.Array, jax.Array]:
    """Exact zero-order-hold step of M xdd + D xd = F: (new velocity, mean acceleration)."""
    a = damping * dt / mass
    new_velocity = jnp.exp(-a) * velocity + dt / mass * _phi(a) * force
    return new_velocity, (new_velocity - velocity) / dt
