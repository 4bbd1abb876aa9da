"""The controller one step at a time: a stateful `Controller` for a user's own loop, and
`in_line`, the form in which it and the exported artifact compile.

A 500 Hz loop pays for every call more than for its arithmetic: each pytree leaf passed
in or out is a buffer to hand over, and each of the step's ~300 kernels a dispatch from
XLA's runtime (measured: the step with its 22 pytree arguments took 848 us, packed into
vectors 435 us). So both run the same packed form: the gains and the robot closed over
as constants, one input vector, one state vector, one output vector, the step inside a
while loop that XLA:CPU runs in-line as one kernel when the process has
`runtime.IN_LINE_FLAGS`.
"""

from __future__ import annotations

import jax
import jax.numpy as jnp
import numpy as np
from jax import lax

from jaxwbc.control import qp
from jaxwbc.control.controller import Command, Info, Observation, Params, State, init, step
from jaxwbc.control.kinematics import far_end_offset
from jaxwbc.control.pytree import kind_of
from jaxwbc.control.robot import Robot
from jaxwbc.errors import ConfigError

_INIT = jax.jit(init)


def in_line(function, sizes, dtype):
    """`function` (vectors in, vectors of `sizes` out) as the body of a while loop.

    XLA:CPU runs a while loop whose state is small enough in-line, as one kernel of
    generated code, instead of dispatching each of the step's kernels (and ~37 more per
    QP iteration) from its runtime (`runtime.IN_LINE_FLAGS`). XLA removes a loop it can
    prove runs once and hoists out of a loop what does not depend on it, so the trip
    count is computed from the input (1; 2 when its first entry is NaN) and the inputs
    ride in the loop's state behind a select XLA cannot resolve. Neither changes the
    result: the inputs reach the body unchanged on every trip, so the output is the
    function's exactly; the loop only changes how the step is scheduled. The step's QP
    runs the JAX backend (`qp.using_backend`): a custom call would split the kernel.
    """

    def wrapped(*args):
        trips = 1 + jnp.isnan(args[0][0]).astype(jnp.int32)

        def body(carry):
            count, inputs, _ = carry
            kept = tuple(jnp.where(count >= trips, 0.0, x) for x in inputs)
            return count + 1, kept, function(*inputs)

        zeros = tuple(jnp.zeros((size,), dtype) for size in sizes)
        state = (jnp.int32(0), tuple(args), zeros)
        with qp.using_backend("jax"):
            return lax.while_loop(lambda carry: carry[0] < trips, body, state)[2]

    return wrapped


def command_point_speeds(robot: Robot, new_state: State) -> jax.Array:
    """(2,) m/s: the step's command's tool-point and far-end speeds, what a speed guard
    bounds, computed in the step's own call (the artifact's and `Controller`'s) from
    the twist it commands (`State.twist`: J qdot at the observation's pose) and the
    tool's rotation there: v_end = v_tool + w x (R p_end). The step's own kinematics,
    not a second `kinematics.whole_body` (that cost ~6 us of the step's kernel)."""
    twist = new_state.twist
    offset = far_end_offset(robot, new_state.tool_rotation)
    v_end = twist[:3] + jnp.cross(twist[3:], offset)
    return jnp.stack([jnp.linalg.norm(twist[:3]), jnp.linalg.norm(v_end)])


def reading_checks(obs: Observation) -> jax.Array:
    """(3,): 1 where every sensor value of `obs` is finite (else 0), the force's and the
    torque's norm at the tool (N, N m): the watchdog's numeric rules (`non-finite`,
    `wrench-limit`, the grip filter) read them from the step's own call instead of
    computing them again on the loop's thread."""
    sensed = (obs.wrench, obs.base_pose, obs.q_arm, obs.obstacles, obs.obstacle_velocities)
    finite = jnp.all(jnp.stack([jnp.all(jnp.isfinite(x)) for x in sensed]))
    wrench = jnp.asarray(obs.wrench)
    return jnp.stack([finite.astype(wrench.dtype), jnp.linalg.norm(wrench[:3]),
                      jnp.linalg.norm(wrench[3:])])  # fmt: skip


