"""A stateful single-instance controller for a user's own control loop."""

from __future__ import annotations

import jax

from jaxwbc.control.controller import Command, Info, Observation, Params, State, init, step
from jaxwbc.control.robot import Robot

# One compiled step shared by every Controller: a second instance with the same shapes
# reuses it instead of compiling again.
_STEP = jax.jit(step)


class Controller:
    """Keeps the controller state between calls and runs the jitted `step`.

    Examples:
        >>> import jaxwbc
        >>> robot = jaxwbc.Robot.mir100_ur10e()
        >>> controller = jaxwbc.Controller(jaxwbc.Params.default(), robot, dt=0.002)
        >>> obs = jaxwbc.Observation.create([5.0, 0, 0, 0, 0, 0], [0, 0, 0], robot.q_home)
        >>> controller.init(obs)
        >>> command = controller.step(obs)
        >>> int(controller.info.fault)
        0
    """

    def __init__(self, params: Params, robot: Robot, dt: float = 0.002):
        if not dt > 0:
            from jaxwbc.errors import ConfigError

            raise ConfigError("dt", dt, "must be > 0 (seconds)")
        self.params = params.validate()
        self.robot = robot.validate()
        self.dt = float(dt)
        self.state: State | None = None
        self.info: Info | None = None

    def init(self, obs: Observation) -> None:
        """Reset the state (admittance at rest, default M and D, initial tank energy)."""
        self.state = init(self.params, self.robot, obs)
        self.info = None

    def step(self, obs: Observation) -> Command:
        """One control step; the diagnostics of the last step are in `self.info`."""
        if self.state is None:
            self.init(obs)
        command, self.state, self.info = _STEP(self.params, self.robot, self.state, obs, self.dt)
        return command
