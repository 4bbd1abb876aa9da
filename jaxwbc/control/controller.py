"""The passive whole-body controller step: variable admittance, energy tank, CBFs, one QP.

One control step (`step`) turns a sensor reading into wheel and joint speed commands:

    wrench F_e --adapt--> M, D --integrate--> xd_a --J_m^+--> qdot_adm
    CBF rows (safety, cylinders, joint limits) + tank row + speed bounds
    qdot = argmin ||qdot - qdot_adm||_W^2 + sum_m l_m delta_m^2   s.t. the rows
    tank  T <- min(T_max, T + W), W the work of the last reading on the measured motion

`Params` composes the parameters of the components, each declared and validated in its
own module: `admittance.AdmittanceParams`, `tank.TankParams`, `barriers.BarrierParams`,
`problem.MotionParams` (the QP's cost weights and speed limits). The QP itself is built
in `problem`.

Discrete-time and design choices (see also `admittance`, `barriers`, `tank`):
- The admittance is integrated on its own (the paper's virtual dynamics): the QP's
  result does not feed back into it, except where the tank limits it: then its velocity
  is scaled down along its own direction before the QP (`tank.energy_limited_scale`),
  so the tank row does not bend the command and the state follows what is implemented.
- Where a drive's speed bound binds, the admittance velocity is likewise scaled down
  along its own direction until qdot_adm fits the box (`problem.speed_limited_scale`):
  the command keeps its direction instead of the box clipping the steering away.
- The mass is passive by construction (`admittance.advance`): a step integrates with
  the previous step's mass, whose growth is bounded by what the damping dissipated.
- The tank is charged with the work of the reading on the measured tool motion
  (`tank.port_work`), from the pose of the previous step to this one's.
- With `load_compensation` the reading is compensated for the load's inertia in the last
  command's motion, as far as the measured motion followed it (`load`).
- Feeding back the achieved twist J_m qdot everywhere (an anti-windup) was tried and
  rejected: when a speed bound binds, the joint-space
  cost's compromise has spurious angular components, which the admittance then keeps
  as its own velocity. The admittance is damped, so it cannot wind up beyond F / D.
- qdot_adm is the W-weighted damped pseudo-inverse (see `problem`).
- Faults: a non-finite observation, or a QP that did not reach its exact solution,
  gives a zero command (which keeps every barrier and the tank as they are), leaves the
  admittance and tank state unchanged, and sets `Info.fault` (bit flags below). The
  observation is sanitised before use so no NaN reaches any output or gradient.
"""

from __future__ import annotations

import dataclasses
from typing import ClassVar, NamedTuple

import jax
import jax.numpy as jnp
import numpy as np

from jaxwbc.control import (
    admittance,
    barriers,
    kinematics,
    linalg,
    load,
    oscillation,
    problem,
    qp,
    tank,
)
from jaxwbc.control.fields import ParamGroup, group
from jaxwbc.control.pytree import as_dtype
from jaxwbc.control.robot import N_JOINTS, N_QDOT, N_TWIST, N_WHEELS, Robot
from jaxwbc.errors import ConfigError

FAULT_NONE = 0
FAULT_NON_FINITE_OBSERVATION = 1
"""A wrench, pose, joint, obstacle or time entry was NaN or infinite."""
FAULT_QP = 2
"""The QP returned a status other than SOLVED (see `Info.qp_status`)."""


