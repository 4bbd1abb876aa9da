"""Oscillation observer: how much of the sensed force lies above the operator's bandwidth.

After Dimeas & Aspragathos (2016), who detect the onset of an unstable human-robot
coupling from the share of the force spectrum above a few hertz: a person's voluntary
force changes slowly (below ~2 Hz), while a coupled oscillation, or a period-2 loop at
the control rate, puts power high in the spectrum. Computed online and in fixed size, so
it runs inside the exported step: a first-order low-pass at `CUTOFF_HZ` splits the
reading's force into its slow part and the rest, and an exponential window of
`WINDOW` seconds averages the rest's squared norm. The index is its root, in newtons:
the RMS of the force content above the cut-off.

The controller can use it as an observer (`AdmittanceParams.oscillation_observer`):
while the index is above `oscillation_threshold` the law's targets are the nominal M_f
and D_f (the fixed admittance, passive on its own), reached through the same
passivity-bounded mass update (`admittance.advance`), so calming down never adds energy
either. It is off by default, because measured it does harm: on the stress scenario's
stiff, delayed operators it is the *fixed* admittance that fights the stops (the index
above 3 N for more than 1 s on 153 of 200 draws, against 2 for the passive variable
law, whose raised damping while decelerating settles them), so returning to M_f, D_f
brought the fight back (54 of 200). The index is reported in `Info`, in every rollout's
metrics and in the run log. The
rollout metrics time the longest stretch above the threshold (`sim.metrics`), and the
runtime's watchdog can trip on it.
"""

from __future__ import annotations

import jax
import jax.numpy as jnp

CUTOFF_HZ = 5.0  # above a person's voluntary force bandwidth
WINDOW = 0.5  # s: a few periods of the slowest oscillation it should see (~2 Hz)
DETECTION_THRESHOLD = 3.0
"""N: the index of an oscillating interaction, for the rollout metrics and the default of
the controller's own trigger (`AdmittanceParams.oscillation_threshold`). A person's
voluntary pull at walking pace stays below it (0.5-2.9 N on the stress scenario's calm
draws); the stops that stiff, delayed operators fight reach 6-10 N."""
SUSTAINED_SECONDS = 1.0
"""s: an interaction oscillates when the index stays above its threshold this long: the
evaluation's criterion (`evaluate.run.stability_report`) and the default of the runtime's
`oscillation` rule. Longer than a fought stop of the passive variable law (at most 0.91 s
on 1000 stress draws), shorter than the fixed admittance's fights (up to 4.6 s)."""


def observe(lowpass, power, force, dt) -> tuple[jax.Array, jax.Array, jax.Array]:
    """(new low-pass (3,), new windowed power (), index () N) after reading `force` (3,)."""
    smoothing = -jnp.expm1(-2 * jnp.pi * CUTOFF_HZ * dt)
    lowpass = lowpass + smoothing * (force - lowpass)
    high = force - lowpass
    power = power + (-jnp.expm1(-dt / WINDOW)) * (jnp.sum(high * high) - power)
    return lowpass, power, jnp.sqrt(jnp.maximum(power, 0.0))
