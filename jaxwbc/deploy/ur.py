"""The UR10e through ur_rtde (`pip install 'jaxwbc[robot]'`), and its wrench in our frames.

`UrArm` reads the joints (`RTDEReceiveInterface.getActualQ`) and the wrench
(`getActualTCPForce`) and commands joint speeds (`RTDEControlInterface.speedJ`), with
`speedStop` as the drives' own stop. ur_rtde is imported when a `UrArm` is made, so the
rest of jaxwbc runs without it.

The arm's own stop when the loop stops. ur_rtde's control script repeats the last
`speedJ` target until told otherwise, so a stalled or dead loop would leave the arm
moving: `UrArm` enables the RTDE watchdog (`setWatchdog`, `watchdog_frequency`, default
a tenth of the rate) and kicks it on every send (`kickWatchdog`), so the controller
stops the arm by itself when sends stop for more than its period.

Time stamps. The getters return the receive thread's cached state; the sample's age is
from RTDE's own `getTimestamp` (the controller's clock): the perf_counter stamp of a
reading is when that timestamp last advanced, so a frozen stream ages and the
`stale-wrench` / `stale-joints` rules see it. A protective or emergency stop
(`isProtectiveStopped`, `isEmergencyStopped`) makes `read` raise `CommunicationError`:
the arm no longer follows commands (the `comm-loss` rule trips).

Acknowledgement. `command_stamp` is the last send that `speedJ` accepted (the RTDE input
written), not proof that the arm executes it: on the real arm the `command-ack` rule
catches a refused or lost link, and a stopped arm is caught by the checks above.

The wrench. UR reports the external wrench at the TCP, expressed in the arm's base frame
(the frame of its DH parameters: DH frame 0, which the controller's `Robot` also uses),
with the payload's weight removed when the payload is set in the robot's installation.
Set the payload's mass and centre of gravity (sensor, gripper and plank together):
zeroing alone removes the offset at one pose only, and a turned 2.5 m plank would leak
its weight into force and torque. The controller wants the wrench the load puts on the
robot at its tool point, in the world frame: `wrench_to_world` rotates force and torque
by the arm base's world orientation (base heading + `yaw_base_arm`) and moves the torque
from the TCP to the tool point, tau_tool = tau_tcp + (p_tcp - p_tool) x F (no shift when
the UR's TCP is set at the grasp point, as recommended). Zeroing: with the payload set,
the plank held still in the gripper and nobody touching it, `UrArm.zero_sensor()`
(`zeroFtSensor`) removes the sensor's offset; do it at every start, before the person
takes the far end. This reads the UR's built-in F/T sensor; a flange-mounted one (an
FT300, say) needs its own reader with the same frame transform.

Not run against a UR10e (there is none here): the frames are tested against MuJoCo's
kinematics of the shipped model, the sign convention (positive force along a push) is
UR's documented one and must be checked on the robot (docs/robot.md: the hardware checklist).
"""

from __future__ import annotations

import math
import time

import jax
import jax.numpy as jnp
import numpy as np

from jaxwbc.control import kinematics
from jaxwbc.control.robot import Robot
from jaxwbc.deploy.interface import CommunicationError
from jaxwbc.errors import UserError

INSTALL_HINT = "the UR10e adapter needs ur_rtde: pip install 'jaxwbc[robot]'"


def import_rtde():
    """(rtde_control, rtde_receive), or a one-line error saying how to install them."""
    try:
        import rtde_control
        import rtde_receive
    except ImportError:
        raise UserError(INSTALL_HINT) from None
    return rtde_control, rtde_receive


def wrench_to_world(geometry: Robot, base_pose, q_arm, ur_wrench, tcp_in_flange=None) -> np.ndarray:
    """(6,) the controller's wrench (world frame, about the tool point) from UR's reading.

    Args:
        ur_wrench: (6,) `getActualTCPForce`: N in the arm base frame, N m about the TCP.
        tcp_in_flange: (3,) m, the TCP set in the UR's installation, in the flange frame
            (None: the controller's tool point, `geometry.p_flange_tool`).
    """
    tcp = geometry.p_flange_tool if tcp_in_flange is None else tcp_in_flange
    args = (np.asarray(a, np.float64) for a in (base_pose, q_arm, ur_wrench, tcp))
    return np.asarray(_wrench_to_world(geometry, *args))