@group
class Params:
    """Every tunable of the controller (a pytree: `vmap` and `grad` reach each leaf).

    One parameter group per component, each declared once in its own module (default,
    shape, unit, allowed range):

        params.admittance  admittance.AdmittanceParams  M_f, D_f, alpha_a, alpha_d, beta, eta,
                                                        and the clamps of M and D
        params.tank        tank.TankParams              energy_min (eps), energy_init, energy_max
        params.barriers    barriers.BarrierParams       CBF gains, slack weights, D_min, R1, R2,
                                                        joint ranges, enable_* switches
        params.motion      problem.MotionParams         qdot_weight W, joint and wheel speed
                                                        limits

    Every field also has a flat name, unique across the groups, which sweep and tuning
    specs, parameter files and `default` / `replace` accept: the field's own name
    (`alpha_a`, `inner_radius`, `qdot_weight`), or with the group's prefix
    (`tank_energy_min`); the dotted form `admittance.alpha_a` is accepted too. Leaves may
    carry a leading batch axis (a sweep's settings): `validate` checks each setting.

    Examples:
        >>> import jaxwbc
        >>> params = jaxwbc.Params.default(alpha_a=5.0)
        >>> float(params.admittance.alpha_a), float(params.get("tank_energy_min"))
        (5.0, 0.5)
    """

    admittance: admittance.AdmittanceParams
    tank: tank.TankParams
    barriers: barriers.BarrierParams
    motion: problem.MotionParams

    GROUPS: ClassVar[dict[str, type[ParamGroup]]] = {
        "admittance": admittance.AdmittanceParams,
        "tank": tank.TankParams,
        "barriers": barriers.BarrierParams,
        "motion": problem.MotionParams,
    }

    @classmethod
    def names(cls) -> dict[str, tuple[str, str]]:
        """{flat name: (group, field)} of every field, arrays and flags."""
        return {
            f"{group_type.prefix}{field}": (group_name, field)
            for group_name, group_type in cls.GROUPS.items()
            for field in (*group_type.declarations(), *group_type.flags())
        }

    @classmethod
    def scalar_names(cls) -> tuple[str, ...]:
        """The flat names of the scalar array fields (what a sweep may vary)."""
        return tuple(
            f"{group_type.prefix}{field}"
            for group_type in cls.GROUPS.values()
            for field, declaration in group_type.declarations().items()
            if declaration.shape == ()
        )

    @classmethod
    def resolve(cls, name: str, value: object = None) -> tuple[str, str]:
        """(group, field) of a flat or dotted name; an unknown name raises `ConfigError`."""
        names = cls.names()
        if name in names:
            return names[name]
        group_name, _, field = name.partition(".")
        group_type = cls.GROUPS.get(group_name)
        if group_type is not None and (
            field in group_type.declarations() or field in group_type.flags()
        ):
            return group_name, field
        raise ConfigError(f"Params.{name}", value, "not a field of Params")

    @classmethod
    def flat_name(cls, group_name: str, field: str) -> str:
        return f"{cls.GROUPS[group_name].prefix}{field}"

    @classmethod
    def default(cls, dtype=None, **overrides) -> Params:
        """The paper's setting (validated); keyword arguments (flat names) override fields.

        The defaults and their sources are in each group's declaration (its class
        docstring): `AdmittanceParams`, `TankParams`, `BarrierParams`, `MotionParams`.
        """
        by_group = {name: {} for name in cls.GROUPS}
        for name, value in overrides.items():
            group_name, field = cls.resolve(name, value)
            by_group[group_name][field] = value
        groups = {}
        for group_name, group_type in cls.GROUPS.items():
            groups[group_name] = group_type.build(dtype, **by_group[group_name])
        return cls(**groups).validate()

    @classmethod
    def paper(cls, dtype=None, **overrides) -> Params:
        """The paper read literally: the plain J_m^+ (W = I, so the arm leads until it
        reaches R2 and then only the base moves, as in the paper's Fig. h_cyl2), the
        arm-only safety row, and the adaptation law as printed (`adaptation="vector"`).
        One departure: the load's inertia is compensated (`load_compensation`), without
        which this preset cannot stand still on MJX (its arm-led motion closes the loop
        of `jaxwbc.control.load` through the stiff arm servos: 354 N at rest). The mass
        clamps are the paper's (no `load_mass_floor`). Everything else as `default`;
        keyword arguments override."""
        paper = {
            "qdot_weight": np.ones(N_QDOT), "safety_arm_only": True, "adaptation": "vector",
            "load_compensation": True, "load_mass_floor": 0.0,
        }  # fmt: skip
        return cls.default(dtype, **{**paper, **overrides})

    @classmethod
    def paper_twist(cls, dtype=None, **overrides) -> Params:
        """`paper`, with W = I read over the commands the robot takes: the base's twist
        (v, omega) and the arm joints. A MiR is commanded by its twist, and W = I over
        wheel speeds makes a base metre cost 1/r^2 = 256 times an arm radian, so the
        base barely moves (1-8% of the motion) and the paper's own "only the base moves
        at R2" cannot happen. The QP's cost is diagonal in wheel speeds, so the twist's
        metric is taken along the forward motion: v^2 = (r^2 / 2) (w_l^2 + w_r^2) when
        the wheels turn alike, a weight r^2 / 2 per wheel (turning is then weighted
        r^2 / 2 per wheel rad^2 instead of the twist's 2 r^2 / L^2).

        Without `paper`'s load compensation: with the base sharing the motion this preset
        stands still on MJX without it (2e-15 N RMS at rest), and with it a 15 N push on
        the plank sets off a growing oscillation (index above 1000 N, the tank driven
        below zero; `jaxwbc.control.load` says why)."""

        radius = float(Robot.mir100_ur10e().wheel_radius)
        weight = np.concatenate([np.full(N_WHEELS, radius * radius / 2), np.ones(N_JOINTS)])
        twist = {"qdot_weight": weight, "load_compensation": False}
        return cls.paper(dtype, **{**twist, **overrides})

    def fixed_admittance(self) -> Params:
        """These parameters with the adaptation off (alpha_a = alpha_d = 0): M = M_f and
        D = D_f throughout, the paper's comparison."""
        dtype = self.admittance.alpha_a.dtype
        zero = jnp.zeros((), dtype)
        return self.replace(alpha_a=zero, alpha_d=zero).validate()

    def get(self, name: str):
        """The leaf (or flag) of a flat or dotted name."""
        group_name, field = self.resolve(name)
        return getattr(getattr(self, group_name), field)

    def replace(self, **changes) -> Params:
        """A copy with fields changed (flat or dotted names); not validated, so that it
        also works on traced values: call `validate` on concrete ones."""
        by_group = {}
        for name, value in changes.items():
            group_name, field = self.resolve(name, value)
            by_group.setdefault(group_name, {})[field] = value
        groups = {
            group_name: dataclasses.replace(getattr(self, group_name), **fields)
            for group_name, fields in by_group.items()
        }
        return dataclasses.replace(self, **groups)

    def flat(self) -> dict[str, object]:
        """{flat name: leaf or flag} of every field."""
        return {name: self.get(name) for name in self.names()}

    def validate(self) -> Params:
        """Check every field eagerly, in Python; raise `ConfigError` naming the field
        by its flat name (`Params.beta`). Traced leaves are skipped."""
        for group_name, group_type in self.GROUPS.items():
            value = getattr(self, group_name)
            if not isinstance(value, group_type):
                raise ConfigError(f"Params.{group_name}", type(value).__name__,
                                  f"must be a {group_type.__name__}")  # fmt: skip
            value.validate("Params.", lambda field, p=group_type.prefix: f"{p}{field}")
        return self


