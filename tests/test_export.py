"""The exported controller: round trip against the live step, the no-jaxwbc loader,
and the refusal of damaged or mismatched artifacts."""

from __future__ import annotations

import json
import struct
import subprocess
import sys
from pathlib import Path

import jax
import jax.numpy as jnp
import numpy as np
import pytest
from defaults import DT, PARAMS, ROBOT

import jaxwbc
from jaxwbc import export
from jaxwbc.control import kinematics
from jaxwbc.export import artifact, packing

STEPS = 150
EXAMPLE = Path(__file__).resolve().parents[1] / "examples" / "run_exported.py"


def live_step(params, robot, baked: bool):
    """The live jitted step, with the gains closed over (as the baked artifact has them,
    constant-folded by XLA) or passed as arguments (as the tunable artifact takes them).
    The robot is a constant of both artifacts, so it is closed over here too."""
    if baked:
        return jax.jit(lambda state, obs, dt: jaxwbc.step(params, robot, state, obs, dt))
    compiled = jax.jit(lambda p, state, obs, dt: jaxwbc.step(p, robot, state, obs, dt))
    return lambda state, obs, dt: compiled(params, state, obs, dt)


def record_trajectory(params, robot, dtype, baked=True):
    """A closed loop of the live jitted step on a perfect-tracking plant.

    Returns the observations (dict of (T, ...) arrays), the commands and the states.
    """
    step = live_step(params, robot, baked)
    base, q = jnp.zeros(3, dtype), robot.q_home
    obstacles = [[3.9, 0.3, 1.0]]
    observations, commands, states = [], [], []
    state = None
    for k in range(STEPS):
        force = [20.0 * min(1.0, k / 50), 3.0 * np.sin(k / 20), 0.0, 0.0, 0.0, 1.0]
        if k == 90:
            force[0] = np.nan  # one bad reading: the fault path is recorded too
        obs = jaxwbc.Observation.create(
            force, base, q, obstacles=obstacles, time=k * DT, max_obstacles=2, dtype=dtype
        )
        if state is None:
            state = jaxwbc.init(params, robot, obs)
        command, state, _ = step(state, obs, jnp.asarray(DT, dtype))
        base = kinematics.integrate_base(robot, base, command.wheel_speeds, DT)
        q = q + DT * command.joint_speeds
        observations.append(obs)
        commands.append(command)
        states.append(packing.flatten("state", state))
    stack = lambda items: jax.tree.map(lambda *x: np.stack(x), *items)  # noqa: E731
    return stack([o._asdict() for o in observations]), stack(commands), stack(states)


def replay(loaded, observations, params_vector=None):
    """Drive a loaded artifact over a recorded observation log, feeding its own state."""
    state = loaded.zero_state()
    extra = () if params_vector is None else (params_vector,)
    wheels, joints, states = [], [], []
    for k in range(STEPS):
        obs = jaxwbc.Observation(**{name: values[k] for name, values in observations.items()})
        state, output = loaded(loaded.pack_input(obs, DT, k == 0), state, *extra)
        named = loaded.unpack_output(output)
        wheels.append(named["command.wheel_speeds"])
        joints.append(named["command.joint_speeds"])
        states.append(loaded.unpack_state(state))
    return np.stack(wheels), np.stack(joints), jax.tree.map(lambda *x: np.stack(x), *states)


@pytest.fixture(scope="module")
def recorded():
    return record_trajectory(PARAMS, ROBOT, jnp.float64, baked=True)


@pytest.fixture(scope="module")
def recorded_tunable():
    return record_trajectory(PARAMS, ROBOT, jnp.float64, baked=False)


@pytest.fixture(scope="module")
def artifacts(tmp_path_factory):
    folder = tmp_path_factory.mktemp("artifacts")
    baked = export.export_to_file(folder / "baked.jaxwbc", PARAMS, ROBOT, max_obstacles=2)
    tunable = export.export_to_file(
        folder / "tunable.jaxwbc", PARAMS, ROBOT, variant="tunable", max_obstacles=2
    )
    return {"baked": baked, "tunable": tunable}


@pytest.fixture(scope="module")
def baked_replay(recorded, artifacts):
    return replay(export.load(artifacts["baked"]), recorded[0])


