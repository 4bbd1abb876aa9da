"""Export the single-step controller as one file that runs with jax alone.

Artifact layout (little-endian):

    MAGIC (8 bytes: b"JAXWBC\\x00\\x01")
    header length H (uint64)
    header: H bytes of UTF-8 JSON
    payload: the bytes of `jax.export.Exported.serialize()`

The header holds the format version, the jaxwbc / jax / jaxlib versions, the platforms,
the dtype, the variant, the input and output schema (name, shape, dtype, unit, frame of
every array), the parameters baked in (or the defaults of a tunable artifact), the
robot geometry, and `checksum`: the SHA-256 of the header JSON without that key
(canonical form: sorted keys, no spaces) followed by the payload. No pickle anywhere.

Calling convention (the same for both variants): a few packed vectors in and out, so
that a 500 Hz loop moves three arrays per step, not dozens.

    state, output = step(input, state[, params])

- `input` (header "vectors.input"): reset, dt, then every `Observation` field, raveled,
  at the offsets the header gives (booleans and integers as 0/1 and exact integers);
- `state`: the controller state, opaque to the caller: feed each call's output state
  to the next call (it can stay on the device);
- `params` (tunable variant only): every `Params` leaf, raveled;
- `output`: the command (wheel speeds, joint speeds) and every `Info` field.

Every vector has the artifact's dtype; the header's entries (name, offset, shape,
kind, unit, frame) say where each named array lies. With reset = 1 the function ignores
the state given (zeros of the right size will do) and starts from `jaxwbc.init` on that
observation: the first call of a loop.

Variants: `baked` compiles the gains in as constants; `tunable` takes every `Params`
leaf as an input, so the robot can retune without re-exporting (the static task
switches `enable_*` are baked in both).
"""

from __future__ import annotations

import dataclasses
import hashlib
import json
import struct
from collections.abc import Mapping
from pathlib import Path

import jax
import jax.numpy as jnp
import numpy as np

from jaxwbc import __version__
from jaxwbc.control import controller as ctl
from jaxwbc.control.robot import Robot
from jaxwbc.errors import ConfigError

MAGIC = b"JAXWBC\x00\x01"
FORMAT_VERSION = 1
VARIANTS = ("baked", "tunable")

# Unit and frame of every named array; fields not listed are dimensionless / frame-free.
_OBSERVATION_DOC = {
    "wrench": ("N (0:3), N m (3:6)", "world, torque about the tool point"),
    "base_pose": ("m, m, rad", "world: x, y, heading of the wheel-axis mid-point"),
    "q_arm": ("rad", "UR10e joint space"),
    "obstacles": ("m", "world"),
    "obstacle_velocities": ("m/s", "world"),
    "obstacle_mask": ("", "true where the slot holds an obstacle"),
    "time": ("s", ""),
}
_COMMAND_DOC = {
    "wheel_speeds": ("rad/s", "left, right drive wheel"),
    "joint_speeds": ("rad/s", "UR10e joint space"),
}
_INFO_DOC = {
    "h_safety": ("m^2", "plank-obstacle barrier per obstacle slot"),
    "distance": ("m", "plank capsule to obstacle"),
    "h_inner_cylinder": ("m^2", "arm base frame"),
    "h_outer_cylinder": ("m^2", "arm base frame"),
    "h_joint_limits": ("rad", "margin to the nearer joint limit"),
    "slack": ("", "CBF slacks: safety, cylinders, joints"),
    "tank_energy": ("J", ""),
    "tank_clipped": ("J", "energy cut off at T_max this step"),
    "power": ("W", "F_e . J_m qdot"),
    "intention": ("", "+1 accelerating, -1 decelerating, per task axis"),
    "mass": ("kg, kg m^2", "per task axis"),
    "damping": ("N s/m, N m s/rad", "per task axis"),
    "admittance_velocity": ("m/s, rad/s", "world"),
    "qdot_admittance": ("rad/s", "wheels then joints"),
    "qp_status": ("", "0 solved, 1 max-iterations, 2 infeasible, 3 non-finite input"),
    "qp_iterations": ("", ""),
    "fault": ("", "bit flags: 1 non-finite observation, 2 QP not solved"),
}
_STATE_DOC = {
    "velocity": ("m/s, rad/s", "admittance velocity, world"),
    "acceleration": ("m/s^2, rad/s^2", "admittance acceleration, world"),
    "mass": ("kg, kg m^2", ""),
    "damping": ("N s/m, N m s/rad", ""),
    "tank_energy": ("J", ""),
    "qdot": ("rad/s", "last command"),
    "time": ("s", ""),
}


