"""The passive whole-body controller step: variable admittance, energy tank, CBFs, one QP.

One control step (`step`) turns a sensor reading into wheel and joint speed commands:

    wrench F_e --adapt--> M, D --integrate--> xd_a --J_m^+--> qdot_adm
    CBF rows (safety, cylinders, joint limits) + tank row + speed bounds
    qdot = argmin ||qdot - qdot_adm||_W^2 + sum_m l_m delta_m^2   s.t. the rows
    tank  T <- min(T_max, T + dt F_e . J_m qdot)

The QP's variables are x = (qdot (8,), delta (k,)), one slack per CBF row:
P = diag(2 W, 2 l), q = (-2 W qdot_adm, 0); rows `normal . qdot + delta` for the CBFs
and `dt F_e^T J_m qdot` (no slack) for the tank; the speed limits are the box on qdot.

Discrete-time and design choices (see also `admittance`, `barriers`, `tank`):
- The admittance is integrated on its own (the paper's virtual dynamics): the QP's
  result does not feed back into it. Feeding back the achieved twist J_m qdot instead
  (an anti-windup) was tried and rejected: when a speed bound binds, the joint-space
  cost's compromise has spurious angular components, which the admittance then keeps
  as its own velocity. The admittance is damped, so it cannot wind up beyond F / D.
- qdot_adm is the W-weighted damped pseudo-inverse, argmin ||qdot||_W subject to
  J_m qdot = xd_a: W (`qdot_weight`) both sets the QP's cost and shares the motion
  between base and arm. With W = I it is the paper's plain J_m^+ xd_a; the plain
  pseudo-inverse favours the arm about 250-fold (a wheel rad/s moves the tool by
  r = 0.0625 m/s, an arm rad/s by about 1 m/s), so the default weights the wheels by
  r^2 / 2 to let the base carry the load.
- Faults: a non-finite observation, or a QP that did not reach its exact solution,
  gives a zero command (which keeps every barrier and the tank as they are), leaves the
  admittance and tank state unchanged, and sets `Info.fault` (bit flags below). The
  observation is sanitised before use so no NaN reaches any output or gradient.
"""

from __future__ import annotations

import dataclasses
from typing import NamedTuple

import jax
import jax.numpy as jnp
import numpy as np

from jaxwbc.control import admittance, barriers, kinematics, qp, tank
from jaxwbc.control.pytree import as_dtype, static_field
from jaxwbc.control.robot import Robot
from jaxwbc.errors import ConfigError

FAULT_NONE = 0
FAULT_NON_FINITE_OBSERVATION = 1
"""A wrench, pose, joint, obstacle or time entry was NaN or infinite."""
FAULT_QP = 2
"""The QP returned a status other than SOLVED (see `Info.qp_status`)."""

QP_OPTIONS = qp.Options(max_iter=60)

_LINEAR, _ANGULAR = slice(0, 3), slice(3, 6)


