"""The closed loop: plant + simulated operator + controller, as one `lax.scan`.

One control step at time t_k = k dt:

    sense = plant.observe(state)                     base pose, joints, far-end motion
    F_h = K (p_ref(t_k) - p_end) + B (v_ref - v_end)  the operator's hand force
    wrench = plant.wrench(state, sense, F_h)          the calibrated F/T reading
    command = jaxwbc.step(params, robot, ..., obs)    the controller
    state = plant.step(state, command, F_h, dt)       F_h held over the period

`rollout` is pure JAX with no Python control flow on traced values: `vmap` it over a
batch of `Params` (and/or of operator keys), `jit` it, differentiate it (issue 6) with
`checkpoint=True` to bound the memory of the backward pass. Memory is bounded in time:
the scan is nested (an outer scan over log samples, an inner one over `log_every`
control steps that keeps only the last step's sample), and every metric is a running
accumulator in the carry, exact at the control rate, not computed from the log.

The 95th percentile of |F_h| comes from a fixed histogram (`FORCE_BINS` bins of
`FORCE_BIN_WIDTH` N, the last one open-ended), interpolated linearly inside the bin:
exact to the bin width (0.25 N) up to 128 N, fixed-size under `jit` and `vmap`, but
piecewise constant in the parameters (its gradient is zero: tune on `effort_mean` or
`effort_impulse`, which are smooth).
"""

from __future__ import annotations

import functools
from typing import NamedTuple

import jax
import jax.numpy as jnp

from jaxwbc.control import controller
from jaxwbc.control.robot import Robot
from jaxwbc.sim import operator as operator_lib
from jaxwbc.sim.plant import KinematicPlant, MjxPlant
from jaxwbc.sim.scenario import Scenario

FORCE_BINS = 512
FORCE_BIN_WIDTH = 0.25  # N
TANK_AT_EPS_TOLERANCE = 1e-3  # J: the tank counts as empty within this of eps


class Log(NamedTuple):
    """One logged sample (a rollout's log has a leading (n_log,) time axis)."""

    time: jax.Array  # () s
    base_pose: jax.Array  # (3,)
    q_arm: jax.Array  # (6,) rad
    qdot: jax.Array  # (8,) rad/s commanded wheels, joints
    p_tool: jax.Array  # (3,) m
    p_end: jax.Array  # (3,) m plank far end
    p_ref: jax.Array  # (3,) m hand reference
    hand_force: jax.Array  # (3,) N
    wrench: jax.Array  # (6,) what the controller read
    tank_energy: jax.Array  # () J
    mass: jax.Array  # (6,) adapted M
    damping: jax.Array  # (6,) adapted D
    distance: jax.Array  # (k,) m plank-obstacle distances
    h_inner_cylinder: jax.Array  # () m^2
    h_outer_cylinder: jax.Array  # () m^2
    fault: jax.Array  # () int32


class Metrics(NamedTuple):
    """Per-rollout summary (scalars unless noted; a batch adds leading axes)."""

    effort_mean: jax.Array  # N: mean |F_h| over the rollout
    effort_p95: jax.Array  # N: 95th percentile of |F_h| (histogram, see module doc)
    effort_max: jax.Array  # N
    effort_impulse: jax.Array  # N s: integral of |F_h| dt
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
    joint_speed_peak: jax.Array  # (6,) rad/s: max |commanded joint speed|
    wheel_speed_peak: jax.Array  # (2,) rad/s: max |commanded wheel speed|
    jerk_rms: jax.Array  # m/s^3: RMS jerk of the plank's far end (the operator's hand)
    qp_faults: jax.Array  # () int32: control steps with Info.fault != 0


class _Accumulators(NamedTuple):
    force_sum: jax.Array
    force_max: jax.Array
    force_hist: jax.Array  # (FORCE_BINS,)
    track_sq_sum: jax.Array
    track_max: jax.Array
    last_far_time: jax.Array
    goal_distance: jax.Array
    tank_min: jax.Array
    eps_steps: jax.Array
    distance_min: jax.Array
    violation: jax.Array  # (4,)
    joint_peak: jax.Array  # (6,)
    wheel_peak: jax.Array  # (2,)
    jerk_sq_sum: jax.Array
    v_prev: jax.Array  # (3,)
    a_prev: jax.Array  # (3,)
    faults: jax.Array