_HEAD_DOC = {
    "reset": ("", "1 on the first call: start from init(params, robot, obs)"),
    "dt": ("s", "control period"),
}


class ArtifactError(ValueError):
    """An artifact failed one of the checks of `load`; the message says which."""


# --- flat named views of the controller's pytrees ----------------------------------


def _path_name(path) -> str:
    return ".".join(str(getattr(key, "name", getattr(key, "key", key))) for key in path)


def flatten(prefix: str, tree) -> dict[str, jax.Array]:
    """{"prefix.field[.sub]": leaf} for a NamedTuple / dataclass pytree."""
    leaves = jax.tree_util.tree_flatten_with_path(tree)[0]
    return {f"{prefix}.{_path_name(path)}": leaf for path, leaf in leaves}


def unflatten(prefix: str, template, named: Mapping[str, jax.Array]):
    """Inverse of `flatten`, with the structure (and static fields) of `template`."""
    paths, treedef = jax.tree_util.tree_flatten_with_path(template)
    return jax.tree_util.tree_unflatten(
        treedef, [named[f"{prefix}.{_path_name(path)}"] for path, _ in paths]
    )


def layout(named: Mapping[str, jax.Array], docs: Mapping[str, tuple[str, str]]) -> dict:
    """Header entry of one packed vector: its size and where each named array lies.

    Names are laid out in sorted order, the order in which jax flattens a dict, so a
    layout computed from `jax.eval_shape` agrees with the one `pack` writes.
    """
    fields, offset = [], 0
    for name, value in sorted(named.items()):
        field = name.split(".", 1)[-1].split(".")[0]
        unit, frame = docs.get(field, ("", ""))
        dtype = jnp.dtype(value.dtype)
        kind = (
            "bool"
            if dtype == jnp.bool_
            else "int"
            if jnp.issubdtype(dtype, jnp.integer)
            else "float"
        )
        size = int(np.prod(value.shape))
        fields.append(
            {"name": name, "offset": offset, "shape": list(value.shape), "kind": kind,
             "dtype": str(dtype), "unit": unit, "frame": frame}
        )  # fmt: skip
        offset += size
    return {"size": offset, "fields": fields}


def pack(named: Mapping[str, jax.Array], dtype) -> jax.Array:
    """Ravel and concatenate named arrays, in sorted name order, into one vector."""
    return jnp.concatenate(
        [jnp.ravel(jnp.asarray(named[name])).astype(dtype) for name in sorted(named)]
    )


def unpack(vector, vector_layout: Mapping) -> dict:
    """Inverse of `pack`: the named arrays, back in their own shapes and dtypes."""
    named = {}
    for field in vector_layout["fields"]:
        size = int(np.prod(field["shape"]))
        chunk = vector[field["offset"] : field["offset"] + size].reshape(field["shape"])
        if field["kind"] != "float":  # integers and booleans travel as exact floats
            chunk = chunk.round()
        named[field["name"]] = chunk.astype(field["dtype"])
    return named


# --- export --------------------------------------------------------------------------


def params_to_json(params: ctl.Params) -> dict:
    """Every field of `params` as JSON values (lists for arrays)."""
    return {
        f.name: (
            getattr(params, f.name)
            if f.metadata.get("static")
            else np.asarray(getattr(params, f.name)).tolist()
        )
        for f in dataclasses.fields(params)
    }


def load_params(path: str | Path, dtype=None) -> ctl.Params:
    """`Params.default(**overrides)` with the overrides read from a JSON or TOML file.

    A file may give any subset of the fields; unknown names or bad values raise
    `ConfigError` naming the field. A JSON file written by `params_to_json` round-trips.
    """
    path = Path(path)
    text = path.read_text()
    if path.suffix == ".toml":
        import tomllib

        overrides = tomllib.loads(text)
        overrides = overrides.get("params", overrides)
    else:
        overrides = json.loads(text)
    if not isinstance(overrides, dict):
        raise ConfigError(str(path), type(overrides).__name__, "a table of Params fields")
    return ctl.Params.default(dtype, **overrides)


