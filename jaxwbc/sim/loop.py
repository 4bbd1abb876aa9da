"""The closed loop: plant + simulated operator + controller, as one `lax.scan`.

One control step at time t_k = k dt:

    sense = plant.observe(state)                     base pose, joints, far-end motion
    F_h = operator.act(...)                           the operator's hand force
    wrench = plant.wrench(state, sense, F_h)          the calibrated F/T reading
    command = jaxwbc.step(params, robot, ..., obs)    the controller
    state = plant.step(state, command, F_h, dt)       F_h held over the period

`rollout` is pure JAX with no Python control flow on traced values: `vmap` it over a
batch of `Params` (and/or of operator keys), `jit` it, differentiate it with
`checkpoint=True` to bound the memory of the backward pass. Memory is bounded in time:
the scan is nested (an outer scan over log samples, an inner one over `log_every`
control steps that keeps only the last step's sample), and every metric is a running
accumulator in the carry (`jaxwbc.sim.metrics`), exact at the control rate, not
computed from the log. Batching over devices is `jaxwbc.sim.batch`.
"""

from __future__ import annotations

import functools
from typing import NamedTuple

import jax
import jax.numpy as jnp

from jaxwbc.control import controller
from jaxwbc.control.robot import N_QDOT, Robot
from jaxwbc.sim import metrics as metrics_lib
from jaxwbc.sim import operator as operator_lib
from jaxwbc.sim.metrics import Metrics
from jaxwbc.sim.plant import Plant, PlantState
from jaxwbc.sim.plants import DEFAULT_PLANT, make_plant
from jaxwbc.sim.scenario import Scenario


class Log(NamedTuple):
    """One logged sample (a rollout's log has a leading (n_log,) time axis)."""

    time: jax.Array  # () s
    base_pose: jax.Array  # (3,)
    q_arm: jax.Array  # (N_JOINTS,) rad
    qdot: jax.Array  # (N_QDOT,) rad/s commanded wheels, joints
    p_tool: jax.Array  # (3,) m
    p_end: jax.Array  # (3,) m plank far end
    p_ref: jax.Array  # (3,) m hand reference
    hand_force: jax.Array  # (3,) N
    wrench: jax.Array  # (N_TWIST,) what the controller read
    tank_energy: jax.Array  # () J
    mass: jax.Array  # (N_TWIST,) adapted M
    damping: jax.Array  # (N_TWIST,) adapted D
    distance: jax.Array  # (k,) m plank-obstacle distances
    h_inner_cylinder: jax.Array  # () m^2
    h_outer_cylinder: jax.Array  # () m^2
    fault: jax.Array  # () int32


class Carry(NamedTuple):
    """The scan's state between control steps."""

    plant: PlantState
    controller: controller.State
    accumulators: metrics_lib.Accumulators
    step: jax.Array  # () int32 control steps done
    operator: operator_lib.Operator  # this rollout's operator (absolute waypoints)
    operator_state: operator_lib.OperatorState  # what the goal-directed operator remembers
    start: jax.Array  # (3,) the far end's initial position (the path's start)
    sample: Log  # the last step's sample
    # the readings not yet delivered, oldest first: (sensor_delay_steps, ...) each of
    # wrench, base_pose, q_arm
    in_transit: tuple[jax.Array, jax.Array, jax.Array]


def _observation(scenario: Scenario, reading, time) -> controller.Observation:
    wrench, base_pose, q_arm = reading
    return controller.Observation(
        wrench=wrench,
        base_pose=base_pose,
        q_arm=q_arm,
        obstacles=scenario.obstacles,
        obstacle_velocities=jnp.zeros_like(scenario.obstacles),
        obstacle_mask=scenario.obstacle_mask,
        time=time,
    )


def _deliver(in_transit, reading):
    """(the reading `sensor_delay_steps` periods old, what is still in transit): the
    controller of a delayed scenario gets the oldest reading and this one joins the end."""
    if in_transit[0].shape[0] == 0:
        return reading, in_transit
    oldest = tuple(line[0] for line in in_transit)
    return oldest, tuple(
        jnp.concatenate([line[1:], new[None]])
        for line, new in zip(in_transit, reading, strict=True)
    )


