"""Loading an artifact: the checks, the deserialisation, and a callable controller."""

from __future__ import annotations

import dataclasses
import datetime
import functools
import re
import warnings
from pathlib import Path

import jax
import jax.numpy as jnp
import numpy as np

from jaxwbc import files
from jaxwbc.control import controller as ctl
from jaxwbc.control.robot import Robot
from jaxwbc.errors import ArtifactError, ConfigError
from jaxwbc.export.artifact import read_header
from jaxwbc.export.packing import flatten, pack, slots, unpack


class LoadedController:
    """A deserialised artifact: `state, output = loaded(input, state[, params])`."""

    def __init__(self, header: dict, exported, geometry: Robot):
        self.header = header
        self.geometry = geometry  # the robot it was exported for
        self.dtype = np.dtype(header["dtype"])
        self.layouts = header["vectors"]
        self._exported = exported
        self._call = jax.jit(exported.call)
        # where each field lies, once: a 500 Hz loop packs and unpacks every step
        self._slots = {name: slots(layout) for name, layout in self.layouts.items()}
        fields = {name.removeprefix("obs."): where for name, where, *_ in self._slots["input"]}
        self._reset_at, self._dt_at = fields.pop("reset").start, fields.pop("dt").start
        self._observed_fields = list(fields.items())

    def zero_state(self) -> np.ndarray:
        """A state vector of the right size (use with reset = True on the first call)."""
        return np.zeros(self.layouts["state"]["size"], self.dtype)

    def pack_input(self, obs: ctl.Observation, dt: float, reset: bool,
                   out: np.ndarray | None = None) -> np.ndarray:  # fmt: skip
        """The input vector for one call, from an `Observation`; written into `out` (a
        vector of the input's size and dtype) where given: a loop that calls every
        period reuses one."""
        vector = np.zeros(self.layouts["input"]["size"], self.dtype) if out is None else out
        vector[self._reset_at] = reset
        vector[self._dt_at] = dt
        for field, where in self._observed_fields:
            value = getattr(obs, field)
            vector[where] = value.reshape(-1) if type(value) is np.ndarray else np.ravel(value)
        return vector

    def params_vector(self, params: ctl.Params | None = None) -> np.ndarray:
        """The params vector of a tunable artifact: `params`, or the ones exported."""
        if "params" not in self.layouts:
            raise ConfigError("params", "given", "only a tunable artifact takes Params")
        if params is None:
            values = self.header["params"]
            named = {
                f["name"]: functools.reduce(dict.__getitem__, f["name"].split(".")[1:], values)
                for f in self.layouts["params"]["fields"]
            }
        else:
            named = flatten("params", params)
        return np.asarray(pack(named, self.dtype))

    def unpack_output(self, output) -> dict[str, np.ndarray]:
        """{"command.wheel_speeds": ..., "info.fault": ...} from an output vector: its
        float fields are read-only views of the vector, not copies."""
        return unpack(np.asarray(output), self._slots["output"])

    def unpack_state(self, state) -> dict[str, np.ndarray]:
        """{"state.tank_energy": ...} from a state vector (for logging)."""
        return unpack(np.asarray(state), self._slots["state"])

    def __call__(self, input_vector, state_vector, params_vector=None):
        args = (input_vector, state_vector)
        if "params" in self.layouts:
            if params_vector is None:
                raise ConfigError("params_vector", None, "required by a tunable artifact")
            args += (params_vector,)
        return self._call(*args)


def bind_lapack_kernels() -> None:
    """Make jaxlib bind its LAPACK kernels before a deserialised module runs.

    jaxlib binds them when it first lowers a linear-algebra operation; a deserialised
    module lowers none, so in a fresh process its LAPACK custom calls (Cholesky,
    eigh, triangular solve) would jump to unbound kernels: a segmentation fault,
    measured with jax 0.9.2. Lowering one small Cholesky (not even compiling it) binds
    them all.
    """
    jax.jit(jnp.linalg.cholesky).lower(jnp.eye(2))


class CompatibilityWarning(UserWarning):
    """An artifact from another jax, outside what jax.export guarantees to run."""