@jax.tree_util.register_dataclass
@dataclasses.dataclass(frozen=True)
class Params:
    """Every tunable of the controller (a pytree: `vmap` and `grad` reach each leaf).

    Task axes are (x, y, z, roll, pitch, yaw) of the tool twist in the world frame.
    Fields with a leading batch axis (for sweeps) are accepted by `validate`.

    Attributes:
        mass_default: (6,) M_f, kg (linear) and kg m^2 (angular). Paper: 4 kg.
        damping_default: (6,) D_f, N s/m and N m s/rad. Paper: 20 N s/m.
        alpha_a: () damping decrease per |xdd| when accelerating, N s^3/m^2.
        alpha_d: () damping increase per |xdd| when decelerating, N s^3/m^2.
        beta: () in (0, 1): the decelerating M/D ratio tends to (1 - beta) M_f/D_f.
        eta: () > 0, smoothness of that change, per unit of damping change.
        mass_min, mass_max: (6,) clamp of the adapted mass.
        damping_min, damping_max: (6,) clamp of the adapted damping (damping_min > 0).
        tank_energy_min: () eps, J: lower bound of the tank energy.
        tank_energy_init: () J, energy at `init`.
        tank_energy_max: () J, energy above it is not stored.
        gain_safety, gain_inner_cylinder, gain_outer_cylinder, gain_joint_limits: ()
            CBF gains gamma (1/s) of the class-K functions gamma h.
        weight_safety, weight_inner_cylinder, weight_outer_cylinder, weight_joint_limits:
            () slack weights l_m (priorities: larger is stiffer).
        safety_distance: () D_min, m: least plank-obstacle distance. Paper: 0.3 m.
        inner_radius: () R1, m: the tool stays outside this cylinder about the arm base.
        outer_radius: () R2, m: the tool stays inside this one (R1 < R2).
        joint_position_min, joint_position_max: (6,) rad.
        joint_speed_max: (6,) rad/s; wheel_speed_max: () rad/s.
        qdot_weight: (8,) W of the cost ||qdot - qdot_adm||_W^2 (wheels, then joints),
            also the metric of the pseudo-inverse that shares motion between them.
        enable_safety, enable_inner_cylinder, enable_outer_cylinder,
        enable_joint_limits: static bools; a disabled task's rows are masked.
        safety_arm_only: static bool: the paper's arm-only safety row instead of the
            full-Jacobian one (see `barriers.plank_safety` for why that is not the
            default).
    """

    mass_default: jax.Array
    damping_default: jax.Array
    alpha_a: jax.Array
    alpha_d: jax.Array
    beta: jax.Array
    eta: jax.Array
    mass_min: jax.Array
    mass_max: jax.Array
    damping_min: jax.Array
    damping_max: jax.Array
    tank_energy_min: jax.Array
    tank_energy_init: jax.Array
    tank_energy_max: jax.Array
    gain_safety: jax.Array
    gain_inner_cylinder: jax.Array
    gain_outer_cylinder: jax.Array
    gain_joint_limits: jax.Array
    weight_safety: jax.Array
    weight_inner_cylinder: jax.Array
    weight_outer_cylinder: jax.Array
    weight_joint_limits: jax.Array
    safety_distance: jax.Array
    inner_radius: jax.Array
    outer_radius: jax.Array
    joint_position_min: jax.Array
    joint_position_max: jax.Array
    joint_speed_max: jax.Array
    wheel_speed_max: jax.Array
    qdot_weight: jax.Array
    enable_safety: bool = static_field(True)
    enable_inner_cylinder: bool = static_field(True)
    enable_outer_cylinder: bool = static_field(True)
    enable_joint_limits: bool = static_field(True)
    safety_arm_only: bool = static_field(False)

    @classmethod
    def default(cls, dtype=None, **overrides) -> Params:
        """The paper's setting (validated); keyword arguments override fields.

        The paper gives M_f = 4 kg, D_f = 20 N s/m and D_min = 0.3 m. The rest is ours:
        - angular M_f = 10 kg m^2, D_f = 50 N m s/rad (same 0.2 s ratio as the linear
          axes): a 10 N sideways pull at the far end of the 2.5 m plank (25 N m) turns
          it at 0.5 rad/s, a walking-pace turn;
        - alpha_a = 10, alpha_d = 20 N s^3/m^2, beta = 0.5, eta = 0.2 (Lecours et al.
          2012 report gains of this order): a desired acceleration of 1 m/s^2
          halves the damping when speeding up and doubles it when stopping;
        - mass and damping may vary between 1/4 and 4 times their defaults;
        - tank: eps = 0.5 J, 5 J at start, 10 J at most;
        - CBF gains 2/s (safety) and 5/s (cylinders, joints), slack weights 1e4
          (safety, joints) and 1e3 (cylinders): safety first;
        - R1 = 0.35 m, R2 = 1.1 m (UR10e reach 1.3 m); UR10e joint ranges (+-2 pi,
          elbow +-pi) and speed limits (2.09 rad/s base and shoulder, 3.14 rad/s
          others); wheels 24 rad/s (MiR100 top speed 1.5 m/s at r = 0.0625 m).
        """
        dtype = dtype or jnp.result_type(float)
        values = {
            "mass_default": [4.0, 4.0, 4.0, 10.0, 10.0, 10.0],
            "damping_default": [20.0, 20.0, 20.0, 50.0, 50.0, 50.0],
            "alpha_a": 10.0,
            "alpha_d": 20.0,
            "beta": 0.5,
            "eta": 0.2,
            "mass_min": [1.0, 1.0, 1.0, 2.5, 2.5, 2.5],
            "mass_max": [16.0, 16.0, 16.0, 40.0, 40.0, 40.0],
            "damping_min": [5.0, 5.0, 5.0, 12.5, 12.5, 12.5],
            "damping_max": [80.0, 80.0, 80.0, 200.0, 200.0, 200.0],
            "tank_energy_min": 0.5,
            "tank_energy_init": 5.0,
            "tank_energy_max": 10.0,
            "gain_safety": 2.0,
            "gain_inner_cylinder": 5.0,
            "gain_outer_cylinder": 5.0,
            "gain_joint_limits": 5.0,
            "weight_safety": 1e4,
            "weight_inner_cylinder": 1e3,
            "weight_outer_cylinder": 1e3,
            "weight_joint_limits": 1e4,
            "safety_distance": 0.3,
            "inner_radius": 0.35,
            "outer_radius": 1.1,
            "joint_position_min": [
                -2 * np.pi,
                -2 * np.pi,
                -np.pi,
                -2 * np.pi,
                -2 * np.pi,
                -2 * np.pi,
            ],
            "joint_position_max": [2 * np.pi, 2 * np.pi, np.pi, 2 * np.pi, 2 * np.pi, 2 * np.pi],
            "joint_speed_max": [2.0944, 2.0944, 3.1416, 3.1416, 3.1416, 3.1416],
            "wheel_speed_max": 24.0,
            "qdot_weight": [0.002, 0.002, 1.0, 1.0, 1.0, 1.0, 1.0, 1.0],
        }
        flags = {f.name for f in dataclasses.fields(cls) if f.metadata.get("static")}
        unknown = set(overrides) - set(values) - flags
        if unknown:
            name = sorted(unknown)[0]
            raise ConfigError(f"Params.{name}", overrides[name], "not a field of Params")
        arrays = {
            name: as_dtype(overrides.get(name, value), dtype) for name, value in values.items()
        }
        return cls(**arrays, **{k: v for k, v in overrides.items() if k in flags}).validate()

    def validate(self) -> Params:
        """Check every field eagerly, in Python; raise `ConfigError` naming the field.

        Leaves may carry leading batch axes (a sweep's batch of settings): each setting
        is checked. Traced leaves (inside jit) are skipped: validate before tracing.
        """
        leaves = {f.name: getattr(self, f.name) for f in dataclasses.fields(self)}
        if any(isinstance(v, jax.core.Tracer) for v in leaves.values()):
            return self
        shapes = {
            "mass_default": (6,), "damping_default": (6,), "mass_min": (6,),
            "mass_max": (6,), "damping_min": (6,), "damping_max": (6,),
            "joint_position_min": (6,), "joint_position_max": (6,),
            "joint_speed_max": (6,), "qdot_weight": (8,),
        }  # fmt: skip
        v = {}
        for f in dataclasses.fields(self):
            if f.metadata.get("static"):
                if not isinstance(leaves[f.name], bool):
                    raise ConfigError(f"Params.{f.name}", leaves[f.name], "must be a bool")
                continue
            value = np.asarray(leaves[f.name], dtype=np.float64)
            shape = shapes.get(f.name, ())
            if value.shape[value.ndim - len(shape) :] != shape or value.ndim < len(shape):
                raise ConfigError(f"Params.{f.name}", value.shape, f"shape must end in {shape}")
            if not np.all(np.isfinite(value)):
                raise ConfigError(f"Params.{f.name}", value.tolist(), "must be finite")
            v[f.name] = value

        def require(name, ok, allowed):
            if not np.all(ok):
                raise ConfigError(f"Params.{name}", _worst(v[name], ok), allowed)

        for name in ("mass_default", "damping_default", "mass_min", "damping_min", "eta",
                     "gain_safety", "gain_inner_cylinder", "gain_outer_cylinder",
                     "gain_joint_limits", "weight_safety", "weight_inner_cylinder",
                     "weight_outer_cylinder", "weight_joint_limits", "safety_distance",
                     "inner_radius", "joint_speed_max", "wheel_speed_max", "qdot_weight",
                     "tank_energy_min"):  # fmt: skip
            require(name, v[name] > 0, "must be > 0")
        for name in ("alpha_a", "alpha_d"):
            require(name, v[name] >= 0, "must be >= 0")
        require("beta", (v["beta"] > 0) & (v["beta"] < 1), "must be in (0, 1)")
        require("mass_max", v["mass_max"] >= v["mass_default"], "must be >= mass_default")
        require("mass_min", v["mass_min"] <= v["mass_default"], "must be <= mass_default")
        require("damping_max", v["damping_max"] >= v["damping_default"],
                "must be >= damping_default")  # fmt: skip
        require("damping_min", v["damping_min"] <= v["damping_default"],
                "must be <= damping_default")  # fmt: skip
        require("tank_energy_init", v["tank_energy_init"] > v["tank_energy_min"],
                "must be > tank_energy_min (eps)")  # fmt: skip
        require("tank_energy_max", v["tank_energy_max"] >= v["tank_energy_init"],
                "must be >= tank_energy_init")  # fmt: skip
        require("outer_radius", v["outer_radius"] > v["inner_radius"],
                "must be > inner_radius (R1 < R2)")  # fmt: skip
        require("joint_position_max", v["joint_position_max"] > v["joint_position_min"],
                "must be > joint_position_min")  # fmt: skip
        return self