def start(scenario: Scenario, params, plant: Plant, key=None, robot: Robot | None = None) -> Carry:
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
    reading = (wrench, sense.base_pose, sense.q_arm)
    obs = _observation(scenario, reading, time)
    ctrl = controller.init(params, robot, obs)
    # at rest before t = 0, the robot read then what it reads at t = 0
    delay = scenario.sensor_delay_steps
    in_transit = tuple(jnp.broadcast_to(x, (delay, *x.shape)) for x in reading)
    k = scenario.obstacles.shape[0]
    accumulators = metrics_lib.initial(sense, operator.waypoints.shape[0], ctrl.tank_energy)
    sample = Log(
        time=time,
        base_pose=sense.base_pose,
        q_arm=sense.q_arm,
        qdot=jnp.zeros((N_QDOT,), dtype),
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
    return Carry(
        plant=state,
        controller=ctrl,
        accumulators=accumulators,
        step=jnp.zeros((), jnp.int32),
        operator=operator,
        operator_state=operator_lib.initial_state(operator, sense.p_end),
        start=sense.p_end,
        sample=sample,
        in_transit=in_transit,
    )


def _control_step(scenario: Scenario, params, plant: Plant, robot: Robot, carry: Carry) -> Carry:
    dt = scenario.dt
    sense = plant.observe(carry.plant)
    dtype = sense.p_end.dtype
    time = carry.step.astype(dtype) * dt
    force, p_ref, stop_index, operator_state = operator_lib.act(
        scenario.operator_model, carry.operator, carry.operator_state, carry.start, time,
        sense.p_end, sense.v_end, dt,
    )  # fmt: skip
    wrench = plant.wrench(carry.plant, sense, force)
    reading, in_transit = _deliver(carry.in_transit, (wrench, sense.base_pose, sense.q_arm))
    obs = _observation(scenario, reading, time)
    command, ctrl, info = controller.step(params, robot, carry.controller, obs, dt)
    state = plant.step(carry.plant, command, force, dt)

    accumulators = metrics_lib.accumulate(
        carry.accumulators,
        step=carry.step,
        time=time,
        dt=dt,
        sense=sense,
        force=force,
        p_ref=p_ref,
        goal=carry.operator.waypoints[-1],
        goal_tolerance=scenario.goal_tolerance,
        obstacle_mask=scenario.obstacle_mask,
        command=command,
        info=info,
        tank_energy_min=params.tank.energy_min,
        waypoints=carry.operator.waypoints,
        start=carry.start,
        stop_index=stop_index,
    )
    qdot = jnp.concatenate([command.wheel_speeds, command.joint_speeds])
    sample = Log(
        time=time,
        base_pose=sense.base_pose,
        q_arm=sense.q_arm,
        qdot=qdot,
        p_tool=sense.p_tool,
        p_end=sense.p_end,
        p_ref=p_ref,
        hand_force=force,
        wrench=reading[0],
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
        operator_state=operator_state, sample=sample, in_transit=in_transit,
    )  # fmt: skip


def advance(
    scenario: Scenario,
    params,
    plant: Plant,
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
    carry = _batched_from_the_start(params, carry)
    body = functools.partial(_control_step, scenario, params, plant, robot)
    if checkpoint:
        body = jax.checkpoint(body)

    def inner(carry, _):
        return body(carry), None

    def outer(carry, _):
        carry, _ = jax.lax.scan(inner, carry, None, length=scenario.log_every)
        return carry, carry.sample

    return jax.lax.scan(outer, carry, None, length=n_log)


def _batched_from_the_start(params, carry: Carry) -> Carry:
    """`carry` with its evolving leaves tied to `params` and to the carry's own leaves by
    an exact zero, so that under `vmap` they are batched before the first step.

    After one step they are batched anyway. But scan's batching rule finds that out by a
    fixed point that batches the whole body once per round, and the nested scans multiply
    the rounds: it was most of a rollout's tracing time under `vmap`. Batched from the
    start, each scan settles in one round. The constant leaves (the operator's plan, the
    path's start, the step counter) are left as they are.
    """
    leaves = [x for x in jax.tree.leaves((params, carry)) if _numeric(x)]
    tag = sum(jnp.sum(jnp.asarray(x, jnp.float32)) for x in leaves)
    # +0 even where tag is inf or NaN, and x - (+0) is x to the bit (-0 included); its
    # tangent (0 too) depends on params, so the tangent carries are batched as well
    zero = 0.0 * jnp.abs(jnp.where(jnp.isfinite(tag), tag, 0.0))

    def tie(x):
        if not _numeric(x):
            return x
        return x | (zero != 0) if x.dtype == jnp.bool_ else x - zero.astype(x.dtype)

    evolving = ("plant", "controller", "accumulators", "operator_state", "sample", "in_transit")
    return carry._replace(**{name: jax.tree.map(tie, getattr(carry, name)) for name in evolving})


def _numeric(x) -> bool:
    return not jax.dtypes.issubdtype(jnp.result_type(x), jax.dtypes.extended)


def finish(scenario: Scenario, carry: Carry) -> Metrics:
    """The metrics of a finished (or partial) rollout from its carry."""
    return metrics_lib.summarise(
        carry.accumulators, carry.step, scenario.dt, scenario.goal_tolerance
    )


def rollout(
    scenario: Scenario,
    params,
    plant: str | Plant = DEFAULT_PLANT,
    key=None,
    robot: Robot | None = None,
    checkpoint: bool = False,
) -> tuple[Metrics, Log]:
    """Simulate `scenario` in closed loop with the controller `params`.

    Args:
        scenario: from `jaxwbc.sim.scenario.load` / `builtin`.
        params: `jaxwbc.Params` (validated; a batch via `jax.vmap`).
        plant: a name of `jaxwbc.sim.plants.PLANTS` or a `Plant` object; under `jit`
            pass an object (it is a pytree) or mark `plant` static.
        key: PRNG key for the operator's randomisation, or None (nominal operator).
        robot: the controller's geometry (default: the plant's).
        checkpoint: rematerialise each control step in the backward pass.

    Returns:
        (Metrics, Log with a leading (scenario.n_log,) time axis).

    Examples:
        >>> import jax, jaxwbc
        >>> from jaxwbc import sim
        >>> sc = sim.builtin_scenario("straight").replace(duration=0.2)
        >>> metrics, log = sim.rollout(sc, jaxwbc.Params.default())
        >>> int(metrics.qp_faults), log.time.shape
        (0, (10,))
    """
    plant = make_plant(plant, robot)
    carry = start(scenario, params, plant, key, robot)
    carry, log = advance(scenario, params, plant, carry, scenario.n_log, robot, checkpoint)
    return finish(scenario, carry), log