class Observation(NamedTuple):
    """One sensor reading (k obstacle slots, fixed by the array shapes)."""

    wrench: jax.Array  # (6,) N, N m: F/T reading at the tool point, world frame
    base_pose: jax.Array  # (3,) m, m, rad: x, y, heading of the wheel-axis mid-point
    q_arm: jax.Array  # (6,) rad: arm joint positions
    obstacles: jax.Array  # (k, 3) m: obstacle points, world frame
    obstacle_velocities: jax.Array  # (k, 3) m/s: their velocities (dh/dt term)
    obstacle_mask: jax.Array  # (k,) bool: which slots hold an obstacle
    time: jax.Array  # () s

    @classmethod
    def create(
        cls,
        wrench,
        base_pose,
        q_arm,
        obstacles=None,
        obstacle_velocities=None,
        obstacle_mask=None,
        time=0.0,
        *,
        max_obstacles: int = 4,
        dtype=None,
    ) -> Observation:
        """Build an observation, padding obstacles to `max_obstacles` masked slots.

        Every argument is checked eagerly: a wrong shape or a non-number raises
        `ConfigError` naming the field (`Observation.q_arm`), its shape and the one
        expected. Non-finite values are accepted here: at run time they are what the
        step's fault flag is for.
        """
        dtype = dtype or jnp.result_type(float)
        if (
            not isinstance(max_obstacles, int)
            or isinstance(max_obstacles, bool)
            or max_obstacles < 1
        ):
            raise ConfigError("Observation.max_obstacles", max_obstacles, "an int >= 1")
        points = np.zeros((0, 3)) if obstacles is None else _numbers("obstacles", obstacles)
        count = points.shape[0] if points.ndim == 2 else -1
        if points.ndim != 2 or points.shape[1] != 3 or count > max_obstacles:
            raise ConfigError(
                "Observation.obstacles", points.shape, f"shape (k, 3) with k <= {max_obstacles}"
            )
        padded = np.zeros((max_obstacles, 3))
        padded[:count] = points
        velocities = np.zeros((max_obstacles, 3))
        if obstacle_velocities is not None:
            velocities[:count] = _shaped("obstacle_velocities", obstacle_velocities, (count, 3))
        mask = np.zeros(max_obstacles, bool)
        if obstacle_mask is None:
            mask[:count] = True
        else:
            mask[:count] = _shaped("obstacle_mask", obstacle_mask, (count,)) != 0
        return cls(
            wrench=as_dtype(_shaped("wrench", wrench, (N_TWIST,)), dtype),
            base_pose=as_dtype(_shaped("base_pose", base_pose, (3,)), dtype),
            q_arm=as_dtype(_shaped("q_arm", q_arm, (N_JOINTS,)), dtype),
            obstacles=as_dtype(padded, dtype),
            obstacle_velocities=as_dtype(velocities, dtype),
            obstacle_mask=jnp.asarray(mask),
            time=as_dtype(_shaped("time", time, ()), dtype),
        )


