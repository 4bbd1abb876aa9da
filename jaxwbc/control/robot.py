"""Geometry of the mobile manipulator: a MiR100-class differential-drive base carrying a
UR10e arm, an F/T sensor at the flange and a 2.5 m plank held at the tool.

Frames (all right-handed, z up unless said otherwise):
- world W: fixed, z up.
- base b: the mid-point of the drive-wheel axis on the floor, x forward, z up. The base
  pose is (x, y, theta) of this frame in the world.
- IO-SFL point B: the point at distance b ahead of the wheel axis on the base x axis,
  the reference point of the input-output state-feedback linearisation.
- arm base 0: the UR10e base frame (DH frame 0), mounted on the base at `p_base_arm`,
  rotated by `yaw_base_arm` about the base z axis.
- flange 6: DH frame 6 of the UR10e (the tool flange, z out of the flange).
- tool E: the plank grasp point, `p_flange_tool` / `R_flange_tool` from the flange,
  past the F/T sensor. The plank extends from E along `plank_axis_tool`.

Every length is in metres, every angle in radians.
"""

from __future__ import annotations

import dataclasses
import functools

import jax
import jax.numpy as jnp
import numpy as np

from jaxwbc.control.pytree import as_dtype
from jaxwbc.errors import ConfigError

# The sizes every module shares: qdot is (left wheel, right wheel, six arm joints), the
# task twist is (vx, vy, vz, wx, wy, wz) of the tool in the world frame.
N_WHEELS = 2
N_JOINTS = 6
N_QDOT = N_WHEELS + N_JOINTS
N_TWIST = 6