class Carry(NamedTuple):
    """The scan's state between control steps."""

    plant: object  # the plant's state
    controller: controller.State
    accumulators: _Accumulators
    step: jax.Array  # () int32 control steps done
    operator: operator_lib.Operator  # this rollout's operator (absolute waypoints)
    start: jax.Array  # (3,) the far end's initial position (the path's start)
    sample: Log  # the last step's sample


def make_plant(plant, robot: Robot | None = None):
    """A plant from its name ("kinematic" or "mjx") or a plant object (returned as is)."""
    if not isinstance(plant, str):
        return plant
    robot = robot if robot is not None else Robot.mir100_ur10e()
    if plant == "kinematic":
        return KinematicPlant(robot)
    if plant == "mjx":
        return MjxPlant.create(robot)
    from jaxwbc.errors import ConfigError

    raise ConfigError("plant", plant, "must be 'mjx' or 'kinematic'")


def _observation(scenario: Scenario, sense, wrench, time) -> controller.Observation:
    return controller.Observation(
        wrench=wrench,
        base_pose=sense.base_pose,
        q_arm=sense.q_arm,
        obstacles=scenario.obstacles,
        obstacle_velocities=jnp.zeros_like(scenario.obstacles),
        obstacle_mask=scenario.obstacle_mask,
        time=time,
    )


def start(scenario: Scenario, params, plant, key=None, robot: Robot | None = None) -> Carry:
    """The carry at t = 0: plant at the scenario's start, controller at rest.

    `key` (a PRNG key) draws the operator from the scenario's `[randomise]` ranges;
    None uses the nominal operator.
    """
    robot = robot if robot is not None else plant.robot
    state = plant.init(scenario.base_pose, scenario.q_arm)
    sense = plant.observe(state)
    operator = scenario.operator
    if key is not None:
        operator = operator_lib.randomise(operator, scenario.randomisation, key)
    lift = jnp.zeros_like(sense.p_end).at[2].set(sense.p_end[2])
    operator = operator._replace(waypoints=operator.waypoints + lift[None, :])
    dtype = sense.p_end.dtype
    zero = jnp.zeros((), dtype)
    time = jnp.zeros((), dtype)
    wrench = plant.wrench(state, sense, jnp.zeros((3,), dtype))
    obs = _observation(scenario, sense, wrench, time)
    ctrl = controller.init(params, robot, obs)
    k = scenario.obstacles.shape[0]
    accumulators = _Accumulators(
        force_sum=zero,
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
        joint_peak=jnp.zeros((6,), dtype),
        wheel_peak=jnp.zeros((2,), dtype),
        jerk_sq_sum=zero,
        v_prev=sense.v_end,
        a_prev=jnp.zeros((3,), dtype),
        faults=jnp.zeros((), jnp.int32),
    )
    sample = Log(
        time=time,
        base_pose=sense.base_pose,
        q_arm=sense.q_arm,
        qdot=jnp.zeros((8,), dtype),
        p_tool=sense.p_tool,
        p_end=sense.p_end,
        p_ref=sense.p_end,
        hand_force=jnp.zeros((3,), dtype),
        wrench=wrench,
        tank_energy=ctrl.tank_energy,
        mass=ctrl.mass,
        damping=ctrl.damping,
        distance=jnp.zeros((k,), dtype),
        h_inner_cylinder=zero,
        h_outer_cylinder=zero,
        fault=jnp.zeros((), jnp.int32),
    )
    return Carry(state, ctrl, accumulators, jnp.zeros((), jnp.int32), operator, sense.p_end, sample)