def _worst(value: np.ndarray, ok: np.ndarray):
    """The first offending entry, so the message shows a value and not a whole batch."""
    return np.broadcast_to(value, np.shape(ok))[~np.asarray(ok)].ravel()[0].item()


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
        """Build an observation, padding obstacles to `max_obstacles` masked slots."""
        dtype = dtype or jnp.result_type(float)
        points = np.zeros((0, 3)) if obstacles is None else np.asarray(obstacles, np.float64)
        count = points.shape[0]
        if points.ndim != 2 or points.shape[1] != 3 or count > max_obstacles:
            raise ConfigError(
                "Observation.obstacles", points.shape, f"shape (k, 3) with k <= {max_obstacles}"
            )
        padded = np.zeros((max_obstacles, 3))
        padded[:count] = points
        velocities = np.zeros((max_obstacles, 3))
        if obstacle_velocities is not None:
            velocities[:count] = np.asarray(obstacle_velocities, np.float64)
        mask = np.zeros(max_obstacles, bool)
        mask[:count] = True if obstacle_mask is None else np.asarray(obstacle_mask, bool)
        return cls(
            wrench=as_dtype(wrench, dtype),
            base_pose=as_dtype(base_pose, dtype),
            q_arm=as_dtype(q_arm, dtype),
            obstacles=as_dtype(padded, dtype),
            obstacle_velocities=as_dtype(velocities, dtype),
            obstacle_mask=jnp.asarray(mask),
            time=as_dtype(time, dtype),
        )