def _numbers(field: str, value) -> np.ndarray:
    try:
        return np.asarray(value, dtype=np.float64)
    except (TypeError, ValueError):
        raise ConfigError(f"Observation.{field}", value, "must be numbers") from None


def _shaped(field: str, value, shape: tuple[int, ...]) -> np.ndarray:
    array = _numbers(field, value)
    if array.shape != shape:
        raise ConfigError(f"Observation.{field}", array.shape, f"shape must be {shape}")
    return array


class State(NamedTuple):
    """Controller state carried between steps."""

    velocity: jax.Array  # (6,) m/s, rad/s: admittance velocity xd_a
    acceleration: jax.Array  # (6,) m/s^2, rad/s^2: admittance acceleration, last step
    mass: jax.Array  # (6,) current adapted M
    damping: jax.Array  # (6,) current adapted D
    tank_energy: jax.Array  # () J
    qdot: jax.Array  # (N_QDOT,) rad/s: the last command (wheels, then joints)
    qp: qp.Solution  # last QP solution: the warm start of the next solve
    time: jax.Array  # () s: time of the last observation
    wrench: jax.Array  # (6,) the last hand wrench (reading + load inertia), held since
    twist: jax.Array  # (6,) the last command's tool twist, J_m qdot
    twist_rate: jax.Array  # (6,) its change from the one before, per second
    tool_position: jax.Array  # (3,) m: the tool point at the last observation, world
    tool_rotation: jax.Array  # (3, 3) R_world_tool at the last observation
    force_lowpass: jax.Array  # (3,) N: the oscillation observer's slow part of the force
    oscillation_power: jax.Array  # () N^2: its windowed power above the cut-off


class Command(NamedTuple):
    """Velocity set-points for the low-level controllers."""

    wheel_speeds: jax.Array  # (N_WHEELS,) rad/s: left, right
    joint_speeds: jax.Array  # (N_JOINTS,) rad/s


class Info(NamedTuple):
    """Diagnostics of one step (k obstacle slots)."""

    h_safety: jax.Array  # (k,) m^2: plank-obstacle barriers (masked slots included)
    distance: jax.Array  # (k,) m: plank capsule to obstacle distance d
    h_inner_cylinder: jax.Array  # () m^2
    h_outer_cylinder: jax.Array  # () m^2
    h_joint_limits: jax.Array  # (6,) rad: margin to the nearer joint limit
    slack: jax.Array  # (k + 2 + N_JOINTS,) slacks: safety, cylinders, joints
    tank_energy: jax.Array  # () J after the step
    tank_clipped: jax.Array  # () J cut off at T_max this step
    power: jax.Array  # () W: the port's measured power over the last period, W_k / dt
    hand_wrench: jax.Array  # (6,) the reading with the load's inertia added back (`load`)
    energy_scale: jax.Array  # () in [0, 1]: the tank's scaling of the admittance velocity
    speed_scale: jax.Array  # () in (0, 1]: the speed box's scaling of it (`problem`)
    oscillation_index: jax.Array  # () N: RMS of the force above the operator's bandwidth
    intention: jax.Array  # (6,) int32: +1 accelerating, -1 decelerating
    mass: jax.Array  # (6,)
    damping: jax.Array  # (6,)
    admittance_velocity: jax.Array  # (6,) xd_a before the QP
    qdot_admittance: jax.Array  # (N_QDOT,) J_m^+ xd_a
    qp_status: jax.Array  # () int32: a `qp` status code
    qp_iterations: jax.Array  # () int32
    fault: jax.Array  # () int32: FAULT_* bit flags, 0 when the step is healthy


