"""The simulated operator: a person holding the far end of the plank.

Three models (`MODELS`, chosen by a scenario's `operator.model`):

- `scripted`: a reference path locked to a time law. From the plank's far end at rest,
  to each waypoint in turn along a minimum-jerk segment (Flash and Hogan 1985, the
  profile of unconstrained human point-to-point reaching), pausing at each one. It can
  neither finish sooner nor wait for the load: the schedule is fixed.
- `goal_directed`: the person walks to the next waypoint, watching the load. Every
  `REPLAN_PERIOD` the hand's internal reference is re-planned as a minimum-jerk motion
  from its own current state (position, velocity, acceleration: the intention stays
  smooth) to the waypoint, timed by the perceived distance of the load from it at the
  operator's preferred speed: when the load lags, the hand slows and waits for it; when
  the load comes readily, the hand goes on. The perception is `reaction_delay` old (a
  delay line), extrapolated over the delay with the perceived velocity. A stop counts
  when the perceived far end is within `STOP_RADIUS` of the waypoint and slower than
  `STOP_SPEED`; then the pause, then the next waypoint. The hand force is limited in
  magnitude (`force_limit`), a static saturation that keeps the hand impedance passive.
  A force-rate limit (~100 N/s) is not modelled: a rate limiter on the hand force is
  dynamic, breaks that passivity, and made the loop oscillate (measured on the shuttle:
  2 of 4 operators stuck at 25 N before the first stop, the load swinging); limiting
  only the voluntary part of the pull was worse (forces of kN). The minimum-jerk
  intention keeps the pull smooth.
- `impulse`: Lecours et al.'s impulse test: a constant force `impulse_force` from
  `start_delay` for `impulse_duration`, then the hand lets go (zero force).

Parameter values and their sources (the scenario files draw per-operator values inside
these ranges):
- reaction delay 150-200 ms: simple reaction times to visual and tactile stimuli are of
  this order (Woods et al. 2015, Front. Hum. Neurosci. 9:131);
- re-planning every ~100 ms: the intermittent, ~0.1 s refractory updates of human
  motor control (Gawthrop, Loram, Lakie and Gollee 2011, Biol. Cybern. 104);
- preferred speed: comfortable unloaded walking is 1.3-1.5 m/s (Bohannon 1997, Age
  Ageing 26); carrying a 2.5 m plank through a constrained space we draw 0.4-0.8 m/s
  (our assumption, not a measurement);
- force limit ~25 N: our assumption for a comfortable, sustained one-hand pull (the
  scripted operator's peaks with the fixed admittance on the shipped scenarios are
  25-27 N); no measured source is claimed.

In every model but `impulse` the hand is not a position source: it is an impedance
about its reference,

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
over randomisations; the goal-directed model's state (delay line, target, plan) is a
pytree the loop carries (`OperatorState`).
"""

from __future__ import annotations

from typing import NamedTuple

import jax
import jax.numpy as jnp

MODELS = ("scripted", "goal_directed", "impulse")
DEFAULT_STIFFNESS = 400.0  # N/m
DEFAULT_DAMPING = 20.0  # N s/m
DEFAULT_REACTION_DELAY = 0.175  # s
DEFAULT_FORCE_LIMIT = 25.0  # N
REPLAN_PERIOD = 0.1  # s
STOP_RADIUS = 0.05  # m: a stop counts within this of the waypoint ...
STOP_SPEED = 0.05  # m/s: ... and below this speed
MIN_PLAN_TIME = 0.3  # s: the shortest re-planned approach (a last, slow settle)
DELAY_SLOTS = 128  # samples of the delay line: delays up to 127 control periods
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
    reaction_delay: jax.Array  # () s: age of what the goal-directed operator perceives
    force_limit: jax.Array  # () N: most hand force (goal-directed)
    impulse_force: jax.Array  # (3,) N: the impulse test's push
    impulse_duration: jax.Array  # () s: how long it is held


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
    reaction_delay: jax.Array  # (2,) s: low, high of the reaction delay


def randomise(operator: Operator, ranges: Randomisation, key: jax.Array) -> Operator:
    """An operator drawn around `operator` with `ranges` (pure JAX: `vmap` over keys)."""
    k_stiff, k_damp, k_speed, k_way, k_delay = jax.random.split(key, 5)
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
        reaction_delay=scale(k_delay, ranges.reaction_delay),
    )


# --- the models as one interface: state, then one step -----------------------------------


class OperatorState(NamedTuple):
    """What the goal-directed operator remembers between control steps (the other models
    carry it unchanged)."""

    seen_p: jax.Array  # (DELAY_SLOTS, 3) m: the far end's past positions (delay line)
    seen_v: jax.Array  # (DELAY_SLOTS, 3) m/s: and velocities
    head: jax.Array  # () int32: slot of the newest sample
    target: jax.Array  # () int32: the waypoint walked to (or paused at)
    pause_end: jax.Array  # () s: end of the pause at `target`, inf while walking
    plan: jax.Array  # (6, 3) quintic coefficients of the current reference, per axis
    plan_start: jax.Array  # () s: when the plan was made
    plan_time: jax.Array  # () s: its duration
    next_replan: jax.Array  # () s


def initial_state(operator: Operator, start: jax.Array) -> OperatorState:
    """The operator at rest holding the far end at `start` (3,)."""
    dtype = start.dtype
    return OperatorState(
        seen_p=jnp.broadcast_to(start, (DELAY_SLOTS, 3)),
        seen_v=jnp.zeros((DELAY_SLOTS, 3), dtype),
        head=jnp.zeros((), jnp.int32),
        target=jnp.zeros((), jnp.int32),
        pause_end=jnp.asarray(jnp.inf, dtype),
        plan=jnp.zeros((6, 3), dtype).at[0].set(start),
        plan_start=jnp.zeros((), dtype),
        plan_time=jnp.ones((), dtype),
        next_replan=jnp.asarray(operator.start_delay, dtype),
    )


