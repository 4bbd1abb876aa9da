"""jaxwbc: passive whole-body control of a mobile manipulator, in JAX.

The public API is re-exported here lazily (PEP 562), so that `import jaxwbc` does not
start jax: the CLI and the test suite must set XLA_FLAGS (see `jaxwbc.runtime`) before
jax initialises.
"""

from __future__ import annotations

import importlib
from typing import TYPE_CHECKING

from jaxwbc.errors import ConfigError

__version__ = "0.1.0"

_LAZY = {
    "Controller": "jaxwbc.control.live",
    "Params": "jaxwbc.control.controller",
    "Observation": "jaxwbc.control.controller",
    "State": "jaxwbc.control.controller",
    "Command": "jaxwbc.control.controller",
    "Info": "jaxwbc.control.controller",
    "init": "jaxwbc.control.controller",
    "step": "jaxwbc.control.controller",
    "Robot": "jaxwbc.control.robot",
    "arm_fk": "jaxwbc.control.kinematics",
    "tool_pose": "jaxwbc.control.kinematics",
    "jacobian": "jaxwbc.control.kinematics",
    "point_jacobian": "jaxwbc.control.kinematics",
    "arm_only": "jaxwbc.control.kinematics",
    "damped_pinv": "jaxwbc.control.kinematics",
    "integrate_base": "jaxwbc.control.kinematics",
}

__all__ = ["ConfigError", "__version__", *_LAZY]

_SUBMODULES = ("export", "runtime", "selfcheck", "sim", "sweep", "control")

if TYPE_CHECKING:
    from jaxwbc.control.controller import Command as Command
    from jaxwbc.control.controller import Info as Info
    from jaxwbc.control.controller import Observation as Observation
    from jaxwbc.control.controller import Params as Params
    from jaxwbc.control.controller import State as State
    from jaxwbc.control.controller import init as init
    from jaxwbc.control.controller import step as step
    from jaxwbc.control.kinematics import arm_fk as arm_fk
    from jaxwbc.control.kinematics import arm_only as arm_only
    from jaxwbc.control.kinematics import damped_pinv as damped_pinv
    from jaxwbc.control.kinematics import integrate_base as integrate_base
    from jaxwbc.control.kinematics import jacobian as jacobian
    from jaxwbc.control.kinematics import point_jacobian as point_jacobian
    from jaxwbc.control.kinematics import tool_pose as tool_pose
    from jaxwbc.control.live import Controller as Controller
    from jaxwbc.control.robot import Robot as Robot


def __getattr__(name: str):
    if name in _SUBMODULES:
        return importlib.import_module(f"jaxwbc.{name}")
    module = _LAZY.get(name)
    if module is None:
        raise AttributeError(f"module 'jaxwbc' has no attribute {name!r}")
    value = getattr(importlib.import_module(module), name)
    globals()[name] = value
    return value


def __dir__():
    return sorted(__all__)