def _cbf_rows(obs: Observation) -> int:
    """CBF rows of the QP: one per obstacle slot, the two cylinders, one per joint."""
    return obs.obstacles.shape[0] + 2 + N_JOINTS


def init(params: Params, robot: Robot, obs: Observation) -> State:
    """Controller state at rest: default M and D, the initial tank energy."""
    dtype = obs.wrench.dtype
    p_tool, R_tool = kinematics.tool_pose(robot, obs.base_pose, obs.q_arm)
    zeros = jnp.zeros((N_TWIST,), dtype)
    return State(
        velocity=zeros,
        acceleration=zeros,
        mass=jnp.asarray(params.admittance.mass_default, dtype),
        damping=jnp.asarray(params.admittance.damping_default, dtype),
        tank_energy=jnp.asarray(params.tank.energy_init, dtype),
        qdot=jnp.zeros((N_QDOT,), dtype),
        qp=problem.empty_solution(_cbf_rows(obs), dtype),
        time=jnp.asarray(obs.time, dtype),
        wrench=jnp.zeros((N_TWIST,), dtype),
        twist=jnp.zeros((N_TWIST,), dtype),
        twist_rate=jnp.zeros((N_TWIST,), dtype),
        tool_position=jnp.asarray(p_tool, dtype),
        tool_rotation=jnp.asarray(R_tool, dtype),
        force_lowpass=jnp.asarray(obs.wrench[:3], dtype),
        oscillation_power=jnp.zeros((), dtype),
    )


def _sanitise(obs: Observation) -> tuple[Observation, jax.Array]:
    floats = [obs.wrench, obs.base_pose, obs.q_arm, obs.obstacles, obs.obstacle_velocities]
    finite = jnp.all(jnp.stack([jnp.all(jnp.isfinite(x)) for x in [*floats, obs.time]]))
    clean = obs._replace(
        **{
            name: jnp.where(jnp.isfinite(value), value, 0.0)
            for name, value in obs._asdict().items()
            if name != "obstacle_mask"
        }
    )
    return clean, finite