def _templates(params, robot, max_obstacles, dtype):
    obs = ctl.Observation.create(
        np.zeros(6), np.zeros(3), np.asarray(robot.q_home), max_obstacles=max_obstacles, dtype=dtype
    )
    head = {"reset": jnp.asarray(True), "dt": jnp.asarray(0.002, dtype)}
    return head | flatten("obs", obs), obs, ctl.init(params, robot, obs)


def build_function(params: ctl.Params, robot: Robot, variant: str, max_obstacles: int, dtype):
    """The packed step that gets exported, and the layouts of its four vectors."""
    input_named, obs_template, state_template = _templates(params, robot, max_obstacles, dtype)
    layouts = {
        "input": layout(input_named, _OBSERVATION_DOC | _HEAD_DOC),
        "state": layout(flatten("state", state_template), _STATE_DOC),
        "params": layout(flatten("params", params), {}),
    }

    def packed_step(input_vector, state_vector, params_vector=None):
        named = unpack(input_vector, layouts["input"])
        p = params
        if variant == "tunable":
            p = unflatten("params", params, unpack(params_vector, layouts["params"]))
        obs = unflatten("obs", obs_template, named)
        given = unflatten("state", state_template, unpack(state_vector, layouts["state"]))
        fresh = ctl.init(p, robot, obs)
        state = jax.tree.map(lambda a, b: jnp.where(named["reset"], a, b), fresh, given)
        command, new_state, info = ctl.step(p, robot, state, obs, named["dt"])
        output = flatten("command", command) | flatten("info", info)
        return pack(flatten("state", new_state), dtype), pack(output, dtype)

    output_named = jax.eval_shape(
        lambda: (
            flatten("command", ctl.Command(jnp.zeros(2, dtype), jnp.zeros(6, dtype)))
            | flatten("info", ctl.step(params, robot, state_template, obs_template, 0.002)[2])
        )
    )
    layouts["output"] = layout(output_named, {**_COMMAND_DOC, **_INFO_DOC})
    if variant == "baked":
        del layouts["params"]
    return packed_step, layouts


def export(
    params: ctl.Params,
    robot: Robot | None = None,
    *,
    variant: str = "baked",
    dtype=jnp.float64,
    platforms: tuple[str, ...] = ("cpu",),
    max_obstacles: int = 4,
) -> bytes:
    """Serialise `step` for fixed shapes; returns the artifact's bytes."""
    if variant not in VARIANTS:
        raise ConfigError("variant", variant, f"one of {VARIANTS}")
    dtype = jnp.dtype(dtype)
    if dtype not in (jnp.float32, jnp.float64):
        raise ConfigError("dtype", str(dtype), "float32 or float64")
    if dtype == jnp.float64 and not jax.config.jax_enable_x64:
        raise ConfigError("dtype", "float64", "needs jax_enable_x64 (or export float32)")
    if not isinstance(max_obstacles, int) or max_obstacles < 1:
        raise ConfigError("max_obstacles", max_obstacles, "an int >= 1")
    robot = (robot or Robot.mir100_ur10e()).validate()
    params = params.validate()
    cast = lambda x: jnp.asarray(x, dtype)  # noqa: E731
    params, robot = jax.tree.map(cast, params), jax.tree.map(cast, robot)
    function, layouts = build_function(params, robot, variant, max_obstacles, dtype)
    specs = [jax.ShapeDtypeStruct((layouts[name]["size"],), dtype) for name in ("input", "state")]
    if variant == "tunable":
        specs.append(jax.ShapeDtypeStruct((layouts["params"]["size"],), dtype))
    exported = jax.export.export(jax.jit(function), platforms=list(platforms))(*specs)
    payload = bytes(exported.serialize())
    header = {
        "format": "jaxwbc-controller",
        "format_version": FORMAT_VERSION,
        "jaxwbc_version": __version__,
        "jax_version": jax.__version__,
        "jaxlib_version": getattr(jax.lib, "__version__", ""),
        "platforms": list(platforms),
        "dtype": str(dtype),
        "variant": variant,
        "max_obstacles": max_obstacles,
        "signature": "state, output = step(input, state)"
        if variant == "baked"
        else "state, output = step(input, state, params)",
        "vectors": layouts,
        "params": params_to_json(params),
        "robot": {
            f.name: np.asarray(getattr(robot, f.name)).tolist() for f in dataclasses.fields(robot)
        },
        "payload_bytes": len(payload),
    }
    header["checksum"] = _checksum(header, payload)
    header_bytes = json.dumps(header, sort_keys=True, separators=(",", ":")).encode()
    return MAGIC + struct.pack("<Q", len(header_bytes)) + header_bytes + payload


