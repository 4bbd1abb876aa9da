"""The per-rollout metrics, as running accumulators in the loop's carry.

Every metric is exact at the control rate and fixed-size under `jit` and `vmap`: the
loop folds each control step into `Accumulators` (`accumulate`) and `summarise` turns
them into `Metrics` at the end, so nothing is computed from the (decimated) log.

The 95th percentile of |F_h| comes from a fixed histogram (`FORCE_BINS` bins of
`FORCE_BIN_WIDTH` N, the last one open-ended), interpolated linearly inside the bin:
exact to the bin width (0.25 N) up to 128 N, but piecewise constant in the parameters
(its gradient is zero: tune on `effort_mean` or `effort_impulse`, which are smooth).

The energy audit, at the operator's hand: the work of the hand force, held over each
control period, on the far end's displacement over it (exact for a held force), split
into what the robot takes from the hand (`energy_taken`) and what it gives back
(`energy_given`). The robot is passive at that port when what it gives out is at most
what it took plus what its tank started with and no longer holds:
`passivity_margin` = taken + T(0) - T(t) - given >= 0 (see `jaxwbc.control.tank`). On a
rigid plank and a plant that tracks, the margin is the energy the tank cut off at T_max
plus the discretisation of the tank's rotation work; on MJX it also holds the plank's
kinetic energy, which sits between the hand and the sensor.

The oscillation index is the controller's own observer (`jaxwbc.control.oscillation`):
`oscillation_time` is the longest stretch with it above `DETECTION_THRESHOLD`, the same for
every controller.
"""

from __future__ import annotations

from typing import NamedTuple

import jax
import jax.numpy as jnp

from jaxwbc.control import oscillation
from jaxwbc.control.controller import Command, Info
from jaxwbc.control.robot import N_JOINTS, N_WHEELS
from jaxwbc.sim import operator as operator_lib
from jaxwbc.sim.plant import Sense

AUDIT_TOLERANCE = 0.05
"""J: the energy audit's slack (`passivity_margin >= -AUDIT_TOLERANCE`) for the
discretisation of the tank's rotation work and, on MJX, the plank's kinetic energy
between the hand and the sensor."""
FORCE_BINS = 512
FORCE_BIN_WIDTH = 0.25  # N
TANK_AT_EPS_TOLERANCE = 1e-3  # J: the tank counts as empty within this of eps


class Metrics(NamedTuple):
    """Per-rollout summary (scalars unless noted; a batch adds leading axes)."""

    effort_mean: jax.Array  # N: mean |F_h| over the rollout
    effort_p50: jax.Array  # N: median of |F_h| (histogram)
    effort_p95: jax.Array  # N: 95th percentile of |F_h| (histogram, see module doc)
    effort_max: jax.Array  # N
    effort_impulse: jax.Array  # N s: integral of |F_h| dt
    effort_sq_impulse: jax.Array  # N^2 s: integral of |F_h|^2 dt
    braking_impulse: jax.Array  # N s: integral of the force component opposing the motion
    positive_work: jax.Array  # J: integral of max(0, F_h . v_end) dt, the operator's work
    time_above_15: jax.Array  # s: time with |F_h| > 15 N
    time_above_20: jax.Array  # s: time with |F_h| > 20 N
    overshoot_max: jax.Array  # m: worst overshoot past a stop, along its approach
    overshoot_mean: jax.Array  # m: mean over the stops
    settling_time_mean: jax.Array  # s: first entry into the stop radius to the last exit,
    # mean over the stops reached (nan if none)
    stops_reached: jax.Array  # () int32: stops whose radius the far end entered
    peak_speed: jax.Array  # m/s: fastest far-end speed
    stopping_time: jax.Array  # s: from the peak speed to below 1% of it (inf if never)
    stopping_distance: jax.Array  # m: path of the far end after the peak speed
    completion_time: jax.Array  # s: when the far end last entered the goal tolerance
    # (inf if it is not within it at the end)
    tracking_error_rms: jax.Array  # m: RMS of |p_ref - p_end| (hand reference vs plank)
    tracking_error_max: jax.Array  # m
    tank_min: jax.Array  # J
    time_at_eps: jax.Array  # s: time with T <= eps + TANK_AT_EPS_TOLERANCE
    distance_min: jax.Array  # m: least plank-obstacle distance (inf with no obstacle)
    violation_safety: jax.Array  # m^2: worst max(0, -h) of the plank-obstacle CBFs
    violation_inner_cylinder: jax.Array  # m^2
    violation_outer_cylinder: jax.Array  # m^2
    violation_joint_limits: jax.Array  # rad
    joint_speed_peak: jax.Array  # (N_JOINTS,) rad/s: max |commanded joint speed|
    wheel_speed_peak: jax.Array  # (N_WHEELS,) rad/s: max |commanded wheel speed|
    jerk_rms: jax.Array  # m/s^3: RMS jerk of the plank's far end (the operator's hand)
    qp_faults: jax.Array  # () int32: control steps with Info.fault != 0
    energy_taken: jax.Array  # J: work of the hand on the robot, periods where it is > 0
    energy_given: jax.Array  # J: work of the robot on the hand, periods where it is > 0
    passivity_margin: jax.Array  # J: taken + T(0) - T(t) - given (>= 0: passive)
    oscillation_index_max: jax.Array  # N: largest oscillation index
    oscillation_time: jax.Array  # s: longest stretch with the index above its threshold