def test_baked_artifact_is_bit_identical_to_the_live_step(recorded, artifacts, baked_replay):
    observations, commands, states = recorded
    wheels, joints, replayed = baked_replay
    # Against the very function that was exported, jitted live: bit for bit.
    live = export.load(artifacts["baked"])
    function, _ = export.build_function(PARAMS, ROBOT, "baked", 2, jnp.float64)
    live._call = jax.jit(function)
    live_wheels, live_joints, live_states = replay(live, observations)
    np.testing.assert_array_equal(wheels, live_wheels)
    np.testing.assert_array_equal(joints, live_joints)
    for name, values in live_states.items():
        np.testing.assert_array_equal(replayed[name], values, err_msg=name)
    # Against jax.jit(jaxwbc.step) itself: XLA fuses the packing into a different graph,
    # so the results may differ by a few ulps (measured <= 5e-15 rad/s).
    np.testing.assert_allclose(wheels, commands.wheel_speeds, rtol=0, atol=1e-12)
    np.testing.assert_allclose(joints, commands.joint_speeds, rtol=0, atol=1e-12)
    for name, values in states.items():
        np.testing.assert_allclose(replayed[name], values, rtol=1e-12, atol=1e-12, err_msg=name)
    assert np.abs(joints).max() > 1e-2  # the trajectory does move the arm


def test_tunable_artifact_matches_the_live_step_and_retunes(recorded, recorded_tunable, artifacts):
    observations, commands, _ = recorded_tunable
    loaded = export.load(artifacts["tunable"])
    wheels, joints, _ = replay(loaded, observations, loaded.params_vector())
    # The live step with the gains as arguments is a different XLA graph: ulps apart.
    np.testing.assert_allclose(joints, commands.joint_speeds, rtol=0, atol=1e-12)
    np.testing.assert_allclose(wheels, commands.wheel_speeds, rtol=0, atol=1e-12)
    # Retuned through the inputs: equals the live step with those gains, no re-export.
    retuned = PARAMS.replace(alpha_a=jnp.asarray(2.0), beta=jnp.asarray(0.8))
    live = record_trajectory(retuned, ROBOT, jnp.float64, baked=False)
    _, joints_retuned, _ = replay(loaded, live[0], loaded.params_vector(retuned))
    np.testing.assert_allclose(joints_retuned, live[1].joint_speeds, rtol=0, atol=1e-12)
    assert np.abs(joints_retuned - joints).max() > 0
    # Baked and tunable differ only by XLA's constant folding of the gains: ulps.
    np.testing.assert_allclose(joints, recorded[1].joint_speeds, rtol=0, atol=1e-12)


def test_example_runs_without_jaxwbc_and_reproduces_the_live_commands(
    recorded, artifacts, baked_replay, tmp_path
):
    observations, commands, _ = recorded
    log = tmp_path / "observations.npz"
    np.savez(log, **observations)
    out = tmp_path / "commands.npz"
    result = subprocess.run(
        [sys.executable, str(EXAMPLE), str(artifacts["baked"]), str(log), "--out", str(out),
         "--no-sleep"],
        capture_output=True, text=True, timeout=300, check=False,
    )  # fmt: skip
    assert result.returncode == 0, result.stderr
    assert "jaxwbc imported: False" in result.stdout
    produced = np.load(out)
    # The example runs the step's loop in-line (`runtime.IN_LINE_FLAGS`, as `jaxwbc run`
    # does); this process does not: other generated code, a few ulps apart. Bit for bit
    # under one setting is `jaxwbc replay`'s test of a `jaxwbc run` log (test_replay).
    np.testing.assert_allclose(produced["wheel_speeds"], baked_replay[0], rtol=0, atol=1e-12)
    np.testing.assert_allclose(produced["joint_speeds"], baked_replay[1], rtol=0, atol=1e-12)
    np.testing.assert_allclose(produced["joint_speeds"], commands.joint_speeds, atol=1e-12)
    assert produced["fault"][90] == 1 and np.all(np.delete(produced["fault"], 90) == 0)