class _Packing:
    """Where each leaf of a pytree lies in one flat vector of `dtype` (ints and bools
    travel as floats: exact for the controller's flags and counters)."""

    def __init__(self, tree, dtype):
        leaves, self.treedef = jax.tree.flatten(tree)
        self.shapes = [np.shape(leaf) for leaf in leaves]
        self.dtypes = [np.asarray(leaf).dtype for leaf in leaves]
        self.sizes = [int(np.prod(shape)) for shape in self.shapes]
        self.offsets = np.concatenate([[0], np.cumsum(self.sizes)]).astype(int)
        self.size = int(self.offsets[-1])
        self.dtype = dtype
        self._spans = [
            (int(a), int(b)) for a, b in zip(self.offsets[:-1], self.offsets[1:], strict=True)
        ]

    def pack(self, tree) -> np.ndarray:
        # each leaf written into its span of one fresh vector: the per-leaf conversions
        # and the concatenate were a fifth of `Controller.step` under cProfile
        out = np.empty(self.size, self.dtype)
        for leaf, (a, b) in zip(jax.tree.leaves(tree), self._spans, strict=True):
            out[a:b] = np.ravel(leaf)
        return out

    def pack_traced(self, tree) -> jax.Array:
        leaves = jax.tree.leaves(tree)
        return jnp.concatenate([jnp.ravel(leaf).astype(self.dtype) for leaf in leaves])

    def unpack(self, vector):
        """The pytree of a vector: numpy leaves of a numpy vector, traced of a traced one."""
        spans = zip(self.offsets[:-1], self.offsets[1:], self.shapes, self.dtypes, strict=True)
        leaves = [vector[a:b].reshape(shape).astype(dtype) for a, b, shape, dtype in spans]
        return jax.tree.unflatten(self.treedef, leaves)


class Controller:
    """Keeps the controller state between calls and runs the packed, in-line step.

    The gains, the robot and `dt` are constants of its compiled step (one compile per
    Controller and observation shape). `state` and `info` are the pytrees of the last
    step, rebuilt from their vectors when read.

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
            raise ConfigError("dt", dt, "must be > 0 (seconds)")
        self.params = params.validate()
        self.robot = robot.validate()
        self.dt = float(dt)
        self._state_vector = None
        self._output = None
        self._compiled = None  # (observation packing, state packing, output packing, step)

    @property
    def state(self) -> State | None:
        if self._state_vector is None:
            return None
        return self._compiled[1].unpack(np.asarray(self._state_vector))

    @property
    def info(self) -> Info | None:
        if self._output is None:
            return None
        return self._compiled[2].unpack(self._output)[1]

    @property
    def point_speeds(self) -> np.ndarray | None:
        """(2,) m/s: the last command's tool-point and far-end speeds at its observation's
        pose (`command_point_speeds`, computed in the step's own call): what a speed
        guard bounds."""
        if self._output is None:
            return None
        return self._compiled[2].unpack(self._output)[2]

    @property
    def output(self) -> np.ndarray | None:
        """The last step's output vector: its command, info, point speeds and checks
        (`info_fields` says where), a view that the next step replaces."""
        return self._output

    @property
    def info_fields(self) -> tuple[list, dict] | None:
        """(slots, {name: slot}) of the info, the point speeds and the reading's checks
        (`reading_checks`) in `output` (the fields of `export.packing.slots`, the same
        objects on every call)."""
        return None if self._compiled is None else self._compiled[4]

    def init(self, obs: Observation) -> None:
        """Reset the state (admittance at rest, default M and D, initial tank energy)."""
        state = _INIT(self.params, self.robot, obs)
        if self._compiled is None or self._compiled[0].shapes != _Packing(obs, float).shapes:
            self._compiled = self._compile(obs, state)
        self._state_vector = self._compiled[1].pack(state)
        self._output = None

    def step(self, obs: Observation) -> Command:
        """One control step; the diagnostics of the last step are in `self.info`."""
        if self._state_vector is None:
            self.init(obs)
        observations, _, outputs, compiled, _ = self._compiled
        self._state_vector, output = compiled(observations.pack(obs), self._state_vector)
        self._output = np.asarray(output)
        wheels, joints = outputs.sizes[:2]
        return Command(self._output[:wheels], self._output[wheels : wheels + joints])

    def _compile(self, obs: Observation, state: State):
        params, robot, dt = self.params, self.robot, self.dt
        dtype = np.asarray(state.velocity).dtype
        observations, states = _Packing(obs, dtype), _Packing(state, dtype)
        command, _, info = jax.eval_shape(lambda: step(params, robot, state, obs, dt))
        outputs = _Packing((Command(*(np.zeros(c.shape, c.dtype) for c in command)),
                            Info(*(np.zeros(i.shape, i.dtype) for i in info)),
                            np.zeros(2, dtype), np.zeros(3, dtype)), dtype)  # fmt: skip

        def packed(obs_vector, state_vector):
            now = observations.unpack(obs_vector)
            command, new_state, info = step(params, robot, states.unpack(state_vector), now, dt)
            speeds = command_point_speeds(robot, new_state)
            checks = reading_checks(now)
            return states.pack_traced(new_state), outputs.pack_traced((command, info, speeds,
                                                                       checks))  # fmt: skip

        compiled = jax.jit(in_line(packed, (states.size, outputs.size), dtype))
        names = [*Command._fields, *Info._fields, "point_speeds", "reading_checks"]
        spans = zip(names, outputs.offsets[:-1], outputs.offsets[1:], outputs.shapes,
                    outputs.dtypes, strict=True)  # fmt: skip
        fields = [(name, slice(int(a), int(b)), tuple(shape), kind_of(dtype), dtype.str)
                  for name, a, b, shape, dtype in spans if name not in Command._fields]  # fmt: skip
        return observations, states, outputs, compiled, (fields, {f[0]: f for f in fields})
