"""Loading an artifact: the checks, the deserialisation, and a callable controller."""

from __future__ import annotations

import functools
from pathlib import Path

import jax
import jax.numpy as jnp
import numpy as np

from jaxwbc import files
from jaxwbc.control import controller as ctl
from jaxwbc.errors import ArtifactError, ConfigError
from jaxwbc.export.artifact import read_header
from jaxwbc.export.packing import flatten, pack, unpack


class LoadedController:
    """A deserialised artifact: `state, output = loaded(input, state[, params])`."""

    def __init__(self, header: dict, exported):
        self.header = header
        self.dtype = np.dtype(header["dtype"])
        self.layouts = header["vectors"]
        self._exported = exported
        self._call = jax.jit(exported.call)

    def zero_state(self) -> np.ndarray:
        """A state vector of the right size (use with reset = True on the first call)."""
        return np.zeros(self.layouts["state"]["size"], self.dtype)

    def pack_input(self, obs: ctl.Observation, dt: float, reset: bool) -> np.ndarray:
        """The input vector for one call, from an `Observation`."""
        named = {"reset": reset, "dt": dt} | {f"obs.{k}": v for k, v in obs._asdict().items()}
        vector = np.zeros(self.layouts["input"]["size"], self.dtype)
        for field in self.layouts["input"]["fields"]:
            size = int(np.prod(field["shape"]))
            vector[field["offset"] : field["offset"] + size] = np.ravel(named[field["name"]])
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
        """{"command.wheel_speeds": ..., "info.fault": ...} from an output vector."""
        return unpack(np.asarray(output), self.layouts["output"])

    def unpack_state(self, state) -> dict[str, np.ndarray]:
        """{"state.tank_energy": ...} from a state vector (for logging)."""
        return unpack(np.asarray(state), self.layouts["state"])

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


def load(path: str | Path, *, check_versions: bool = True) -> LoadedController:
    """Read, check and deserialise an artifact written by `export` / `jaxwbc export`.

    Checks, in order: magic, lengths (truncation), header JSON, format version,
    checksum, the jax version (the serialisation is only guaranteed within the
    compatibility window of jax.export; a different jax raises unless
    check_versions=False), the platform and the float64 setting of this process.

    Raises:
        ArtifactError: naming the check that failed and what was expected.
    """
    header, payload = read_header(files.read_bytes(path, "artifact"))
    if check_versions and header["jax_version"] != jax.__version__:
        raise ArtifactError(
            f"version mismatch: artifact exported with jax {header['jax_version']}, "
            f"this process runs jax {jax.__version__} (pass check_versions=False to try)"
        )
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
    return LoadedController(header, exported)
