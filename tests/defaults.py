"""What the tests build alike from the package's defaults: the shipped robot (with the
plank's load, and without it as in the paper), the default Params and the control period.
Built once here so that every file checks the same objects a user gets."""

from __future__ import annotations

import jaxwbc

ROBOT = jaxwbc.Robot.mir100_ur10e()
ROBOT_UNLOADED = ROBOT.without_load()  # the paper's massless plank
PARAMS = jaxwbc.Params.default()
DT = 0.002  # s: the scenarios' control period, `jaxwbc run` at 500 Hz