class Accumulators(NamedTuple):
    """The running sums, extrema and histogram behind `Metrics` (n: the waypoints)."""

    force_sum: jax.Array  # () N
    force_sq_sum: jax.Array  # () N^2
    braking_sum: jax.Array  # () N
    work_sum: jax.Array  # () W
    above_15: jax.Array  # () int32 steps
    above_20: jax.Array  # () int32 steps
    overshoot: jax.Array  # (n,) m
    first_in: jax.Array  # (n,) s: first time within the stop radius (inf: never)
    last_out: jax.Array  # (n,) s: last time outside it after that (-inf: never left)
    peak_speed: jax.Array  # () m/s
    peak_time: jax.Array  # () s
    after_peak: jax.Array  # () m: path since the peak
    stop_time: jax.Array  # () s: first time below 1% of the peak after it (inf: not yet)
    force_max: jax.Array  # () N
    force_hist: jax.Array  # (FORCE_BINS,) counts
    track_sq_sum: jax.Array  # () m^2
    track_max: jax.Array  # () m
    last_far_time: jax.Array  # () s: end of the last step spent outside the goal tolerance
    goal_distance: jax.Array  # () m: at the last step
    tank_min: jax.Array  # () J
    eps_steps: jax.Array  # () int32
    distance_min: jax.Array  # () m
    violation: jax.Array  # (4,) safety, inner, outer cylinder, joint limits
    joint_peak: jax.Array  # (N_JOINTS,) rad/s
    wheel_peak: jax.Array  # (N_WHEELS,) rad/s
    jerk_sq_sum: jax.Array  # () m^2/s^6
    v_prev: jax.Array  # (3,) m/s: far-end velocity at the last step
    a_prev: jax.Array  # (3,) m/s^2
    faults: jax.Array  # () int32
    hand_force: jax.Array  # (3,) N: the force held over the period that ends now
    hand_position: jax.Array  # (3,) m: the far end where that period began
    taken: jax.Array  # () J
    given: jax.Array  # () J
    tank_start: jax.Array  # () J
    tank_last: jax.Array  # () J
    oscillation_max: jax.Array  # () N
    oscillation_run: jax.Array  # () int32 steps above the threshold, to now
    oscillation_longest: jax.Array  # () int32 steps


def initial(sense: Sense, n_stops: int, tank_energy: jax.Array) -> Accumulators:
    """The accumulators before the first step (`tank_energy`: the controller's T(0))."""
    dtype = sense.p_end.dtype
    zero = jnp.zeros((), dtype)
    never = jnp.full((n_stops,), jnp.inf, dtype)
    return Accumulators(
        force_sum=zero,
        force_sq_sum=zero,
        braking_sum=zero,
        work_sum=zero,
        above_15=jnp.zeros((), jnp.int32),
        above_20=jnp.zeros((), jnp.int32),
        overshoot=jnp.zeros((n_stops,), dtype),
        first_in=never,
        last_out=-never,
        peak_speed=zero,
        peak_time=zero,
        after_peak=zero,
        stop_time=jnp.asarray(jnp.inf, dtype),
        force_max=zero,
        force_hist=jnp.zeros((FORCE_BINS,), dtype),
        track_sq_sum=zero,
        track_max=zero,
        last_far_time=zero,
        goal_distance=zero,
        tank_min=jnp.asarray(jnp.inf, dtype),
        eps_steps=jnp.zeros((), jnp.int32),
        distance_min=jnp.asarray(jnp.inf, dtype),
        violation=jnp.zeros((4,), dtype),
        joint_peak=jnp.zeros((N_JOINTS,), dtype),
        wheel_peak=jnp.zeros((N_WHEELS,), dtype),
        jerk_sq_sum=zero,
        v_prev=sense.v_end,
        a_prev=jnp.zeros((3,), dtype),
        faults=jnp.zeros((), jnp.int32),
        hand_force=jnp.zeros((3,), dtype),
        hand_position=sense.p_end,
        taken=zero,
        given=zero,
        tank_start=jnp.asarray(tank_energy, dtype),
        tank_last=jnp.asarray(tank_energy, dtype),
        oscillation_max=zero,
        oscillation_run=jnp.zeros((), jnp.int32),
        oscillation_longest=jnp.zeros((), jnp.int32),
    )