# jax.export's stated guarantees ("Compatibility guarantees" in its documentation):
# backward compatibility, an artifact runs on a newer jax for 6 months after its export
# (custom-call targets and calling conventions are kept that long); forward
# compatibility, a newer jax's artifact on an older jax, is not guaranteed (unless
# exported with an older calling convention, which this jax's supported range shows).
BACKWARD_WINDOW_DAYS = 180


def _version(text: str) -> tuple[int, ...]:
    return tuple(int(part) for part in re.findall(r"\d+", text)[:3])


def compatibility(header: dict, calling_convention: int, today: datetime.date | None = None):
    """Why an artifact is outside jax.export's guarantees here (empty: inside them)."""
    problems = []
    low = jax.export.minimum_supported_calling_convention_version
    high = jax.export.maximum_supported_calling_convention_version
    if not low <= calling_convention <= high:
        problems.append(
            f"its calling convention version {calling_convention} is outside this jax's "
            f"supported {low}..{high}"
        )
    exporter, here = header["jax_version"], jax.__version__
    if _version(exporter) > _version(here):
        problems.append(
            f"it was exported by jax {exporter}, newer than this jax {here} (forward "
            "compatibility is not guaranteed)"
        )
    elif exporter != here:
        exported_on = header.get("exported_on")
        today = today or datetime.datetime.now(datetime.UTC).date()
        if exported_on is None:
            problems.append(f"it was exported by jax {exporter} on an unrecorded date")
        elif (today - datetime.date.fromisoformat(exported_on)).days > BACKWARD_WINDOW_DAYS:
            problems.append(
                f"it was exported by jax {exporter} on {exported_on}, more than "
                f"{BACKWARD_WINDOW_DAYS} days ago (jax.export's backward-compatibility window)"
            )
    return problems


def load(path: str | Path, *, check_versions: bool = True) -> LoadedController:
    """Read, check and deserialise an artifact written by `export` / `jaxwbc export`.

    Checks, in order: magic, lengths (truncation), header JSON, format version,
    checksum, the platform and the float64 setting of this process, then the
    deserialisation. An artifact from another jax is accepted where jax.export
    guarantees it (`compatibility`: an older jax's within its 6-month window, a calling
    convention this jax supports); outside that it still loads, with a
    `CompatibilityWarning` saying why (`check_versions=False`: no warning).

    Raises:
        ArtifactError: naming the check that failed and what was expected.
    """
    header, payload = read_header(files.read_bytes(path, "artifact"))
    platform = jax.default_backend()
    if platform not in header["platforms"]:
        raise ArtifactError(
            f"platform mismatch: artifact for {header['platforms']}, this process runs {platform}"
        )
    if header["dtype"] == "float64" and not jax.config.jax_enable_x64:
        raise ArtifactError(
            "dtype mismatch: a float64 artifact needs jax_enable_x64 = True in this process"
        )
    bind_lapack_kernels()
    try:
        exported = jax.export.deserialize(bytearray(payload))
    except Exception as error:  # the payload passed the checksum: a jax incompatibility
        raise ArtifactError(
            f"cannot deserialise the payload with jax {jax.__version__}: {error}"
        ) from error
    if check_versions:
        for problem in compatibility(header, exported.calling_convention_version):
            warnings.warn(f"{path}: {problem}; it may fail or differ", CompatibilityWarning,
                          stacklevel=2)  # fmt: skip
    return LoadedController(header, exported, _geometry(header, path))


def _geometry(header: dict, path) -> Robot:
    """The robot the artifact was exported for, from its header: a run's speed box and
    speed guard must use the geometry the step's kinematics were compiled with."""
    fields = {field.name for field in dataclasses.fields(Robot)}
    robot = header.get("robot", {})
    if set(robot) != fields:
        raise ArtifactError(
            f"{path}: the header's robot geometry lacks {sorted(fields - set(robot))} and has "
            f"unknown {sorted(set(robot) - fields)}: re-export it with this jaxwbc"
        )
    return Robot(**{name: np.asarray(value) for name, value in robot.items()}).validate()
