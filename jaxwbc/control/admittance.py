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
- D is clamped first and M follows the clamped D. The decelerating M is bounded by
  M_f (up to 1%: above M_f it bends smoothly to M_f (1 + DECELERATING_MASS_MARGIN), so
  that the gains' gradient has no kink there): the printed law makes
  it exceed M_f once D rises by more than ~19 N s/m above D_f, against its own intent
  ("the load does not feel heavier"), and following the unclamped D (220 N s/m at a
  stiff hand's reversal) made M jump from 3.5 to 16 kg within 10 ms. Then M is clamped
  to [mass_min, mass_max], with the linear axes' floor raised by the load (below).

The held load behind a late reading (`mass_floor`, `load_mass_floor`). The sensor sits
between the flange and the plank, so its reading carries minus the plank's inertia in
the motion the controller commanded some milliseconds before. Per axis, with the
rendered mass M, the load's mass m and the reading tau old, M a(t) = F_h - m a(t - tau)
- D v is a neutral delay equation: once m / M > 1 its fast roots leave the left half
plane for any tau > 0, and the servos' lag only moves the bound. Measured on MJX, the
stress operators with the readings 4 ms old (a robot's F/T stream): with the 1 kg floor
the law rang at 16-22 Hz (in the yaw torque and the forces across the plank) on 19 of
100 draws, the shipped tuned gains (a 0.5 kg floor) on all of them, while the fixed
admittance (M_f = 4 kg throughout) fought the stiff operators on 33 against 25 with
present readings. So the
linear floor is `load_mass_floor` (0.7) times the declared load's mass (`Robot.load_mass`,
5 kg for the plank: 3.5 kg), never above M_f. The share is measured, not derived: 0.5
left 4 of 32 tuned draws ringing, 0.7 none. The angular floor is not raised: an angular
floor above the plank's 10.4 kg m^2 about the grasp rang more (7 of 16 draws against 2),
the yaw being driven through the forces. A robot that declares no load (the kinematic
plant's) keeps `mass_min`. Passivity is untouched: the floor is a clamp of the law's
target, and the growth bound below holds for any clamp.

Passivity of the time-varying mass (`advance`). With the storage S = 1/2 M xd^2 per
axis, M xdd + D xd = F gives dS/dt = F xd - (D - dM/dt / 2) xd^2: the admittance is
passive only while dM/dt <= 2 D. A growing mass at constant velocity is energy created
(1/2 dM xd^2), and a saturated hand that meets a mass jumping up at every reversal is
pumped into a limit cycle. The discrete law keeps the exact inequality instead:
- step k integrates with the mass chosen at step k-1 and this step's D (M, D, F held);
  the exact solution dissipates D int xd^2 dt over the step, in closed form;
- then the mass changes, with the velocity kept, to the law's M_k but never more than
      M_k <= M_{k-1} + 2 D int xd^2 dt / xd_{k+1}^2,
  the discrete form of dM/dt <= 2 D: the jump's 1/2 (M_k - M_{k-1}) xd_{k+1}^2 is at
  most what the step dissipated (a falling mass only removes energy).
- M and D approach the law's values through a first-order lag of `smoothing` (10 ms):
  at a reversal the law drops D from ~60 to 5 N s/m and M from 4 to 1 kg within one
  step, a jump of the acceleration that a stiff hand answers. Measured on the two
  operators that cycled: far-end RMS jerk 3.1x the fixed admittance's without the lag,
  2.5x with 10 ms, 2.3x with 20 ms; on the stress scenario 20 ms left 2 of 200 draws
  oscillating, 5 and 10 ms none. A convex combination keeps D within its clamps and the
  lagged M still meets the bound below.
So every step satisfies S_{k+1} - S_k <= F (x_{k+1} - x_k), whatever the gains and the
inputs (tests/test_stability.py checks it on random inputs): the admittance alone is
passive. The mass acts one step (dt) after the intention that set it. Keeping the
momentum through a growing mass (also exact) was measured and not kept: its velocity
cuts, up to 30% in a step, tripled the far end's jerk.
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
DECELERATING_MASS_MARGIN = 0.01  # the decelerating M stays below M_f (1 + this)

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
    load_mass_floor: jax.Array = param(
        0.7, ge=0, unit="x load mass",
        doc="the linear adapted mass stays above this share of the held load's mass "
        "(Robot.load_mass; at most M_f): the load's inertia behind a late reading",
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
    smoothing: jax.Array = param(
        0.01, unit="s", ge=0,
        doc="time constant of a first-order lag on the law's M and D (0: none)",
    )  # fmt: skip
    oscillation_threshold: jax.Array = param(
        3.0, unit="N", gt=0,  # control.oscillation.DETECTION_THRESHOLD
        doc="the oscillation index above which the law returns to M_f, D_f (control.oscillation)",
    )  # fmt: skip
    oscillation_observer: bool = flag(
        False, "return the law to M_f, D_f while the oscillation index is above its "
        "threshold (control.oscillation; off by default: measured, it made things worse)",
    )  # fmt: skip
    load_compensation: bool = flag(
        False, "add the load's inertia in the commanded motion back to the reading "
        "(control.load; Robot.load_*)",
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


def mass_floor(params: AdmittanceParams, load_mass) -> jax.Array:
    """(N_TWIST,) the lower clamp of the adapted mass: `mass_min`, with the linear axes
    raised to `load_mass_floor` times the held load's mass (never above M_f)."""
    mass_min = jnp.asarray(params.mass_min)
    linear = jnp.minimum(params.load_mass_floor * load_mass, params.mass_default[:3])
    return jnp.concatenate([jnp.maximum(mass_min[:3], linear), mass_min[3:]])


def adapt(
    params: AdmittanceParams, velocity: jax.Array, force: jax.Array, floor=None
) -> Adaptation:
    """The law's mass and damping from the intention of each axis (module docstring);
    `advance` bounds the mass's growth. `floor`: the mass's lower clamp (`mass_floor`;
    default `mass_min`)."""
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
    damping = jnp.where(
        accelerating, damping_f - params.alpha_a * magnitude, damping_f + params.alpha_d * magnitude
    )
    damping = jnp.clip(damping, params.damping_min, params.damping_max)
    ratio = mass_f / damping_f
    mass_acc = ratio * damping
    mass_dec = _soft_ceiling(
        ratio * (1 - params.beta * (1 - jnp.exp(-params.eta * (damping - damping_f)))) * damping,
        mass_f,
        DECELERATING_MASS_MARGIN * mass_f,
    )
    floor = params.mass_min if floor is None else floor
    mass = jnp.clip(jnp.where(accelerating, mass_acc, mass_dec), floor, params.mass_max)
    return Adaptation(
        mass=mass,
        damping=damping,
        intention=jnp.where(accelerating, ACCELERATING, DECELERATING).astype(jnp.int32),
    )


class Step(NamedTuple):
    """One step of the variable admittance (`advance`)."""

    velocity: jax.Array  # (N_TWIST,) xd_{k+1}
    acceleration: jax.Array  # (N_TWIST,) mean over the step
    mass: jax.Array  # (N_TWIST,) M_k: the next step integrates with it
    damping: jax.Array  # (N_TWIST,) D_k, used in this step
    intention: jax.Array  # (N_TWIST,) int32
    dissipated: jax.Array  # (N_TWIST,) J: D int xd^2 dt over the step


def advance(
    params: AdmittanceParams, mass, damping, velocity, force, dt, calm=False, floor=None
) -> Step:
    """Integrate one step with the previous `mass` and the law's damping, then move the
    mass towards the law's, within the passivity bound (module docstring). `mass` and
    `damping` are the previous step's; with `calm` (the oscillation observer fired) the
    targets are M_f and D_f instead of the law's; `floor` as in `adapt`."""
    adapted = adapt(params, velocity, force, floor)
    adapted = adapted._replace(
        mass=jnp.where(calm, params.mass_default, adapted.mass),
        damping=jnp.where(calm, params.damping_default, adapted.damping),
    )
    gain = -jnp.expm1(-dt / jnp.maximum(params.smoothing, jnp.finfo(force.dtype).tiny))
    target_mass = mass + gain * (adapted.mass - mass)
    damping = damping + gain * (adapted.damping - damping)
    adapted = adapted._replace(mass=target_mass)
    new_velocity, acceleration = integrate(mass, damping, velocity, force, dt)
    # >= 0 exactly; rounding in the closed form must not make a growth bound negative
    dissipated = damping * jnp.maximum(
        squared_velocity_integral(mass, damping, velocity, force, dt), 0.0
    )
    end_sq = new_velocity * new_velocity
    bounded = end_sq > jnp.finfo(end_sq.dtype).tiny
    growth = 2 * dissipated / jnp.where(bounded, end_sq, 1.0)
    new_mass = jnp.where(bounded, jnp.minimum(adapted.mass, mass + growth), adapted.mass)
    return Step(new_velocity, acceleration, new_mass, damping, adapted.intention, dissipated)


def _soft_ceiling(value, ceiling, margin) -> jax.Array:
    """`value` up to `ceiling`, then bending smoothly to `ceiling + margin`: equal to the
    value below the ceiling (so a law that sits at it, as the fixed admittance's does, is
    untouched), continuously differentiable through it (a hard min put a kink inside the
    tuning tests' difference steps), never above `ceiling + margin`."""
    excess = jnp.maximum(value - ceiling, 0.0)
    return jnp.where(value > ceiling, ceiling - margin * jnp.expm1(-excess / margin), value)


def storage(mass, velocity) -> jax.Array:
    """(N_TWIST,) the admittance's kinetic energy 1/2 M xd^2 per axis (J)."""
    return 0.5 * mass * velocity * velocity


def squared_velocity_integral(mass, damping, velocity, force, dt) -> jax.Array:
    """int_0^dt xd(t)^2 dt of the exact zero-order-hold solution (M, D, F held).

    xd(t) = c + (xd_0 - c) e^{-D t / M} with c = F / D, so the integral is
    dt (c^2 + 2 c (xd_0 - c) phi(a) + (xd_0 - c)^2 phi(2 a)), a = D dt / M."""
    a = damping * dt / mass
    steady = force / damping
    transient = velocity - steady
    return dt * (
        steady * steady + 2 * steady * transient * _phi(a) + transient * transient * _phi(2 * a)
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
