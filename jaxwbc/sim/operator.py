"""The simulated operator: a person holding the far end of the plank.

The operator walks a reference path of waypoints with stops: from the plank's far end at
rest, to each waypoint in turn along a minimum-jerk segment (Flash and Hogan 1985, the
profile of unconstrained human point-to-point reaching), pausing at each one. The hand
is not a position source: it is an impedance about that reference,

    F_h = K (p_ref - p_end) + B (v_ref - v_end),

with p_end, v_end the plank's far end (where the hand is). F_h is the force the hand
exerts on the plank; its norm is the operator's effort.

Hand impedance (per world axis, diagonal). Published endpoint stiffness of the human
arm in postural tasks is about 200-1000 N/m (Mussa-Ivaldi, Hogan and Bizzi 1985,
J. Neurosci. 5(10); Perreault, Kirsch and Crago 2004, Exp. Brain Res. 157: 300-1000 N/m
depending on direction and co-contraction) and endpoint damping about 5-30 N s/m
(Tsuji, Morasso, Goto and Ito 1995, Biol. Cybern. 72; Perreault et al. 2004). The
defaults (400 N/m, 20 N s/m) sit inside those ranges; a scenario's `[randomise]`
table draws per-rollout scale factors within them.

Everything here is pure JAX with fixed shapes (n waypoints fixed by the scenario), so the
reference and the force are differentiable in the operator's parameters and `vmap`pable
over randomisations.
"""

from __future__ import annotations

from typing import NamedTuple

import jax
import jax.numpy as jnp

DEFAULT_STIFFNESS = 400.0  # N/m
DEFAULT_DAMPING = 20.0  # N s/m
STIFFNESS_RANGE = (200.0, 1000.0)  # N/m: published postural endpoint stiffness
DAMPING_RANGE = (5.0, 30.0)  # N s/m: published endpoint damping
MIN_SEGMENT_TIME = 0.5  # s: the shortest minimum-jerk segment (also avoids 0/0)


class Operator(NamedTuple):
    """One operator (a pytree of arrays; a batch of them is a leading axis on each)."""

    stiffness: jax.Array  # (3,) N/m: hand stiffness K along world x, y, z
    damping: jax.Array  # (3,) N s/m: hand damping B
    speed: jax.Array  # () m/s: mean walking speed of each segment
    start_delay: jax.Array  # () s: standing still before the first segment
    waypoints: jax.Array  # (n, 3) m: hand waypoints, world frame
    pauses: jax.Array  # (n,) s: pause after arriving at each waypoint


def segment_times(operator: Operator, start: jax.Array) -> tuple[jax.Array, jax.Array]:
    """Start time (n,) and duration (n,) of each minimum-jerk segment, s.

    Segment i goes from waypoint i - 1 (the plank's initial far end `start` for i = 0)
    to waypoint i in max(length / speed, MIN_SEGMENT_TIME), then pauses `pauses[i]`.
    """
    points = jnp.concatenate([start[None, :], operator.waypoints], axis=0)
    lengths = jnp.linalg.norm(points[1:] - points[:-1], axis=1)
    durations = jnp.maximum(lengths / operator.speed, MIN_SEGMENT_TIME)
    ends = operator.start_delay + jnp.cumsum(durations + operator.pauses)
    starts = ends - operator.pauses - durations
    return starts, durations


def reference(operator: Operator, start: jax.Array, time: jax.Array):
    """Hand reference position and velocity (3,), (3,) at `time`.

    The segments follow one another, so the reference is the start point plus each
    segment's displacement scaled by its own minimum-jerk progress
    s(tau) = 10 tau^3 - 15 tau^4 + 6 tau^5, tau clipped to [0, 1]: no search, no
    branch, smooth in every parameter.
    """
    points = jnp.concatenate([start[None, :], operator.waypoints], axis=0)
    steps = points[1:] - points[:-1]
    starts, durations = segment_times(operator, start)
    tau = jnp.clip((time - starts) / durations, 0.0, 1.0)
    s = tau**3 * (10.0 - 15.0 * tau + 6.0 * tau**2)
    ds = 30.0 * tau**2 * (1.0 - tau) ** 2 / durations
    return start + s @ steps, ds @ steps


def end_time(operator: Operator, start: jax.Array) -> jax.Array:
    """Time at which the reference reaches its last waypoint, s."""
    starts, durations = segment_times(operator, start)
    return starts[-1] + durations[-1]


def hand_force(
    operator: Operator,
    p_ref: jax.Array,
    v_ref: jax.Array,
    p_end: jax.Array,
    v_end: jax.Array,
) -> jax.Array:
    """(3,) N: force of the hand on the plank's far end, world frame."""
    return operator.stiffness * (p_ref - p_end) + operator.damping * (v_ref - v_end)


class Randomisation(NamedTuple):
    """Ranges of the per-rollout operator draws (uniform; a zero-width range is fixed)."""

    stiffness_scale: jax.Array  # (2,) low, high factor on K
    damping_scale: jax.Array  # (2,) low, high factor on B
    speed_scale: jax.Array  # (2,) low, high factor on the walking speed
    waypoint_jitter: jax.Array  # () m: uniform +- offset of each waypoint in x and y


def randomise(operator: Operator, ranges: Randomisation, key: jax.Array) -> Operator:
    """An operator drawn around `operator` with `ranges` (pure JAX: `vmap` over keys)."""
    k_stiff, k_damp, k_speed, k_way = jax.random.split(key, 4)
    dtype = operator.stiffness.dtype

    def scale(k, bounds):
        return jax.random.uniform(k, (), dtype, bounds[0], bounds[1])

    jitter = (
        jax.random.uniform(k_way, operator.waypoints.shape, dtype, -1.0, 1.0)
        * ranges.waypoint_jitter
        * jnp.asarray([1.0, 1.0, 0.0], dtype)[None, :]
    )
    return operator._replace(
        stiffness=operator.stiffness * scale(k_stiff, ranges.stiffness_scale),
        damping=operator.damping * scale(k_damp, ranges.damping_scale),
        speed=operator.speed * scale(k_speed, ranges.speed_scale),
        waypoints=operator.waypoints + jitter,
    )