def _checksum(header: Mapping, payload: bytes) -> str:
    body = {k: v for k, v in header.items() if k != "checksum"}
    canonical = json.dumps(body, sort_keys=True, separators=(",", ":")).encode()
    return hashlib.sha256(canonical + payload).hexdigest()


def save(path: str | Path, artifact: bytes) -> Path:
    """Write atomically: a reader never sees a half-written artifact."""
    path = Path(path)
    partial = path.with_name(path.name + ".partial")
    partial.write_bytes(artifact)
    partial.replace(path)
    return path


# --- load ----------------------------------------------------------------------------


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
            named = {f["name"]: values[f["name"][7:]] for f in self.layouts["params"]["fields"]}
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


def read_header(data: bytes) -> tuple[dict, bytes]:
    """Split and check an artifact: magic, lengths, JSON, checksum. No deserialisation."""
    if len(data) < len(MAGIC) + 8:
        raise ArtifactError(f"truncated artifact: {len(data)} bytes, shorter than the preamble")
    if data[: len(MAGIC)] != MAGIC:
        raise ArtifactError(f"not a jaxwbc artifact: magic {data[:8]!r}, expected {MAGIC!r}")
    (length,) = struct.unpack("<Q", data[len(MAGIC) : len(MAGIC) + 8])
    start = len(MAGIC) + 8
    if len(data) < start + length:
        raise ArtifactError(
            f"truncated artifact: header needs {length} bytes, {len(data) - start} present"
        )
    try:
        header = json.loads(data[start : start + length])
    except (UnicodeDecodeError, json.JSONDecodeError) as error:
        raise ArtifactError(f"corrupted artifact: header is not JSON ({error})") from error
    payload = data[start + length :]
    if header.get("format") != "jaxwbc-controller":
        raise ArtifactError(f"not a jaxwbc artifact: format {header.get('format')!r}")
    if header.get("format_version") != FORMAT_VERSION:
        raise ArtifactError(
            f"unsupported artifact format_version {header.get('format_version')!r}, "
            f"this loader reads version {FORMAT_VERSION}"
        )
    if len(payload) != header.get("payload_bytes"):
        raise ArtifactError(
            f"truncated artifact: payload has {len(payload)} bytes, "
            f"header says {header.get('payload_bytes')}"
        )
    if header.get("checksum") != _checksum(header, payload):
        raise ArtifactError("corrupted artifact: checksum mismatch (header or payload changed)")
    return header, payload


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
    header, payload = read_header(Path(path).read_bytes())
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


def export_to_file(path, params, robot=None, **options) -> Path:
    """`export` and `save` in one call."""
    return save(path, export(params, robot, **options))


def command(args) -> int:
    """`jaxwbc export`: the CLI handler (arguments parsed in `jaxwbc.cli`)."""
    jax.config.update("jax_enable_x64", args.dtype == "float64")
    dtype = jnp.dtype(args.dtype)
    params = load_params(args.params, dtype) if args.params else ctl.Params.default(dtype)
    path = export_to_file(
        args.out,
        params,
        Robot.mir100_ur10e(dtype),
        variant="tunable" if args.tunable else "baked",
        dtype=dtype,
        platforms=tuple(args.platform or ["cpu"]),
        max_obstacles=args.max_obstacles,
    )
    header, _ = read_header(path.read_bytes())
    print(
        f"wrote {path} ({path.stat().st_size} bytes): {header['variant']} {header['dtype']} "
        f"step for {header['platforms']}, {header['signature']} with "
        + ", ".join(f"{name} ({v['size']})" for name, v in header["vectors"].items())
        + f", jax {header['jax_version']}"
    )
    return 0
