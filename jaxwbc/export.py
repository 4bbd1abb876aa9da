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

Calling convention (the same for both variants): one dict of named arrays in, one out.

    inputs  = {"reset": () bool, "dt": () float, "obs.<field>": ..., "state.<field>": ...,
               ["params.<field>": ... for the tunable variant]}
    outputs = {"command.wheel_speeds": (2,), "command.joint_speeds": (6,),
               "state.<field>": ..., "info.<field>": ...}

Feed the outputs' "state.*" entries back as the next inputs' "state.*". With
reset = True the function ignores the state given (zeros of the schema's shapes will
do) and starts from `jaxwbc.init` on that observation: the first call of a loop.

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


def _schema(named: Mapping[str, jax.Array], docs: Mapping[str, tuple[str, str]]) -> list[dict]:
    entries = []
    for name, value in named.items():
        field = name.split(".", 1)[1].split(".")[0]
        unit, frame = docs.get(field, ("", ""))
        entries.append(
            {
                "name": name,
                "shape": list(value.shape),
                "dtype": str(value.dtype),
                "unit": unit,
                "frame": frame,
            }
        )
    return entries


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


def _example_inputs(params, robot, max_obstacles, dtype, variant):
    obs = ctl.Observation.create(
        np.zeros(6), np.zeros(3), np.asarray(robot.q_home), max_obstacles=max_obstacles, dtype=dtype
    )
    state = ctl.init(params, robot, obs)
    inputs = {"reset": jnp.asarray(True), "dt": jnp.asarray(0.002, dtype)}
    inputs |= flatten("obs", obs) | flatten("state", state)
    if variant == "tunable":
        inputs |= flatten("params", params)
    return inputs, obs, state


def build_function(params: ctl.Params, robot: Robot, variant: str, obs_template, state_template):
    """The dict-in, dict-out step that gets exported (see the module docstring)."""

    def exported_step(inputs):
        p = unflatten("params", params, inputs) if variant == "tunable" else params
        obs = unflatten("obs", obs_template, inputs)
        given = unflatten("state", state_template, inputs)
        fresh = ctl.init(p, robot, obs)
        state = jax.tree.map(lambda a, b: jnp.where(inputs["reset"], a, b), fresh, given)
        command, new_state, info = ctl.step(p, robot, state, obs, inputs["dt"])
        return flatten("command", command) | flatten("state", new_state) | flatten("info", info)

    return exported_step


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
    inputs, obs, state = _example_inputs(params, robot, max_obstacles, dtype, variant)
    function = build_function(params, robot, variant, obs, state)
    inputs = jax.tree.map(jnp.asarray, inputs)
    specs = jax.tree.map(lambda x: jax.ShapeDtypeStruct(x.shape, x.dtype), inputs)
    exported = jax.export.export(jax.jit(function), platforms=list(platforms))(specs)
    outputs = jax.eval_shape(function, specs)
    payload = bytes(exported.serialize())
    header = {
        "format": "jaxwbc-controller",
        "format_version": FORMAT_VERSION,
        "jaxwbc_version": __version__,
        "jax_version": jax.__version__,
        "jaxlib_version": jax.lib.__version__ if hasattr(jax.lib, "__version__") else "",
        "platforms": list(platforms),
        "dtype": str(dtype),
        "variant": variant,
        "max_obstacles": max_obstacles,
        "inputs": [
            _entry(
                "reset", "bool", "", "true on the first call: start from init(params, robot, obs)"
            ),
            _entry("dt", str(dtype), "s", "control period"),
            *_schema(flatten("obs", obs), _OBSERVATION_DOC),
            *_schema(flatten("state", state), _STATE_DOC),
            *(_schema(flatten("params", params), {}) if variant == "tunable" else []),
        ],
        "outputs": _schema(
            {name: outputs[name] for name in outputs},
            {**_COMMAND_DOC, **_INFO_DOC, **_STATE_DOC},
        ),
        "params": params_to_json(params),
        "robot": {
            f.name: np.asarray(getattr(robot, f.name)).tolist() for f in dataclasses.fields(robot)
        },
        "payload_bytes": len(payload),
    }
    header["checksum"] = _checksum(header, payload)
    header_bytes = json.dumps(header, sort_keys=True, separators=(",", ":")).encode()
    return MAGIC + struct.pack("<Q", len(header_bytes)) + header_bytes + payload


def _entry(name: str, dtype: str, unit: str, frame: str) -> dict:
    return {"name": name, "shape": [], "dtype": dtype, "unit": unit, "frame": frame}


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
    """A deserialised artifact: call it with the input dict, get the output dict."""

    def __init__(self, header: dict, exported):
        self.header = header
        self._exported = exported
        self._call = jax.jit(exported.call)
        self.input_schema = {entry["name"]: entry for entry in header["inputs"]}
        self.output_schema = {entry["name"]: entry for entry in header["outputs"]}

    def zero_state(self) -> dict[str, np.ndarray]:
        """State inputs of the right shapes and dtypes (use with reset = True)."""
        return {
            name: np.zeros(entry["shape"], entry["dtype"])
            for name, entry in self.input_schema.items()
            if name.startswith("state.")
        }

    def __call__(self, inputs: Mapping[str, jax.Array]) -> dict[str, jax.Array]:
        missing = sorted(set(self.input_schema) - set(inputs))
        if missing:
            raise ConfigError("inputs", missing, "every input of the artifact's schema")
        return self._call({name: inputs[name] for name in self.input_schema})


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
        f"step for {header['platforms']}, {len(header['inputs'])} inputs, "
        f"{len(header['outputs'])} outputs, jax {header['jax_version']}"
    )
    return 0
