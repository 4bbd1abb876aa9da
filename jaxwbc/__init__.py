"""jaxwbc: passive whole-body control of a mobile manipulator, in JAX.

The public API, imported eagerly (as equinox and optax do). Importing jax does not start
its backend, and XLA reads XLA_FLAGS when the backend starts, so `jaxwbc.runtime
.configure()` still takes effect after `import jaxwbc` as long as no computation has run
(checked: it raises otherwise). The simulation, sweeps and export are subpackages:
`from jaxwbc import sim`, `jaxwbc.export`, `jaxwbc.sweep`.
"""

from jaxwbc.errors import ArtifactError, ConfigError, FileError, UserError

__version__ = "0.1.0"

from jaxwbc.control.controller import (
    Command,
    Info,
    Observation,
    Params,
    State,
    init,
    step,
)
from jaxwbc.control.kinematics import (
    arm_fk,
    arm_only,
    damped_pinv,
    integrate_base,
    jacobian,
    point_jacobian,
    tool_pose,
)
from jaxwbc.control.live import Controller
from jaxwbc.control.robot import Robot

__all__ = [
    "ArtifactError",
    "Command",
    "ConfigError",
    "Controller",
    "FileError",
    "Info",
    "Observation",
    "Params",
    "Robot",
    "State",
    "UserError",
    "__version__",
    "arm_fk",
    "arm_only",
    "damped_pinv",
    "init",
    "integrate_base",
    "jacobian",
    "point_jacobian",
    "step",
    "tool_pose",
]