@jax.jit
def _wrench_to_world(robot: Robot, base_pose, q_arm, ur_wrench, tcp):
    # the arm base is the base frame turned by yaw_base_arm: a rotation about z by both
    R_world_arm = kinematics.rot_z(base_pose[2] + robot.yaw_base_arm)
    p_tool, R_world_tool = kinematics.tool_pose(robot, base_pose, q_arm)
    R_world_flange = R_world_tool @ robot.R_flange_tool.T
    p_tcp = p_tool + R_world_flange @ (tcp - robot.p_flange_tool)
    force = R_world_arm @ ur_wrench[:3]
    torque = R_world_arm @ ur_wrench[3:] + jnp.cross(p_tcp - p_tool, force)
    return jnp.concatenate([force, torque])


class UrArm:
    """One UR10e over RTDE (see the module docstring).

    Args:
        host: the robot's address.
        rate: RTDE frequency, Hz (the control loop's).
        acceleration: rad/s^2 of `speedJ` (the leading axis's).
        stop_deceleration: rad/s^2 of `speedStop`.
    """

    def __init__(
        self,
        host: str,
        *,
        rate: float = 500.0,
        acceleration: float = 4.0,
        stop_deceleration: float = 4.0,
        watchdog_frequency: float | None = None,
    ):
        rtde_control, rtde_receive = import_rtde()
        self.receive = rtde_receive.RTDEReceiveInterface(host, rate)
        self.control = rtde_control.RTDEControlInterface(host, rate)
        self.control.setWatchdog(watchdog_frequency or rate / 10)
        self.period = 1.0 / rate
        self.acceleration = acceleration
        self.stop_deceleration = stop_deceleration
        self.command_stamp = float("nan")
        self._controller_time = None
        self._sample_stamp = -math.inf

    def read(self) -> tuple[np.ndarray, np.ndarray, float]:
        """(q (6,) rad, UR wrench (6,), perf_counter s of the sample; see the docstring)."""
        controller_time = self.receive.getTimestamp()
        if controller_time != self._controller_time:
            self._controller_time, self._sample_stamp = controller_time, time.perf_counter()
        if self.receive.isProtectiveStopped() or self.receive.isEmergencyStopped():
            raise CommunicationError("UR10e: protective or emergency stop")
        q = np.asarray(self.receive.getActualQ(), dtype=np.float64)
        wrench = np.asarray(self.receive.getActualTCPForce(), dtype=np.float64)
        return q, wrench, self._sample_stamp

    def send(self, joint_speeds, stamp: float) -> bool:
        """Kick the RTDE watchdog and set the speed target (True if accepted)."""
        self.control.kickWatchdog()
        ok = bool(self.control.speedJ(list(map(float, joint_speeds)), self.acceleration,
                                      self.period))  # fmt: skip
        if ok:
            self.command_stamp = stamp
        return ok

    def stop(self) -> None:
        """`speedStop`: a synchronous script command, it blocks until the arm decelerates."""
        self.control.speedStop(self.stop_deceleration)

    def zero_sensor(self) -> None:
        """Zero the F/T sensor (payload set, the plank held, nobody touching it)."""
        self.control.zeroFtSensor()

    def close(self) -> None:
        """Stop, then end the script and both connections, each attempted in turn."""
        errors = []
        for action in (self.stop, self.control.stopScript, self.control.disconnect,
                       self.receive.disconnect):  # fmt: skip
            try:
                action()
            except RuntimeError as error:  # ur_rtde's error on a lost connection
                errors.append(str(error))
        if errors:
            raise CommunicationError("UR10e close: " + "; ".join(errors))