# What the loaded step compiles to under the in-line flags: the entry computation
# (parameters, constants and tuples aside), its while loops and its in-line calls. Run
# in a fresh process: XLA_FLAGS are read once, when jax starts.
_COMPILED = """
import json, sys
from jaxwbc import runtime
runtime.configure(in_line=sys.argv[2] == "1")
import jax
jax.config.update("jax_enable_x64", True)
import numpy as np
from jaxwbc import export
loaded = export.load(sys.argv[1])
args = (np.zeros(loaded.layouts["input"]["size"]), loaded.zero_state())
text = loaded._call.lower(*args).compile().as_text()
entry = text[text.index("ENTRY"):].split("\\n}")[0].splitlines()[1:]
plumbing = ("parameter(", "constant(", "tuple(", "get-tuple-element(", "bitcast(", "copy(")
kernels = [line for line in entry if not any(p in line for p in plumbing)]
thunks = [line for line in entry if not any(p in line for p in plumbing[:-1])]  # copies run
whiles = sum(" while(" in k for k in kernels)
in_line = sum(" call(" in k for k in kernels)
custom = text.count("custom-call(")
print(json.dumps({"kernels": len(kernels), "thunks": len(thunks), "whiles": whiles,
                  "in_line_calls": in_line,
                  "custom_calls": custom, "in_line": runtime.in_line_enabled()}))
"""


def test_the_step_compiles_to_one_in_line_loop(artifacts):
    """A jaxlib that drops the in-line option, or a change that puts a custom call or the
    step's kernels back at the top level, fails here rather than slowing down unseen."""
    result = subprocess.run(
        [sys.executable, "-c", _COMPILED, str(artifacts["baked"]), "1"],
        capture_output=True, text=True, timeout=300, check=False,
    )  # fmt: skip
    assert result.returncode == 0, result.stderr
    compiled = json.loads(result.stdout.splitlines()[-1])
    assert compiled["in_line"]
    # XLA:CPU hoists a loop it runs in-line into one call; the rest is a few set-up fusions
    assert compiled["whiles"] == 0 and compiled["in_line_calls"] == 1, compiled
    assert compiled["kernels"] <= 25, compiled
    # XLA:CPU's thunk executor runs at most 8 thunks in the calling thread and hands a
    # longer sequence to its thread pool: a computed constant (jnp.eye, jnp.arange) that
    # XLA hoists out of the loop adds one (measured: 12 of them cost the step 79 -> 47 us)
    assert compiled["thunks"] <= 8, compiled
    assert compiled["custom_calls"] == 0, compiled  # LAPACK calls split the kernel


def test_in_line_flags_keep_the_users_other_backend_options():
    from jaxwbc import runtime

    flags = runtime.xla_flags("--xla_backend_extra_options=a=1", in_line=True).split()
    assert f"--xla_backend_extra_options=a=1,{runtime.IN_LINE_OPTION}" in flags
    assert runtime.xla_flags(" ".join(flags), in_line=True).split() == flags  # idempotent
    assert runtime.IN_LINE_OPTION not in runtime.xla_flags("", in_line=False)


def test_live_controller_class_matches_the_jitted_step(recorded):
    observations, _, _ = recorded
    controller = jaxwbc.Controller(PARAMS, ROBOT, dt=DT)
    step = live_step(PARAMS, ROBOT, baked=True)  # the gains are its constants too
    state = None
    for k in range(20):
        obs = jaxwbc.Observation(**{n: jnp.asarray(v[k]) for n, v in observations.items()})
        if k == 0:
            controller.init(obs)
            state = jaxwbc.init(PARAMS, ROBOT, obs)
        command = controller.step(obs)
        expected, state, info = step(state, obs, DT)
        # the Controller runs the step in-line (`live.in_line`) around packed vectors: a
        # different XLA graph of the same function, at most a few ulps apart
        np.testing.assert_allclose(command.joint_speeds, expected.joint_speeds, rtol=0, atol=1e-12)
        np.testing.assert_allclose(command.wheel_speeds, expected.wheel_speeds, rtol=0, atol=1e-12)
    np.testing.assert_allclose(controller.state.tank_energy, state.tank_energy, rtol=1e-12)
    for mine, expected in zip(
        jax.tree.leaves(controller.state), jax.tree.leaves(state), strict=True
    ):
        # the packed state round-trips; a leaf that is no output may be fused otherwise (1 ulp)
        np.testing.assert_allclose(mine, expected, rtol=1e-12, atol=1e-12)
    np.testing.assert_allclose(
        controller.info.oscillation_index, info.oscillation_index, rtol=1e-12
    )


# --- damaged and mismatched artifacts ---------------------------------------------------


def _rewrite_header(data: bytes, drop=(), **changes) -> bytes:
    header, payload = export.read_header(data)
    header |= changes
    for key in drop:
        del header[key]
    header["checksum"] = artifact._checksum(header, payload)
    body = json.dumps(header, sort_keys=True, separators=(",", ":")).encode()
    return export.MAGIC + struct.pack("<Q", len(body)) + body + payload


