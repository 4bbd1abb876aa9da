"""The MJX plant: the shipped MJCF (see `jaxwbc.sim.model`) in MuJoCo MJX.

Base velocity servos are driven with the unicycle's world-frame velocity
(v cos theta, v sin theta, w) recomputed every physics substep, arm velocity servos
likewise, both with position feedback on the integrated command (without it the soft
wrist servos drift under the operator's load: 0.15 m/s at the far end for a 5 N
sideways pull at kv = 100 N m s/rad). The hand force is applied at the far end
(`xfrc_applied` on the plank body). One physics step is `mjx.forward`,
`mjx.sensor_acc` (MJX skips it in a model without constraint rows, so the F/T sensors
would stay zero) and `mjx.implicit` (the model's implicitfast integrator). The reading
comes from MuJoCo's own `ft_force` / `ft_torque` sensors, rotated to the world and
calibrated (plank weight and its moment removed, from the model's plank mass and centre
of mass). It belongs to the state before the last physics step (as `mj_step` leaves
it), i.e. one 2 ms step of sensor delay, and includes the plank's inertial forces, as a
real F/T sensor does. It implements `jaxwbc.sim.plant.Plant` with only the public
`mujoco.mjx` API.

The physics step runs under `jaxwbc.sim.fusion.fusion_friendly`: MJX's small dots,
Cholesky factorisations and triangular solves written elementwise, and its small vectors
computed once instead of in every kernel that reads them (the module says why; the
closed loop 1.35-1.5x faster on CPU). The state equals MJX's own to rounding
(tests/test_sim.py); `fusion_friendly=False` runs MJX's step as it is.
"""

from __future__ import annotations

import dataclasses
from typing import NamedTuple

import jax
import jax.numpy as jnp
from mujoco import mjx

from jaxwbc.control import kinematics
from jaxwbc.control.pytree import static_field
from jaxwbc.control.robot import N_JOINTS, N_WHEELS, Robot
from jaxwbc.sim.fusion import fusion_friendly
from jaxwbc.sim.plant import Sense

GRAVITY = 9.81
# The model's qpos (and ctrl) start with the planar base joints (x, y, yaw), then the arm.
_BASE = 3
_YAW = 2
_CONTROLLED = _BASE + N_JOINTS

TRACKING_GAIN = 50.0  # 1/s: position feedback of the servos' velocity set-point


class MjxState(NamedTuple):
    data: object  # mjx.Data
    reference: jax.Array  # (3 + N_JOINTS,) integrated command: base (x, y, theta), arm joints