def quintic(p0, v0, a0, p1, duration) -> jax.Array:
    """(6, 3) coefficients of the minimum-jerk motion from (p0, v0, a0) to (p1, 0, 0) in
    `duration` (the quintic with those boundary conditions)."""
    T = duration
    d = p1 - p0
    return jnp.stack([
        p0,
        v0,
        a0 / 2,
        (20 * d - 12 * v0 * T - 3 * a0 * T**2) / (2 * T**3),
        (-30 * d + 16 * v0 * T + 3 * a0 * T**2) / (2 * T**4),
        (12 * d - 6 * v0 * T - a0 * T**2) / (2 * T**5),
    ])  # fmt: skip


def evaluate_plan(plan, plan_start, plan_time, time):
    """Position, velocity, acceleration (3,) each of a quintic plan at `time` (held at
    rest after its end)."""
    tau = jnp.clip(time - plan_start, 0.0, plan_time)
    powers = jnp.stack([tau**k for k in range(6)])
    rates = jnp.stack([k * tau ** max(k - 1, 0) for k in range(6)])
    curvatures = jnp.stack([k * (k - 1) * tau ** max(k - 2, 0) for k in range(6)])
    return powers @ plan, rates @ plan, curvatures @ plan


def _scripted_stop(operator: Operator, start: jax.Array, time: jax.Array) -> jax.Array:
    starts, durations = segment_times(operator, start)
    ends = starts + durations + operator.pauses
    return jnp.minimum(jnp.sum(time >= ends), operator.waypoints.shape[0] - 1).astype(jnp.int32)


def act(model: str, operator: Operator, state: OperatorState, start, time, p_end, v_end, dt):
    """One control step of the operator `model` (static).

    Returns:
        (hand force (3,), hand reference position (3,), stop index () int32: the
        waypoint walked to or paused at, new state).
    """
    if model == "scripted":
        p_ref, v_ref = reference(operator, start, time)
        force = hand_force(operator, p_ref, v_ref, p_end, v_end)
        return force, p_ref, _scripted_stop(operator, start, time), state
    if model == "impulse":
        on = (time >= operator.start_delay) & (
            time < operator.start_delay + operator.impulse_duration
        )
        force = jnp.where(on, operator.impulse_force, 0.0)
        return force, p_end, jnp.zeros((), jnp.int32), state
    return _goal_directed(operator, state, time, p_end, v_end, dt)


def _goal_directed(operator: Operator, state: OperatorState, time, p_end, v_end, dt):
    n = operator.waypoints.shape[0]
    head = (state.head + 1) % DELAY_SLOTS
    seen_p = state.seen_p.at[head].set(p_end)
    seen_v = state.seen_v.at[head].set(v_end)
    lag = jnp.clip(jnp.round(operator.reaction_delay / dt), 0, DELAY_SLOTS - 1).astype(jnp.int32)
    old = (head - lag) % DELAY_SLOTS
    perceived_p, perceived_v = seen_p[old], seen_v[old]
    # what the person believes is the state now: the delayed view, extrapolated
    believed_p = perceived_p + perceived_v * operator.reaction_delay

    goal = operator.waypoints[state.target]
    started = time >= operator.start_delay
    walking = jnp.isinf(state.pause_end)
    arrived = (
        walking & started
        & (jnp.linalg.norm(perceived_p - goal) < STOP_RADIUS)
        & (jnp.linalg.norm(perceived_v) < STOP_SPEED)
    )  # fmt: skip
    pause_end = jnp.where(arrived, time + operator.pauses[state.target], state.pause_end)
    leave = jnp.isfinite(pause_end) & (time >= pause_end) & (state.target < n - 1)
    target = jnp.where(leave, state.target + 1, state.target)
    pause_end = jnp.where(leave, jnp.inf, pause_end)
    goal = operator.waypoints[target]

    replan = started & ((time >= state.next_replan) | leave)
    offset = goal - believed_p
    distance = jnp.sqrt(offset @ offset + jnp.finfo(offset.dtype).tiny)  # no NaN gradient at 0
    duration = jnp.maximum(distance / operator.speed, MIN_PLAN_TIME)
    hand_p, hand_v, hand_a = evaluate_plan(state.plan, state.plan_start, state.plan_time, time)
    plan = jnp.where(replan, quintic(hand_p, hand_v, hand_a, goal, duration), state.plan)
    plan_start = jnp.where(replan, time, state.plan_start)
    plan_time = jnp.where(replan, duration, state.plan_time)
    next_replan = jnp.where(replan, time + REPLAN_PERIOD, state.next_replan)

    p_ref, v_ref, _ = evaluate_plan(plan, plan_start, plan_time, time)
    # A static, sector-bounded limit on the force keeps the hand impedance passive; a
    # rate limit on it did not (module docstring), so the pull's rate is left to the
    # smooth minimum-jerk intention.
    force = _clip_norm(hand_force(operator, p_ref, v_ref, p_end, v_end), operator.force_limit)
    new_state = OperatorState(
        seen_p=seen_p, seen_v=seen_v, head=head, target=target, pause_end=pause_end,
        plan=plan, plan_start=plan_start, plan_time=plan_time, next_replan=next_replan,
    )  # fmt: skip
    return force, p_ref, target, new_state


def _clip_norm(vector: jax.Array, limit: jax.Array) -> jax.Array:
    """`vector` scaled down to norm `limit` if longer (smooth, no NaN at 0)."""
    norm = jnp.sqrt(vector @ vector + jnp.finfo(vector.dtype).tiny)
    return vector * jnp.minimum(1.0, limit / norm)