@jax.tree_util.register_dataclass
@dataclasses.dataclass(frozen=True)
class Robot:
    """Kinematic description of the mobile manipulator (a pytree of array leaves).

    Every field is an array leaf, so a batch of robots can be `vmap`ped (for example to
    study the IO-SFL offset) and gradients reach the geometry.

    Attributes:
        dh_d: (6,) m. Standard DH offsets d_i of the UR10e along z_{i-1}.
        dh_a: (6,) m. Standard DH lengths a_i along x_i.
        dh_alpha: (6,) rad. Standard DH twists alpha_i about x_i.
        wheel_radius: () m. Drive-wheel radius r.
        wheel_separation: () m. Distance L between the two drive wheels.
        io_sfl_offset: () m. Distance b of the IO-SFL point ahead of the wheel axis.
        p_base_arm: (3,) m. Arm base origin in the base frame.
        yaw_base_arm: () rad. Rotation of the arm base about the base z axis.
        p_flange_tool: (3,) m. Tool (grasp) point in the flange frame.
        R_flange_tool: (3, 3). Orientation of the tool frame in the flange frame.
        plank_axis_tool: (3,) unit vector. Direction of the plank in the tool frame.
        plank_length: () m. Length of the plank (grasp end to far end).
        plank_half_width: () m. Radius of the capsule that wraps the plank.
        q_home: (6,) rad. Arm configuration with the plank horizontal, pointing forward.
        load_mass: () kg. Mass of the held load (the plank), past the F/T sensor.
        load_com_tool: (3,) m. Its centre of mass in the tool frame.
        load_inertia_tool: (3,) kg m^2. Its principal moments about the centre of mass,
            along the tool frame's axes (`jaxwbc.control.load` compensates the reading).
    """

    dh_d: jax.Array
    dh_a: jax.Array
    dh_alpha: jax.Array
    wheel_radius: jax.Array
    wheel_separation: jax.Array
    io_sfl_offset: jax.Array
    p_base_arm: jax.Array
    yaw_base_arm: jax.Array
    p_flange_tool: jax.Array
    R_flange_tool: jax.Array
    plank_axis_tool: jax.Array
    plank_length: jax.Array
    plank_half_width: jax.Array
    q_home: jax.Array
    load_mass: jax.Array
    load_com_tool: jax.Array
    load_inertia_tool: jax.Array

    @classmethod
    def mir100_ur10e(cls, dtype=None) -> Robot:
        """The paper's robot: MiR100 base, UR10e arm, FT300-class sensor, 2.5 m plank.

        Sources of the numbers:
        - UR10e DH: Universal Robots, "DH parameters for calculations of kinematics and
          dynamics" (UR e-Series), standard DH, joint zero as in the controller.
        - MiR100 wheels: mir_robot ROS description (DFKI), mir_100 drive wheel radius
          0.0625 m, wheels at +-0.2226 m from the centre line (L = 0.4452 m).
        - Arm mount: top plate of the MiR100 is 0.352 m above the floor (MiR100 data
          sheet, 890 x 580 x 352 mm); the arm sits 0.2 m ahead of the wheel axis on a
          0.1 m adapter plate, turned by pi so that the UR "front" (-x of frame 0,
          where the stretched arm points at q = 0) faces the base's forward direction.
        - Tool: FT300-class sensor 0.0375 m thick plus a 0.05 m clamp to the grasp point.
        - Plank: the paper's 2.5 m wooden plank, wrapped in a 0.1 m radius capsule.
        - IO-SFL offset b = 0.3 m: a typical choice of the order of half the base length.
        - Load: the plank of the shipped MJCF, a 5 kg box 2.5 x 0.2 x 0.03 m from the
          grasp point along the tool z axis (centre of mass at 1.25 m).
        """
        dtype = dtype or jnp.result_type(float)
        as_array = functools.partial(as_dtype, dtype=dtype)
        return cls(
            dh_d=as_array([0.1807, 0.0, 0.0, 0.17415, 0.11985, 0.11655]),
            dh_a=as_array([0.0, -0.6127, -0.57155, 0.0, 0.0, 0.0]),
            dh_alpha=as_array([np.pi / 2, 0.0, 0.0, np.pi / 2, -np.pi / 2, 0.0]),
            wheel_radius=as_array(0.0625),
            wheel_separation=as_array(0.4452),
            io_sfl_offset=as_array(0.3),
            p_base_arm=as_array([0.2, 0.0, 0.452]),
            yaw_base_arm=as_array(np.pi),
            p_flange_tool=as_array([0.0, 0.0, 0.0875]),
            R_flange_tool=as_array(np.eye(3)),
            plank_axis_tool=as_array([0.0, 0.0, 1.0]),
            plank_length=as_array(2.5),
            plank_half_width=as_array(0.1),
            q_home=as_array(HOME_CONFIGURATION),
            load_mass=as_array(PLANK_MASS),
            load_com_tool=as_array([0.0, 0.0, 1.25]),
            load_inertia_tool=as_array(box_inertia(PLANK_MASS, (0.2, 0.03, 2.5))),
        )

    def without_load(self) -> Robot:
        """This robot holding nothing past the sensor (no inertia to compensate).

        The load must be what the sensor carries: an error in its inertia larger than the
        least rendered one (the admittance's `mass_min` and angular clamps) closes the
        loop that `jaxwbc.control.load` removes, with the opposite sign."""
        zero = jnp.zeros_like(self.load_mass)
        return dataclasses.replace(
            self, load_mass=zero, load_inertia_tool=jnp.zeros_like(self.load_inertia_tool)
        )

    def validate(self) -> Robot:
        """Check the geometry eagerly, in Python; raise `ConfigError` naming the field."""
        shapes = {
            "dh_d": (6,),
            "dh_a": (6,),
            "dh_alpha": (6,),
            "wheel_radius": (),
            "wheel_separation": (),
            "io_sfl_offset": (),
            "p_base_arm": (3,),
            "yaw_base_arm": (),
            "p_flange_tool": (3,),
            "R_flange_tool": (3, 3),
            "plank_axis_tool": (3,),
            "plank_length": (),
            "plank_half_width": (),
            "q_home": (6,),
            "load_mass": (),
            "load_com_tool": (3,),
            "load_inertia_tool": (3,),
        }
        for name, shape in shapes.items():
            value = np.asarray(getattr(self, name))
            if value.shape != shape:
                raise ConfigError(f"Robot.{name}", value.shape, f"shape must be {shape}")
            if not np.all(np.isfinite(value)):
                raise ConfigError(f"Robot.{name}", value.tolist(), "must be finite")
        for name in ("wheel_radius", "wheel_separation", "plank_length", "plank_half_width"):
            value = float(getattr(self, name))
            if value <= 0:
                raise ConfigError(f"Robot.{name}", value, "must be > 0 (metres)")
        if float(self.load_mass) < 0 or np.any(np.asarray(self.load_inertia_tool) < 0):
            raise ConfigError("Robot.load_mass", float(self.load_mass),
                              "the load's mass and inertia must be >= 0")  # fmt: skip
        if float(self.io_sfl_offset) == 0.0:
            raise ConfigError("Robot.io_sfl_offset", 0.0, "must be non-zero: IO-SFL needs b != 0")
        rotation = np.asarray(self.R_flange_tool, dtype=np.float64)
        if (
            not np.allclose(rotation @ rotation.T, np.eye(3), atol=1e-6)
            or np.linalg.det(rotation) < 0
        ):
            raise ConfigError("Robot.R_flange_tool", rotation.tolist(), "must be a rotation matrix")
        axis_norm = float(np.linalg.norm(np.asarray(self.plank_axis_tool)))
        if abs(axis_norm - 1.0) > 1e-6:
            raise ConfigError("Robot.plank_axis_tool", axis_norm, "must have unit norm")
        return self


PLANK_MASS = 5.0  # kg: the paper's plank as the shipped MJCF models it


def box_inertia(mass: float, size) -> list[float]:
    """Principal moments (kg m^2) of a uniform box of full extents `size` about its centre."""
    x, y, z = size
    return [mass * (y * y + z * z) / 12, mass * (x * x + z * z) / 12, mass * (x * x + y * y) / 12]


# The stretched UR arm points along -x of frame 0 at q = 0; with the mount turned by pi
# that is the base's forward direction. This configuration (solved numerically, rounded
# to 1e-4 rad) puts the tool 0.95 m ahead of the wheel axis, on the centre line, 1.0 m
# above the floor, with the plank pointing forward and horizontal and the tool y axis up;
# the smallest singular value of J_m there is 0.31, well clear of singularities.
HOME_CONFIGURATION = (-0.3247, -1.6369, 1.856, -0.2191, 1.2461, 0.0)