class State(NamedTuple):
    """Controller state carried between steps."""

    velocity: jax.Array  # (6,) m/s, rad/s: admittance velocity xd_a
    acceleration: jax.Array  # (6,) m/s^2, rad/s^2: admittance acceleration, last step
    mass: jax.Array  # (6,) current adapted M
    damping: jax.Array  # (6,) current adapted D
    tank_energy: jax.Array  # () J
    qdot: jax.Array  # (8,) rad/s: the last command (wheels, then joints)
    qp: qp.Solution  # last QP solution: the warm start of the next solve
    time: jax.Array  # () s: time of the last observation


class Command(NamedTuple):
    """Velocity set-points for the low-level controllers."""

    wheel_speeds: jax.Array  # (2,) rad/s: left, right
    joint_speeds: jax.Array  # (6,) rad/s


class Info(NamedTuple):
    """Diagnostics of one step (k obstacle slots)."""

    h_safety: jax.Array  # (k,) m^2: plank-obstacle barriers (masked slots included)
    distance: jax.Array  # (k,) m: plank capsule to obstacle distance d
    h_inner_cylinder: jax.Array  # () m^2
    h_outer_cylinder: jax.Array  # () m^2
    h_joint_limits: jax.Array  # (6,) rad: margin to the nearer joint limit
    slack: jax.Array  # (k + 8,) slacks in the order safety, cylinders, joints
    tank_energy: jax.Array  # () J after the step
    tank_clipped: jax.Array  # () J cut off at T_max this step
    power: jax.Array  # () W: F_e . J_m qdot
    intention: jax.Array  # (6,) int32: +1 accelerating, -1 decelerating
    mass: jax.Array  # (6,)
    damping: jax.Array  # (6,)
    admittance_velocity: jax.Array  # (6,) xd_a before the QP
    qdot_admittance: jax.Array  # (8,) J_m^+ xd_a
    qp_status: jax.Array  # () int32: a `qp` status code
    qp_iterations: jax.Array  # () int32
    fault: jax.Array  # () int32: FAULT_* bit flags, 0 when the step is healthy


def _qp_size(obs: Observation) -> tuple[int, int]:
    k = obs.obstacles.shape[0] + 2 + 6
    return 8 + k, k + 1