def accumulate(
    acc: Accumulators,
    *,
    step: jax.Array,
    time: jax.Array,
    dt: float,
    sense: Sense,
    force: jax.Array,
    p_ref: jax.Array,
    goal: jax.Array,
    goal_tolerance: jax.Array,
    obstacle_mask: jax.Array,
    command: Command,
    info: Info,
    tank_energy_min: jax.Array,
    waypoints: jax.Array,
    start: jax.Array,
    stop_index: jax.Array,
) -> Accumulators:
    """Fold control step `step` (at `time`) into the accumulators.

    `stop_index` is the waypoint the operator walks to or pauses at (`operator.act`);
    overshoot and settling at stop i are taken while it is i, overshoot along the
    approach direction from the previous waypoint (`start` before the first).
    """
    dtype = sense.p_end.dtype
    tiny = jnp.finfo(dtype).tiny
    magnitude = jnp.sqrt(force @ force + tiny)
    speed = jnp.sqrt(sense.v_end @ sense.v_end + tiny)
    moving = speed > 1e-3
    direction = jnp.where(moving, sense.v_end / speed, 0.0)
    along = force @ direction

    n = waypoints.shape[0]
    previous = jnp.concatenate([start[None, :], waypoints[:-1]])
    approach = waypoints - previous
    approach = approach / jnp.sqrt(jnp.sum(approach * approach, axis=1, keepdims=True) + tiny)
    here = jnp.arange(n) == stop_index
    past = jnp.sum((sense.p_end[None, :] - waypoints) * approach, axis=1)
    offset = sense.p_end[None, :] - waypoints
    inside = jnp.sqrt(jnp.sum(offset * offset, axis=1) + tiny) <= operator_lib.STOP_RADIUS
    first_in = jnp.where(here & inside & jnp.isinf(acc.first_in), time, acc.first_in)
    entered = jnp.isfinite(first_in)
    last_out = jnp.where(here & entered & ~inside, time, acc.last_out)
    new_peak = speed > acc.peak_speed
    slowed = jnp.isinf(acc.stop_time) & (speed < 0.01 * acc.peak_speed)
    stop_time = jnp.where(new_peak, jnp.inf, jnp.where(slowed, time, acc.stop_time))
    bin_index = jnp.clip((magnitude / FORCE_BIN_WIDTH).astype(jnp.int32), 0, FORCE_BINS - 1)
    error = jnp.linalg.norm(p_ref - sense.p_end)
    goal_distance = jnp.linalg.norm(sense.p_end - goal)
    distance = jnp.min(jnp.where(obstacle_mask, info.distance, jnp.inf))
    h_safety = jnp.min(jnp.where(obstacle_mask, info.h_safety, jnp.inf))
    h = jnp.stack(
        [
            jnp.where(jnp.isfinite(h_safety), h_safety, 0.0),
            info.h_inner_cylinder,
            info.h_outer_cylinder,
            jnp.min(info.h_joint_limits),
        ]
    )
    acceleration = (sense.v_end - acc.v_prev) / dt
    jerk = (acceleration - acc.a_prev) / dt
    warm = step >= 2  # jerk needs two earlier velocities
    hand_work = acc.hand_force @ (sense.p_end - acc.hand_position)
    oscillating = info.oscillation_index > oscillation.DETECTION_THRESHOLD
    run = jnp.where(oscillating, acc.oscillation_run + 1, 0)
    return Accumulators(
        force_sum=acc.force_sum + magnitude,
        force_sq_sum=acc.force_sq_sum + force @ force,
        braking_sum=acc.braking_sum + jnp.maximum(-along, 0.0),
        work_sum=acc.work_sum + jnp.maximum(force @ sense.v_end, 0.0),
        above_15=acc.above_15 + (magnitude > 15.0).astype(jnp.int32),
        above_20=acc.above_20 + (magnitude > 20.0).astype(jnp.int32),
        overshoot=jnp.where(here, jnp.maximum(acc.overshoot, past), acc.overshoot),
        first_in=first_in,
        last_out=last_out,
        peak_speed=jnp.maximum(acc.peak_speed, speed),
        peak_time=jnp.where(new_peak, time, acc.peak_time),
        after_peak=jnp.where(new_peak, 0.0, acc.after_peak + speed * dt),
        stop_time=stop_time,
        force_max=jnp.maximum(acc.force_max, magnitude),
        force_hist=acc.force_hist.at[bin_index].add(1.0),
        track_sq_sum=acc.track_sq_sum + error**2,
        track_max=jnp.maximum(acc.track_max, error),
        last_far_time=jnp.where(goal_distance > goal_tolerance, time + dt, acc.last_far_time),
        goal_distance=goal_distance,
        tank_min=jnp.minimum(acc.tank_min, info.tank_energy),
        eps_steps=acc.eps_steps
        + (info.tank_energy <= tank_energy_min + TANK_AT_EPS_TOLERANCE).astype(jnp.int32),
        distance_min=jnp.minimum(acc.distance_min, distance),
        violation=jnp.maximum(acc.violation, jnp.maximum(-h, 0.0)),
        joint_peak=jnp.maximum(acc.joint_peak, jnp.abs(command.joint_speeds)),
        wheel_peak=jnp.maximum(acc.wheel_peak, jnp.abs(command.wheel_speeds)),
        jerk_sq_sum=acc.jerk_sq_sum + jnp.where(warm, jerk @ jerk, 0.0),
        v_prev=sense.v_end,
        a_prev=acceleration,
        faults=acc.faults + (info.fault != 0).astype(jnp.int32),
        hand_force=force,
        hand_position=sense.p_end,
        taken=acc.taken + jnp.maximum(hand_work, 0.0),
        given=acc.given + jnp.maximum(-hand_work, 0.0),
        tank_start=acc.tank_start,
        tank_last=info.tank_energy,
        oscillation_max=jnp.maximum(acc.oscillation_max, info.oscillation_index),
        oscillation_run=run,
        oscillation_longest=jnp.maximum(acc.oscillation_longest, run),
    )