def _control_step(scenario: Scenario, params, plant, robot: Robot, carry: Carry) -> Carry:
    dt = scenario.dt
    sense = plant.observe(carry.plant)
    dtype = sense.p_end.dtype
    time = carry.step.astype(dtype) * dt
    p_ref, v_ref = operator_lib.reference(carry.operator, carry.start, time)
    force = operator_lib.hand_force(carry.operator, p_ref, v_ref, sense.p_end, sense.v_end)
    wrench = plant.wrench(carry.plant, sense, force)
    obs = _observation(scenario, sense, wrench, time)
    command, ctrl, info = controller.step(params, robot, carry.controller, obs, dt)
    state = plant.step(carry.plant, command, force, dt)

    acc = carry.accumulators
    magnitude = jnp.sqrt(force @ force + jnp.finfo(dtype).tiny)
    bin_index = jnp.clip((magnitude / FORCE_BIN_WIDTH).astype(jnp.int32), 0, FORCE_BINS - 1)
    error = jnp.linalg.norm(p_ref - sense.p_end)
    goal = carry.operator.waypoints[-1]
    goal_distance = jnp.linalg.norm(sense.p_end - goal)
    distance = jnp.min(jnp.where(scenario.obstacle_mask, info.distance, jnp.inf))
    h_safety = jnp.min(jnp.where(scenario.obstacle_mask, info.h_safety, jnp.inf))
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
    warm = carry.step >= 2  # jerk needs two earlier velocities
    qdot = jnp.concatenate([command.wheel_speeds, command.joint_speeds])
    accumulators = _Accumulators(
        force_sum=acc.force_sum + magnitude,
        force_max=jnp.maximum(acc.force_max, magnitude),
        force_hist=acc.force_hist.at[bin_index].add(1.0),
        track_sq_sum=acc.track_sq_sum + error**2,
        track_max=jnp.maximum(acc.track_max, error),
        last_far_time=jnp.where(
            goal_distance > scenario.goal_tolerance, time + dt, acc.last_far_time
        ),
        goal_distance=goal_distance,
        tank_min=jnp.minimum(acc.tank_min, info.tank_energy),
        eps_steps=acc.eps_steps
        + (info.tank_energy <= params.tank_energy_min + TANK_AT_EPS_TOLERANCE).astype(jnp.int32),
        distance_min=jnp.minimum(acc.distance_min, distance),
        violation=jnp.maximum(acc.violation, jnp.maximum(-h, 0.0)),
        joint_peak=jnp.maximum(acc.joint_peak, jnp.abs(command.joint_speeds)),
        wheel_peak=jnp.maximum(acc.wheel_peak, jnp.abs(command.wheel_speeds)),
        jerk_sq_sum=acc.jerk_sq_sum + jnp.where(warm, jerk @ jerk, 0.0),
        v_prev=sense.v_end,
        a_prev=acceleration,
        faults=acc.faults + (info.fault != 0).astype(jnp.int32),
    )
    sample = Log(
        time=time,
        base_pose=sense.base_pose,
        q_arm=sense.q_arm,
        qdot=qdot,
        p_tool=sense.p_tool,
        p_end=sense.p_end,
        p_ref=p_ref,
        hand_force=force,
        wrench=wrench,
        tank_energy=info.tank_energy,
        mass=info.mass,
        damping=info.damping,
        distance=info.distance,
        h_inner_cylinder=info.h_inner_cylinder,
        h_outer_cylinder=info.h_outer_cylinder,
        fault=info.fault,
    )
    return carry._replace(
        plant=state, controller=ctrl, accumulators=accumulators, step=carry.step + 1,
        sample=sample,
    )  # fmt: skip


def advance(
    scenario: Scenario,
    params,
    plant,
    carry: Carry,
    n_log: int,
    robot: Robot | None = None,
    checkpoint: bool = False,
) -> tuple[Carry, Log]:
    """Run n_log * scenario.log_every control steps; return the carry and n_log samples.

    `checkpoint=True` wraps each control step in `jax.checkpoint` (rematerialised in
    the backward pass: memory of a gradient bounded by one step per log sample).
    """
    robot = robot if robot is not None else plant.robot
    body = functools.partial(_control_step, scenario, params, plant, robot)
    if checkpoint:
        body = jax.checkpoint(body)

    def inner(carry, _):
        return body(carry), None

    def outer(carry, _):
        carry, _ = jax.lax.scan(inner, carry, None, length=scenario.log_every)
        return carry, carry.sample

    return jax.lax.scan(outer, carry, None, length=n_log)