def step(
    params: Params, robot: Robot, state: State, obs: Observation, dt
) -> tuple[Command, State, Info]:
    """One control step: admittance, CBF rows, tank row, QP, tank update.

    Args:
        params: the tunables (validated beforehand, see `Params.validate`).
        robot: the geometry.
        state: from `init` or the previous step.
        obs: the sensor reading.
        dt: control period, s (the time the command will be applied for).

    Returns:
        (command, new state, diagnostics).

    Examples:
        >>> import jaxwbc
        >>> params, robot = jaxwbc.Params.default(), jaxwbc.Robot.mir100_ur10e()
        >>> obs = jaxwbc.Observation.create([5.0, 0, 0, 0, 0, 0], [0, 0, 0], robot.q_home)
        >>> state = jaxwbc.init(params, robot, obs)
        >>> command, state, info = jaxwbc.step(params, robot, state, obs, 0.002)
        >>> int(info.fault), bool(info.admittance_velocity[0] > 0)
        (0, True)
    """
    obs, finite = _sanitise(obs)
    kin = kinematics.whole_body(robot, obs.base_pose, obs.q_arm)
    J = kin.jacobian
    moved = kinematics.displacement(
        state.tool_position, state.tool_rotation, kin.p_world_tool, kin.R_world_tool
    )
    work = tank.port_work(state.wrench, moved)
    wrench = obs.wrench
    if params.admittance.load_compensation:  # static
        wrench = wrench + load.tracked_share(moved, state.twist * dt) * load.inertial_wrench(
            robot, kin.R_world_tool, state.twist, state.twist_rate
        )

    energy, clipped = tank.update(params.tank, state.tank_energy, work)

    lowpass, oscillation_power, oscillation_index = oscillation.observe(
        state.force_lowpass, state.oscillation_power, wrench[:3], dt
    )
    calm = params.admittance.oscillation_observer & (
        oscillation_index > params.admittance.oscillation_threshold
    )
    floor = admittance.mass_floor(params.admittance, robot.load_mass)
    adapted = admittance.advance(
        params.admittance, state.mass, state.damping, state.velocity, wrench, dt, calm, floor
    )
    velocity_a = adapted.velocity
    qdot_adm = problem.admittance_qdot(params.motion, J, velocity_a)
    speed_scale = problem.speed_limited_scale(params.motion, qdot_adm)
    velocity_a, qdot_adm = speed_scale * velocity_a, speed_scale * qdot_adm
    scale = tank.energy_limited_scale(
        params.tank, energy, dt * jnp.sum(wrench * linalg.mm(J, qdot_adm))
    )
    velocity_a, qdot_adm = scale * velocity_a, scale * qdot_adm
    acceleration = (velocity_a - state.velocity) / dt

    safety, distance = barriers.plank_safety(
        params.barriers,
        robot,
        kin,
        obs.obstacles,
        obs.obstacle_velocities,
        obs.obstacle_mask,
        state.qdot[:N_WHEELS],
    )
    cylinders = barriers.workspace_cylinders(params.barriers, kin)
    joints = barriers.joint_limits(params.barriers, obs.q_arm)
    rows = barriers.stack(safety, cylinders, joints)
    tank_normal, tank_lower = tank.passivity_row(params.tank, energy, wrench, J, dt)
    solution = problem.solve(
        problem.assemble(params.motion, rows, tank_normal, tank_lower, qdot_adm), state.qp
    )

    healthy = finite & (solution.status == qp.SOLVED)
    qdot = jnp.where(healthy, solution.x[:N_QDOT], 0.0)
    twist = linalg.mm(J, qdot)

    keep = lambda new, old: jnp.where(healthy, new, old)  # noqa: E731
    # The port's work happened whatever the solver did; only a reading that is not
    # finite cannot be counted (its period is counted with the next good one).
    measured = lambda new, old: jnp.where(finite, new, old)  # noqa: E731
    new_state = State(
        velocity=keep(velocity_a, state.velocity),
        acceleration=keep(acceleration, state.acceleration),
        mass=keep(adapted.mass, state.mass),
        damping=keep(adapted.damping, state.damping),
        tank_energy=measured(energy, state.tank_energy),
        qdot=qdot,
        qp=jax.tree.map(keep, solution, state.qp),
        time=obs.time,
        wrench=measured(wrench, state.wrench),
        twist=twist,
        twist_rate=(twist - state.twist) / dt,
        tool_position=measured(kin.p_world_tool, state.tool_position),
        tool_rotation=measured(kin.R_world_tool, state.tool_rotation),
        force_lowpass=measured(lowpass, state.force_lowpass),
        oscillation_power=measured(oscillation_power, state.oscillation_power),
    )
    fault = jnp.where(finite, 0, FAULT_NON_FINITE_OBSERVATION) | jnp.where(
        finite & (solution.status != qp.SOLVED), FAULT_QP, 0
    )
    info = Info(
        h_safety=safety.value,
        distance=distance,
        h_inner_cylinder=cylinders.value[0],
        h_outer_cylinder=cylinders.value[1],
        h_joint_limits=joints.value,
        slack=jnp.where(healthy, solution.x[N_QDOT:], 0.0),
        tank_energy=new_state.tank_energy,
        tank_clipped=jnp.where(finite, clipped, 0.0),
        power=jnp.where(finite, work / dt, 0.0),
        hand_wrench=wrench,
        energy_scale=scale,
        speed_scale=speed_scale,
        oscillation_index=oscillation_index,
        intention=adapted.intention,
        mass=adapted.mass,
        damping=adapted.damping,
        admittance_velocity=velocity_a,
        qdot_admittance=qdot_adm,
        qp_status=solution.status,
        qp_iterations=solution.iterations,
        fault=fault.astype(jnp.int32),
    )
    return Command(wheel_speeds=qdot[:N_WHEELS], joint_speeds=qdot[N_WHEELS:]), new_state, info