def histogram_percentile(hist: jax.Array, fraction: float, bin_width: float) -> jax.Array:
    """The `fraction` quantile of a histogram of `bin_width` bins, linear inside a bin."""
    cumulative = jnp.cumsum(hist)
    target = fraction * cumulative[-1]
    bins = hist.shape[0]
    index = jnp.clip(jnp.searchsorted(cumulative, target), 0, bins - 1)
    below = jnp.where(index > 0, cumulative[jnp.maximum(index - 1, 0)], 0.0)
    inside = jnp.maximum(hist[index], 1.0)
    return (index + jnp.clip((target - below) / inside, 0.0, 1.0)) * bin_width


def summarise(acc: Accumulators, steps: jax.Array, dt: float, goal_tolerance) -> Metrics:
    """The metrics after `steps` control steps."""
    dtype = acc.force_sum.dtype
    count = jnp.maximum(steps, 1).astype(dtype)
    done = acc.goal_distance <= goal_tolerance
    reached = jnp.isfinite(acc.first_in)
    settling = jnp.where(reached, jnp.maximum(acc.last_out - acc.first_in, 0.0), 0.0)
    n_reached = jnp.sum(reached)
    return Metrics(
        effort_mean=acc.force_sum / count,
        effort_p50=histogram_percentile(acc.force_hist, 0.5, FORCE_BIN_WIDTH),
        effort_p95=histogram_percentile(acc.force_hist, 0.95, FORCE_BIN_WIDTH),
        effort_max=acc.force_max,
        effort_impulse=acc.force_sum * dt,
        effort_sq_impulse=acc.force_sq_sum * dt,
        braking_impulse=acc.braking_sum * dt,
        positive_work=acc.work_sum * dt,
        time_above_15=acc.above_15.astype(dtype) * dt,
        time_above_20=acc.above_20.astype(dtype) * dt,
        overshoot_max=jnp.max(acc.overshoot),
        overshoot_mean=jnp.mean(acc.overshoot),
        settling_time_mean=jnp.where(
            n_reached > 0, jnp.sum(settling) / jnp.maximum(n_reached, 1), jnp.nan
        ),
        stops_reached=n_reached.astype(jnp.int32),
        peak_speed=acc.peak_speed,
        stopping_time=acc.stop_time - acc.peak_time,
        stopping_distance=acc.after_peak,
        completion_time=jnp.where(done, acc.last_far_time, jnp.inf),
        tracking_error_rms=jnp.sqrt(acc.track_sq_sum / count),
        tracking_error_max=acc.track_max,
        tank_min=acc.tank_min,
        time_at_eps=acc.eps_steps.astype(acc.force_sum.dtype) * dt,
        distance_min=acc.distance_min,
        violation_safety=acc.violation[0],
        violation_inner_cylinder=acc.violation[1],
        violation_outer_cylinder=acc.violation[2],
        violation_joint_limits=acc.violation[3],
        joint_speed_peak=acc.joint_peak,
        wheel_speed_peak=acc.wheel_peak,
        jerk_rms=jnp.sqrt(acc.jerk_sq_sum / jnp.maximum(count - 2, 1.0)),
        qp_faults=acc.faults,
        energy_taken=acc.taken,
        energy_given=acc.given,
        passivity_margin=acc.taken + acc.tank_start - acc.tank_last - acc.given,
        oscillation_index_max=acc.oscillation_max,
        oscillation_time=acc.oscillation_longest.astype(dtype) * dt,
    )