@jax.tree_util.register_dataclass
@dataclasses.dataclass(frozen=True)
class MjxPlant:
    """The shipped MJCF in MJX (see the module docstring). Build with `MjxPlant.create`.

    Attributes:
        model: the `mjx.Model`.
        robot: the controller's geometry (the model is generated from it).
        plank_mass: () kg, the calibration's plank mass (the model's).
        plank_com_tool: (3,) m, the plank's centre of mass in the tool frame.
        plank_body, tool_site, end_site, force_adr, torque_adr: static model indices.
        timestep: static physics step, s.
        fusion_friendly: static; run the physics step under `fusion_friendly`.
    """

    model: object
    robot: Robot
    plank_mass: jax.Array
    plank_com_tool: jax.Array
    plank_body: int = static_field(0)
    tool_site: int = static_field(0)
    end_site: int = static_field(0)
    force_adr: int = static_field(0)
    torque_adr: int = static_field(0)
    timestep: float = static_field(0.002)
    fusion_friendly: bool = static_field(True)

    @classmethod
    def create(
        cls, robot: Robot | None = None, mj_model=None, fusion_friendly: bool = True
    ) -> MjxPlant:
        """The plant of `mj_model` (default: the shipped model) in MJX."""
        import mujoco

        from jaxwbc.sim import model as model_lib

        mj_model = mj_model if mj_model is not None else model_lib.load_model()
        robot = robot if robot is not None else Robot.mir100_ur10e()
        name = lambda kind, n: mujoco.mj_name2id(mj_model, kind, n)  # noqa: E731
        plank = name(mujoco.mjtObj.mjOBJ_BODY, "plank")
        force = name(mujoco.mjtObj.mjOBJ_SENSOR, "ft_force")
        torque = name(mujoco.mjtObj.mjOBJ_SENSOR, "ft_torque")
        dtype = robot.plank_length.dtype
        return cls(
            model=mjx.put_model(mj_model),
            robot=robot,
            plank_mass=jnp.asarray(mj_model.body_mass[plank], dtype),
            plank_com_tool=jnp.asarray(mj_model.body_ipos[plank], dtype),
            plank_body=int(plank),
            tool_site=int(name(mujoco.mjtObj.mjOBJ_SITE, "tool")),
            end_site=int(name(mujoco.mjtObj.mjOBJ_SITE, "plank_end")),
            force_adr=int(mj_model.sensor_adr[force]),
            torque_adr=int(mj_model.sensor_adr[torque]),
            timestep=float(mj_model.opt.timestep),
            fusion_friendly=bool(fusion_friendly),
        )

    def init(self, base_pose, q_arm) -> MjxState:
        data = mjx.make_data(self.model)
        qpos = data.qpos.at[:_BASE].set(base_pose.astype(data.qpos.dtype))
        qpos = qpos.at[_BASE:_CONTROLLED].set(q_arm.astype(data.qpos.dtype))
        with jax.numpy_rank_promotion("allow"):  # MJX relies on implicit broadcasting
            data = mjx.forward(self.model, data.replace(qpos=qpos))
            data = mjx.sensor_acc(self.model, data)
        return MjxState(data=data, reference=qpos[:_CONTROLLED])

    def observe(self, state: MjxState) -> Sense:
        data = state.data
        base_pose = data.qpos[:_BASE]
        q_arm = data.qpos[_BASE:_CONTROLLED]
        kin, offset = kinematics.far_end(self.robot, base_pose, q_arm)
        base_velocity = data.qvel[:_BASE]
        # base twist (vx, vy, w) moved to the tool point, plus the arm's own twist
        lever = kin.p_world_tool[:2] - base_pose[:2]
        v_tool = kin.jacobian[:3, N_WHEELS:] @ data.qvel[_BASE:_CONTROLLED] + jnp.stack(
            [
                base_velocity[0] - base_velocity[2] * lever[1],
                base_velocity[1] + base_velocity[2] * lever[0],
                jnp.zeros_like(base_velocity[0]),
            ]
        )
        omega = kin.jacobian[3:, N_WHEELS:] @ data.qvel[_BASE:_CONTROLLED] + jnp.stack(
            [jnp.zeros_like(base_velocity[2]), jnp.zeros_like(base_velocity[2]), base_velocity[2]]
        )
        # wheel speeds of the measured (v, w): v along the heading (lateral slip ignored)
        c, s = jnp.cos(base_pose[2]), jnp.sin(base_pose[2])
        v = c * base_velocity[0] + s * base_velocity[1]
        wheels = jnp.stack(
            kinematics.wheels_from_unicycle(
                self.robot.wheel_radius, self.robot.wheel_separation, v, base_velocity[2]
            )
        )
        return Sense(
            base_pose=base_pose,
            q_arm=q_arm,
            p_tool=kin.p_world_tool,
            p_end=kin.p_world_tool + offset,
            v_end=v_tool + jnp.cross(omega, offset),
            qdot=jnp.concatenate([wheels, data.qvel[_BASE:_CONTROLLED]]),
        )

    def wrench(self, state: MjxState, sense: Sense, hand_force) -> jax.Array:
        """Calibrated F/T reading: world frame, about the tool point, weight removed.

        MuJoCo's force/torque sensor gives the wrench that the parent (flange) exerts on
        the child (plank), in the sensor site's frame: at rest with the plank's weight
        W = (0, 0, -m g) and the hand force F_h, it reads R_world_tool^T (-W - F_h) and
        torque R_world_tool^T (-(c x W) - r x F_h) about the tool, c the centre of mass
        and r the far end relative to the tool (checked in tests/test_sim.py). The
        reading is negated (the wrench the load puts on the sensor, as the controller
        expects) and the calibration subtracts W and c x W.
        """
        del hand_force
        data = state.data
        wrench = calibrated_wrench(
            data.site_xmat[self.tool_site].reshape(3, 3),
            data.sensordata[self.force_adr : self.force_adr + 3],
            data.sensordata[self.torque_adr : self.torque_adr + 3],
            data.xipos[self.plank_body] - data.site_xpos[self.tool_site],
            self.plank_mass,
        )
        return wrench.astype(sense.p_tool.dtype)

    def step(self, state: MjxState, command, hand_force, dt) -> MjxState:
        """Track the command for dt (a static Python float) in dt / timestep substeps.

        The low-level loops are velocity servos with position feedback on the integrated
        command (as an industrial speed interface tracks a velocity): the set-point is
        qd_cmd + TRACKING_GAIN (q_ref - q), q_ref integrated from the command (the base's
        by the exact unicycle), so a steady load does not make the joints drift.
        """
        substeps = max(1, round(dt / self.timestep))
        h = dt / substeps
        dtype = state.data.qpos.dtype
        arm = command.joint_speeds.astype(dtype)
        force = hand_force.astype(dtype)
        wheels = command.wheel_speeds.astype(dtype)

        def one(state, _):
            data, reference = state
            ctrl, reference = servo_setpoint(self.robot, reference, data.qpos, wheels, arm, h)
            return MjxState(self._physics_step(data, ctrl, force), reference), None

        state, _ = jax.lax.scan(one, state, None, length=substeps)
        return state

    def _physics_step(self, data, ctrl, force):
        if self.fusion_friendly:
            return fusion_friendly(self._mjx_step)(data, ctrl, force)
        return self._mjx_step(data, ctrl, force)

    def _mjx_step(self, data, ctrl, force):
        """forward, sensor_acc (MJX skips it without constraint rows), implicitfast."""
        # positions from the last forward: the state the force was computed for
        xfrc = data.xfrc_applied.at[self.plank_body].set(
            end_force_wrench(data.site_xpos[self.end_site], data.xipos[self.plank_body], force)
        )
        data = data.replace(ctrl=ctrl, xfrc_applied=xfrc)
        with jax.numpy_rank_promotion("allow"):  # MJX relies on implicit broadcasting
            data = mjx.forward(self.model, data)
            data = mjx.sensor_acc(self.model, data)
            return mjx.implicit(self.model, data)