def init(params: Params, robot: Robot, obs: Observation) -> State:
    """Controller state at rest: default M and D, the initial tank energy."""
    del robot  # the state's shapes depend only on the observation's
    dtype = obs.wrench.dtype
    n, m = _qp_size(obs)
    zeros6 = jnp.zeros((6,), dtype)
    empty = qp.Solution(
        x=jnp.zeros((n,), dtype),
        y=jnp.zeros((m,), dtype),
        y_box=jnp.zeros((n,), dtype),
        active=jnp.zeros((m,), jnp.int32),
        active_box=jnp.zeros((n,), jnp.int32),
        status=jnp.asarray(qp.SOLVED, jnp.int32),
        iterations=jnp.asarray(0, jnp.int32),
    )
    return State(
        velocity=zeros6,
        acceleration=zeros6,
        mass=jnp.asarray(params.mass_default, dtype),
        damping=jnp.asarray(params.damping_default, dtype),
        tank_energy=jnp.asarray(params.tank_energy_init, dtype),
        qdot=jnp.zeros((8,), dtype),
        qp=empty,
        time=jnp.asarray(obs.time, dtype),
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
        >>> int(info.fault), bool(info.power > 0)
        (0, True)
    """
    obs, finite = _sanitise(obs)
    dtype = obs.wrench.dtype
    kin = kinematics.whole_body(robot, obs.base_pose, obs.q_arm)
    J = kin.jacobian

    adapted = admittance.adapt(params, state.velocity, obs.wrench)
    velocity_a, acceleration = admittance.integrate(
        adapted.mass, adapted.damping, state.velocity, obs.wrench, dt
    )
    weight = jnp.asarray(params.qdot_weight, dtype)
    scale = jax.lax.rsqrt(weight)
    qdot_adm = scale * kinematics.mm(kinematics.damped_pinv(J * scale[None, :]), velocity_a)

    safety, distance = barriers.plank_safety(
        params,
        robot,
        kin,
        obs.obstacles,
        obs.obstacle_velocities,
        obs.obstacle_mask,
        state.qdot[:2],
    )
    cylinders = barriers.workspace_cylinders(params, kin)
    joints = barriers.joint_limits(params, obs.q_arm)
    rows = barriers.stack(safety, cylinders, joints)
    k = rows.lower.shape[0]
    tank_normal, tank_lower = tank.passivity_row(params, state.tank_energy, obs.wrench, J, dt)

    inf = jnp.asarray(jnp.inf, dtype)
    A = jnp.concatenate(
        [
            jnp.concatenate([rows.normal, jnp.eye(k, dtype=dtype)], axis=1),
            jnp.concatenate([tank_normal, jnp.zeros((k,), dtype)])[None, :],
        ]
    )
    lower = jnp.concatenate([rows.lower, tank_lower[None]])
    upper = jnp.concatenate([rows.upper, inf[None]])
    P = 2 * jnp.concatenate([weight, jnp.asarray(rows.weight, dtype)])
    q = jnp.concatenate([-2 * weight * qdot_adm, jnp.zeros((k,), dtype)])
    speed_max = jnp.concatenate(
        [jnp.broadcast_to(params.wheel_speed_max, (2,)), params.joint_speed_max]
    ).astype(dtype)
    box = jnp.concatenate([speed_max, jnp.full((k,), inf)])
    solution = qp.solve(P, q, A, lower, upper, -box, box, warm_start=state.qp, options=QP_OPTIONS)

    healthy = finite & (solution.status == qp.SOLVED)
    qdot = jnp.where(healthy, solution.x[:8], 0.0)
    twist = kinematics.mm(J, qdot)
    power = jnp.sum(obs.wrench * twist)
    energy, clipped = tank.update(params, state.tank_energy, power, dt)

    keep = lambda new, old: jnp.where(healthy, new, old)  # noqa: E731
    new_state = State(
        velocity=keep(velocity_a, state.velocity),
        acceleration=keep(acceleration, state.acceleration),
        mass=keep(adapted.mass, state.mass),
        damping=keep(adapted.damping, state.damping),
        tank_energy=keep(energy, state.tank_energy),
        qdot=qdot,
        qp=jax.tree.map(keep, solution, state.qp),
        time=obs.time,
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
        slack=jnp.where(healthy, solution.x[8:], 0.0),
        tank_energy=new_state.tank_energy,
        tank_clipped=jnp.where(healthy, clipped, 0.0),
        power=jnp.where(healthy, power, 0.0),
        intention=adapted.intention,
        mass=adapted.mass,
        damping=adapted.damping,
        admittance_velocity=velocity_a,
        qdot_admittance=qdot_adm,
        qp_status=solution.status,
        qp_iterations=solution.iterations,
        fault=fault.astype(jnp.int32),
    )
    return Command(wheel_speeds=qdot[:2], joint_speeds=qdot[2:]), new_state, info