@pytest.mark.parametrize(
    ("damage", "message"),
    [
        (lambda d: d[: len(d) - 100], "truncated artifact: payload has"),
        (lambda d: d[:30], "truncated artifact: header needs"),
        (lambda d: d[:5], "truncated artifact"),
        (lambda d: d[:-50] + bytes([d[-50] ^ 0xFF]) + d[-49:], "checksum mismatch"),
        (lambda d: d.replace(b'"variant":"baked"', b'"variant":"bakeD"'), "checksum mismatch"),
        (lambda d: b"PICKLE\x00\x01" + d[8:], "not a jaxwbc artifact: magic"),
        (lambda d: _rewrite_header(d, format_version=99), "unsupported artifact format_version 99"),
        (lambda d: _rewrite_header(d, platforms=["cuda"]), "platform mismatch"),
    ],
)  # fmt: skip
def test_damaged_or_mismatched_artifacts_are_refused(artifacts, tmp_path, damage, message):
    path = tmp_path / "damaged.jaxwbc"
    path.write_bytes(damage(artifacts["baked"].read_bytes()))
    with pytest.raises(export.ArtifactError, match=message):
        export.load(path)


def _days_ago(days: int) -> str:
    import datetime

    return (datetime.datetime.now(datetime.UTC).date() - datetime.timedelta(days=days)).isoformat()


@pytest.mark.parametrize(
    ("changes", "warning"),
    [
        ({}, None),  # this jax's own artifact
        ({"jax_version": "0.9.0", "exported_on": _days_ago(30)}, None),  # older, in window
        ({"jax_version": "0.9.0", "exported_on": _days_ago(400)}, "more than 180 days ago"),
        ({"jax_version": "0.9.0", "exported_on": None}, "unrecorded date"),
        ({"jax_version": "9.0.0"}, "newer than this jax"),
    ],
)
def test_another_jax_is_accepted_where_jax_export_guarantees_it(artifacts, tmp_path, changes,
                                                                 warning):  # fmt: skip
    import warnings

    from jaxwbc.export.loader import CompatibilityWarning

    data = artifacts["baked"].read_bytes()
    header, _ = export.read_header(data)
    assert (
        header["calling_convention_version"]
        == jax.export.maximum_supported_calling_convention_version
    )
    drop = [key for key, value in changes.items() if value is None]
    data = _rewrite_header(data, drop, **{k: v for k, v in changes.items() if v is not None})
    path = tmp_path / "other_jax.jaxwbc"
    path.write_bytes(data)
    with warnings.catch_warnings(record=True) as caught:
        warnings.simplefilter("always")
        loaded = export.load(path)
    messages = [str(w.message) for w in caught if issubclass(w.category, CompatibilityWarning)]
    if warning is None:
        assert messages == []
    else:
        assert len(messages) == 1 and warning in messages[0], messages
    assert loaded.layouts == header["vectors"]  # it loads either way: a warning, not a refusal


def test_the_runtime_guards_with_the_geometry_the_artifact_carries(artifacts, tmp_path):
    """`jaxwbc run --artifact` takes the robot's geometry from the artifact's header, so
    the speed guard's wheel limit (the profile's rim speed over the wheel radius) is that
    of the robot the step was exported for, not the shipped one's; a header without the
    whole geometry is refused in one line."""
    from jaxwbc.deploy.backend import ArtifactBackend
    from jaxwbc.deploy.speed_profile import PROFILES, Guard

    data = artifacts["baked"].read_bytes()
    header, _ = export.read_header(data)
    robot = header["robot"] | {"wheel_radius": 0.1}
    path = tmp_path / "bigger_wheels.jaxwbc"
    path.write_bytes(_rewrite_header(data, robot=robot))
    for file, radius in ((artifacts["baked"], float(ROBOT.wheel_radius)), (path, 0.1)):
        backend = ArtifactBackend(file)
        assert float(backend.geometry.wheel_radius) == radius
        profile = PROFILES["collaborative"]
        guard = Guard(profile, backend.params, backend.geometry)
        wheel_box = float(np.max(backend.params.get("wheel_speed_max")))
        assert guard.drive_limits[0] == pytest.approx(min(wheel_box, profile.base_speed / radius))
    older = {k: v for k, v in header["robot"].items() if not k.startswith("load_")}
    path.write_bytes(_rewrite_header(data, robot=older))
    with pytest.raises(jaxwbc.ArtifactError, match=r"lacks \['load_com_tool', 'load_inertia"):
        ArtifactBackend(path)