def servo_setpoint(robot: Robot, reference, qpos, wheels, arm, h):
    """The velocity servos' set-point over one physics step of h, and the new reference.

    The reference (base x, y, theta by the exact unicycle, arm joints) is integrated from
    the command; the set-point is the command's world-frame velocity plus
    TRACKING_GAIN (reference - q). Shared by this plant and the native-MuJoCo simulated
    robot (`jaxwbc.deploy.sim_robot`), so both track a command the same way.
    """
    dtype = qpos.dtype
    v, w = kinematics.unicycle_velocity(robot, wheels)
    reference = jnp.concatenate(
        [
            kinematics.integrate_base(robot, reference[:_BASE], wheels, h),
            reference[_BASE:] + h * arm,
        ]
    )
    theta = qpos[_YAW]
    feedforward = jnp.concatenate(
        [jnp.stack([v * jnp.cos(theta), v * jnp.sin(theta), w]).astype(dtype), arm]
    )
    return feedforward + TRACKING_GAIN * (reference - qpos[:_CONTROLLED]), reference


def calibrated_wrench(R_world_tool, sensor_force, sensor_torque, com_from_tool, plank_mass):
    """The F/T reading as the controller expects it, from MuJoCo's force/torque sensors.

    Rotated to the world, negated (the wrench the load puts on the sensor) and calibrated:
    the plank's weight W and its moment com x W about the tool point removed
    (`MjxPlant.wrench` explains the signs).
    """
    f = -(R_world_tool @ sensor_force)
    tau = -(R_world_tool @ sensor_torque)
    zero = jnp.zeros_like(plank_mass)
    weight = jnp.stack([zero, zero, -GRAVITY * plank_mass])
    return jnp.concatenate([f - weight, tau - jnp.cross(com_from_tool, weight)])


def end_force_wrench(p_end, plank_com, force):
    """The hand force at the far end as a wrench (force, torque) about the plank's COM."""
    return jnp.concatenate([force, jnp.cross(p_end - plank_com, force)])