def finish(scenario: Scenario, carry: Carry) -> Metrics:
    """The metrics of a finished (or partial) rollout from its carry."""
    acc = carry.accumulators
    dt = scenario.dt
    count = jnp.maximum(carry.step, 1).astype(acc.force_sum.dtype)
    cumulative = jnp.cumsum(acc.force_hist)
    target = 0.95 * cumulative[-1]
    index = jnp.clip(jnp.searchsorted(cumulative, target), 0, FORCE_BINS - 1)
    below = jnp.where(index > 0, cumulative[jnp.maximum(index - 1, 0)], 0.0)
    inside = jnp.maximum(acc.force_hist[index], 1.0)
    p95 = (index + jnp.clip((target - below) / inside, 0.0, 1.0)) * FORCE_BIN_WIDTH
    done = acc.goal_distance <= scenario.goal_tolerance
    return Metrics(
        effort_mean=acc.force_sum / count,
        effort_p95=p95,
        effort_max=acc.force_max,
        effort_impulse=acc.force_sum * dt,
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
    )


def batched(fn, devices=None):
    """`jit` of `fn` `vmap`ped over the leading axis of every argument, split over devices.

    With more than one device (see `jaxwbc.runtime.configure(host_device_count=N)`) the
    batch is split with `shard_map`, so that each device runs its share on its own. A
    plain `vmap` with the batch axis sharded by `NamedSharding` was 30x *slower* here:
    the QP's bounded loops reduce their stopping test over the whole batch, which then
    becomes a cross-device reduction at every iteration. The batch size must be a
    multiple of the device count. `check_vma=False`: the QP's batching rule builds
    loop carries that are not annotated as varying over the mesh axis.

    Examples:
        >>> run = batched(lambda p: rollout(scenario, p, plant))  # doctest: +SKIP
        >>> metrics, log = run(batch_of_params)  # doctest: +SKIP
    """
    import numpy as np
    from jax.sharding import Mesh, PartitionSpec

    devices = jax.devices() if devices is None else list(devices)
    vmapped = jax.vmap(fn)
    if len(devices) == 1:
        return jax.jit(vmapped)
    mesh = Mesh(np.asarray(devices), ("batch",))
    spec = PartitionSpec("batch")
    return jax.jit(
        jax.shard_map(vmapped, mesh=mesh, in_specs=spec, out_specs=spec, check_vma=False)
    )


def rollout(
    scenario: Scenario,
    params,
    plant="kinematic",
    key=None,
    robot: Robot | None = None,
    checkpoint: bool = False,
) -> tuple[Metrics, Log]:
    """Simulate `scenario` in closed loop with the controller `params`.

    Args:
        scenario: from `jaxwbc.sim.scenario.load` / `builtin`.
        params: `jaxwbc.Params` (validated; a batch via `jax.vmap`).
        plant: "kinematic", "mjx", or a plant object (`KinematicPlant`, `MjxPlant`);
            under `jit` pass an object (it is a pytree) or mark `plant` static.
        key: PRNG key for the operator's randomisation, or None (nominal operator).
        robot: the controller's geometry (default: the plant's).
        checkpoint: rematerialise each control step in the backward pass.

    Returns:
        (Metrics, Log with a leading (scenario.n_log,) time axis).

    Examples:
        >>> import jax, jaxwbc
        >>> from jaxwbc.sim import rollout, scenario
        >>> sc = scenario.builtin("straight").replace(duration=0.2)
        >>> metrics, log = rollout.rollout(sc, jaxwbc.Params.default())
        >>> int(metrics.qp_faults), log.time.shape
        (0, (10,))
    """
    plant = make_plant(plant, robot)
    carry = start(scenario, params, plant, key, robot)
    carry, log = advance(scenario, params, plant, carry, scenario.n_log, robot, checkpoint)
    return finish(scenario, carry), log
