"""The artifact format: the single-step controller as one file that runs with jax alone.

This module writes it (`export`, `save`) and checks its framing (`read_header`);
`jaxwbc.export.loader` deserialises it, `jaxwbc.export.command` is `jaxwbc export`.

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
- `params` (tunable variant only): every `Params` leaf, raveled ("params.admittance.alpha_a",
  ...; the header's "params" holds their values as a parameter file does, a table per
  group: see `jaxwbc.params_file`);
- `output`: the command (wheel speeds, joint speeds), every `Info` field, and
  `guard.point_speeds`, the command's tool-point and far-end speeds (m/s) at the
  observation's pose, which `jaxwbc run`'s speed guard bounds, and
  `guard.reading_checks` (whether every sensor value is finite, the force's and the
  torque's norms), which its watchdog's numeric rules read.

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
import datetime
import hashlib
import json
import struct
from collections.abc import Mapping
from pathlib import Path

import jax
import jax.numpy as jnp
import numpy as np

from jaxwbc import __version__, files, params_file
from jaxwbc.control import controller as ctl
from jaxwbc.control.live import command_point_speeds, in_line, reading_checks
from jaxwbc.control.robot import N_JOINTS, N_WHEELS, Robot
from jaxwbc.errors import ArtifactError, ConfigError
from jaxwbc.export.packing import flatten, layout, pack, unflatten, unpack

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
    "point_speeds": ("m/s", "tool point, plank far end: the command at the observation's pose"),
    "reading_checks": ("1, N, N m", "every sensor value finite (1/0), |force|, |torque|"),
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
    "power": ("W", "the port's measured power over the last period"),
    "energy_scale": ("", "the tank's scaling of the admittance velocity, in [0, 1]"),
    "speed_scale": ("", "the speed box's scaling of the admittance velocity, in (0, 1]"),
    "oscillation_index": ("N", "RMS of the sensed force above 5 Hz, 0.5 s window"),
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
    "wrench": ("N (0:3), N m (3:6)", "the last reading, world, torque about the tool point"),
    "tool_position": ("m", "world: the tool point at the last reading"),
    "tool_rotation": ("", "R_world_tool at the last reading, row-major"),
    "force_lowpass": ("N", "world: the oscillation observer's low-passed force"),
    "oscillation_power": ("N^2", "the observer's windowed power above its cut-off"),
}


_HEAD_DOC = {
    "reset": ("", "1 on the first call: start from init(params, robot, obs)"),
    "dt": ("s", "control period"),
}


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
        output["guard.point_speeds"] = command_point_speeds(robot, new_state)
        output["guard.reading_checks"] = reading_checks(obs)
        return pack(flatten("state", new_state), dtype), pack(output, dtype)

    zero = ctl.Command(jnp.zeros(N_WHEELS, dtype), jnp.zeros(N_JOINTS, dtype))
    output_named = jax.eval_shape(
        lambda: (
            flatten("command", zero)
            | flatten("info", ctl.step(params, robot, state_template, obs_template, 0.002)[2])
            | {
                "guard.point_speeds": command_point_speeds(robot, state_template),
                "guard.reading_checks": reading_checks(obs_template),
            }
        )
    )
    layouts["output"] = layout(output_named, {**_COMMAND_DOC, **_INFO_DOC})
    if variant == "baked":
        del layouts["params"]
    sizes = (layouts["state"]["size"], layouts["output"]["size"])
    return in_line(packed_step, sizes, dtype), layouts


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
        # what jax.export's compatibility guarantees are stated in (export.loader)
        "calling_convention_version": exported.calling_convention_version,
        "exported_on": datetime.datetime.now(datetime.UTC).date().isoformat(),
        "platforms": list(platforms),
        "dtype": str(dtype),
        "variant": variant,
        "max_obstacles": max_obstacles,
        "signature": "state, output = step(input, state)"
        if variant == "baked"
        else "state, output = step(input, state, params)",
        "vectors": layouts,
        "params": params_file.to_json(params),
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
    return files.atomic_write(path, artifact)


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


def export_to_file(path, params, robot=None, **options) -> Path:
    """`export` and `save` in one call."""
    return save(path, export(params, robot, **options))
