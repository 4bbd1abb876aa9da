"""Closed-loop simulation: scenarios, operator, plants, rollout, metrics.

Compiles are shared: module-level jitted functions with fixed shapes, short rollouts,
and the corridor run (the one long rollout) done once in a module fixture.
"""

from __future__ import annotations

import dataclasses
import re
from pathlib import Path

import jax
import jax.numpy as jnp
import numpy as np
import pytest
from defaults import PARAMS, ROBOT, ROBOT_UNLOADED

import jaxwbc
from jaxwbc.control.controller import Command
from jaxwbc.sim import loop
from jaxwbc.sim import metrics as metrics_lib
from jaxwbc.sim import operator as operator_lib
from jaxwbc.sim import scenario as scenario_lib
from jaxwbc.sim.kinematic_plant import KinematicPlant
from jaxwbc.sim.mjx_plant import MjxPlant
from jaxwbc.sim.plant import transported_wrench

ROOT = Path(__file__).resolve().parents[1]
KINEMATIC = KinematicPlant(ROBOT_UNLOADED)

_rollout = jax.jit(loop.rollout)
_rollout_batch = jax.jit(jax.vmap(loop.rollout, in_axes=(None, 0, None)))


def stack(*trees):
    return jax.tree.map(lambda *leaves: jnp.stack(leaves), *trees)


# --- scenarios -------------------------------------------------------------------------


@pytest.mark.parametrize("name", scenario_lib.BUILTIN)
def test_builtin_scenarios_load_and_sims_files_match(name):
    scenario = scenario_lib.builtin(name)
    assert scenario.name == name
    assert scenario.n_steps % scenario.log_every == 0
    # every segment and its last pause fit in the duration
    start = np.array([3.45, 0.0, 1.0])
    finish = operator_lib.end_time(scenario.operator, jnp.asarray(start))
    assert float(finish) < scenario.duration
    assert (ROOT / "sims" / f"{name}.toml").read_text() == scenario_lib.builtin_text(name)


def test_corridor_is_the_papers_experiment():
    scenario = scenario_lib.builtin("corridor")
    assert 20.0 <= scenario.duration <= 30.0
    waypoints = np.asarray(scenario.operator.waypoints)[:, :2]
    points = np.concatenate([[[3.45, 0.0]], waypoints])
    headings = np.arctan2(*np.diff(points, axis=0).T[::-1])
    assert np.sum(np.abs(np.diff(headings)) > 0.3) >= 2  # two or more turns
    assert np.sum(np.asarray(scenario.operator.pauses) > 0.5) >= 3  # several stops
    assert bool(jnp.any(scenario.obstacle_mask))


@pytest.mark.parametrize(
    ("text", "key"),
    [
        ("duration = 5\nspeed = 1\n[operator]\nwaypoints = [[1, 0]]", "speed"),
        ("[operator]\nwaypoints = [[1, 0]]\nstifness = 300", "operator.stifness"),
        ("[operator]\nwaypoints = [[1, 0]]\nstiffness = -3", "operator.stiffness"),
        ("[operator]\nwaypoints = [[1, 0]]\npauses = [1, 2]", "operator.pauses"),
        ("[operator]\nwaypoints = [[1]]", "operator.waypoints[0]"),
        ("dt = 0.003\n[operator]\nwaypoints = [[1, 0]]", "dt"),
        (
            "[operator]\nwaypoints = [[1, 0]]\n[[obstacles]]\nposition = [1, 2]",
            "obstacles[0].position",
        ),
        (
            "[operator]\nwaypoints = [[1, 0]]\n[randomise]\nspeed_scale = [2, 1]",
            "randomise.speed_scale",
        ),
        ("[start]\nbase_pose = [0, 0]\n[operator]\nwaypoints = [[1, 0]]", "start.base_pose"),
        ("duration = 5", "operator"),
        ("sensor_delay = 0.003\n[operator]\nwaypoints = [[1, 0]]", "sensor_delay"),
        ("sensor_delay = -0.002\n[operator]\nwaypoints = [[1, 0]]", "sensor_delay"),
    ],
)
def test_bad_scenario_raises_config_error_naming_the_key(text, key):
    with pytest.raises(jaxwbc.ConfigError) as error:
        scenario_lib.loads(text)
    assert error.value.field == key


# --- operator --------------------------------------------------------------------------


def test_reference_is_minimum_jerk_through_the_waypoints_with_stops():
    scenario = scenario_lib.builtin("corridor")
    start = jnp.asarray([3.45, 0.0, 1.0])
    op = scenario.operator  # waypoint heights are relative: lift them as rollout does
    op = op._replace(waypoints=op.waypoints + jnp.asarray([0.0, 0.0, 1.0])[None, :])
    starts, durations = operator_lib.segment_times(op, start)
    reference = jax.jit(lambda t: operator_lib.reference(op, start, t))
    p, v = reference(jnp.asarray(0.0))
    np.testing.assert_allclose(p, start, atol=1e-12)
    np.testing.assert_allclose(v, 0.0, atol=1e-12)
    for i in range(op.waypoints.shape[0]):
        arrive = starts[i] + durations[i]
        for t in (arrive, arrive + op.pauses[i] / 2):  # at the waypoint, standing still
            p, v = reference(t)
            np.testing.assert_allclose(p, op.waypoints[i], atol=1e-9)
            np.testing.assert_allclose(v, 0.0, atol=1e-9)
    # the velocity is the derivative of the position (central differences)
    for t in np.linspace(0.0, float(starts[-1] + durations[-1]), 37):
        h = 1e-5
        (p1, _), (p0, _), (_, v) = reference(t + h), reference(t - h), reference(t)
        np.testing.assert_allclose((p1 - p0) / (2 * h), v, atol=1e-6)


def test_hand_impedance_and_randomisation_ranges():
    scenario = scenario_lib.builtin("corridor")
    op, ranges = scenario.operator, scenario.randomisation
    force = operator_lib.hand_force(
        op, jnp.asarray([1.0, 0, 0]), jnp.asarray([0.5, 0, 0]), jnp.zeros(3), jnp.zeros(3)
    )
    np.testing.assert_allclose(force, [op.stiffness[0] + 0.5 * op.damping[0], 0, 0])
    keys = jax.random.split(jax.random.key(0), 64)
    drawn = jax.vmap(operator_lib.randomise, in_axes=(None, None, 0))(op, ranges, keys)
    ratio = drawn.stiffness[:, 0] / op.stiffness[0]
    assert ranges.stiffness_scale[0] <= ratio.min() < ratio.max() <= ranges.stiffness_scale[1]
    lo, hi = operator_lib.STIFFNESS_RANGE
    assert lo <= float(drawn.stiffness.min()) and float(drawn.stiffness.max()) <= hi
    lo, hi = operator_lib.DAMPING_RANGE
    assert lo <= float(drawn.damping.min()) and float(drawn.damping.max()) <= hi
    jitter = np.abs(np.asarray(drawn.waypoints) - np.asarray(op.waypoints)[None])
    assert jitter[..., :2].max() <= float(ranges.waypoint_jitter) and jitter[..., 2].max() == 0


# --- the corridor with the paper's defaults vs the fixed admittance ----------------------


@pytest.fixture(scope="module")
def corridor():
    """One run of the corridor: [default params, fixed admittance], kinematic plant."""
    scenario = scenario_lib.builtin("corridor")
    params = PARAMS
    metrics, log = _rollout_batch(scenario, stack(params, params.fixed_admittance()), KINEMATIC)
    return scenario, params, metrics, log


def test_corridor_defaults_are_safe_and_passive(corridor):
    scenario, params, metrics, log = corridor
    assert float(metrics.tank_min[0]) >= float(params.tank.energy_min)
    assert float(log.tank_energy[0].min()) >= float(params.tank.energy_min)
    assert float(metrics.distance_min[0]) >= float(params.barriers.safety_distance) - 1e-3
    assert int(metrics.qp_faults[0]) == 0 and int(metrics.qp_faults[1]) == 0
    assert np.all(np.isfinite(np.asarray(log.hand_force)))
    # the carry is done: the far end reached the last waypoint and the operator let go
    assert float(metrics.completion_time[0]) < scenario.duration
    assert float(metrics.tracking_error_max[0]) < 0.3
    # the commands stay below the limits the QP enforces
    assert np.all(
        np.asarray(metrics.joint_speed_peak[0]) <= np.asarray(params.motion.joint_speed_max) + 1e-9
    )
    assert np.all(
        np.asarray(metrics.wheel_speed_peak[0]) <= float(params.motion.wheel_speed_max) + 1e-9
    )


@pytest.mark.xfail(
    strict=True,
    reason="measured: on the kinematic plant (F/T = the hand force exactly) the default "
    "variable admittance needs 0.4% MORE mean effort than the fixed one on the corridor "
    "(ratio 1.004; on the MJX plant it needs 2.4% less, see the MJX corridor test): the "
    "higher damping while decelerating costs about what the lower damping while "
    "accelerating saves (docs/benchmarks.md)",
)
def test_corridor_variable_admittance_needs_less_effort(corridor):
    _, _, metrics, _ = corridor
    assert float(metrics.effort_mean[0]) < float(metrics.effort_mean[1])


def test_metrics_agree_with_the_log(corridor):
    """The running accumulators (control rate) agree with the decimated log."""
    scenario, _, metrics, log = corridor
    force = np.linalg.norm(np.asarray(log.hand_force[0]), axis=-1)
    assert float(metrics.effort_max[0]) >= force.max() - 1e-9
    np.testing.assert_allclose(float(metrics.effort_mean[0]), force.mean(), rtol=0.05)
    tolerance = 2 * metrics_lib.FORCE_BIN_WIDTH + 0.02 * force.max()
    np.testing.assert_allclose(
        float(metrics.effort_p95[0]), np.percentile(force, 95), atol=tolerance
    )
    np.testing.assert_allclose(
        float(metrics.effort_impulse[0]), float(metrics.effort_mean[0]) * scenario.duration
    )
    assert float(metrics.tank_min[0]) <= float(log.tank_energy[0].min()) + 1e-12
    distance = np.where(np.asarray(scenario.obstacle_mask), np.asarray(log.distance[0]), np.inf)
    assert float(metrics.distance_min[0]) <= distance.min() + 1e-12


def test_a_delayed_scenario_gives_the_controller_the_reading_of_n_periods_ago():
    """`sensor_delay`: the controller reads what the sensor saw 3 periods ago (on the
    kinematic plant the wrench's force is the hand's, logged at its own time), the robot's
    rest before the start until then; the operator and the plant live in the present."""
    n = 3
    scenario = scenario_lib.builtin("straight").replace(duration=1.6, log_every=1)
    delayed = scenario.replace(sensor_delay=n * scenario.dt)
    assert delayed.sensor_delay_steps == n
    _, log = jax.jit(loop.rollout)(delayed, PARAMS)
    force, read = np.asarray(log.hand_force), np.asarray(log.wrench)[:, :3]
    assert np.abs(force).max() > 1.0  # the operator pulls within the run
    np.testing.assert_allclose(read[n:], force[:-n], rtol=0, atol=1e-12)
    assert np.all(read[:n] == 0.0)


# --- vmap over parameters ------------------------------------------------------------------


def test_vmap_over_8_params_equals_8_separate_rollouts():
    scenario = scenario_lib.builtin("straight").replace(duration=0.6)
    base = PARAMS
    settings = [
        base.replace(
            alpha_a=jnp.asarray(2.0 * i),
            alpha_d=jnp.asarray(5.0 + 3.0 * i),
            beta=jnp.asarray(0.2 + 0.08 * i),
        ).validate()
        for i in range(8)
    ]
    key = jax.random.key(3)
    batched = jax.jit(jax.vmap(loop.rollout, in_axes=(None, 0, None, None)))
    metrics, log = batched(scenario, stack(*settings), KINEMATIC, key)
    single = jax.jit(loop.rollout)
    efforts = []
    for i, params in enumerate(settings):
        m, lg = single(scenario, params, KINEMATIC, key)
        for a, b in zip(jax.tree.leaves((m, lg)), jax.tree.leaves((metrics, log)), strict=True):
            np.testing.assert_allclose(np.asarray(a), np.asarray(b[i]), rtol=1e-9, atol=1e-9)
        efforts.append(float(m.effort_mean))
    assert len(set(np.round(efforts, 9))) > 1  # the settings do change the closed loop


def test_the_carry_is_batched_from_the_start_and_unchanged_to_the_bit():
    """Tying the carry to the params (to spare vmap's fixed point over the scans) must not
    change a bit, -0.0 included, even with inf and NaN among the params; and under vmap
    over params its evolving leaves come out batched, the constant ones not."""
    scenario = scenario_lib.builtin("straight").replace(duration=0.2)
    params = PARAMS
    carry = loop.start(scenario, params, KINEMATIC)
    carry = carry._replace(sample=jax.tree.map(lambda x: -0.0 * jnp.ones_like(x)
                                               if jnp.issubdtype(x.dtype, jnp.floating) else x,
                                               carry.sample))  # fmt: skip
    odd = jax.tree.map(lambda x: x * np.inf, params)  # inf, and NaN where a leaf is 0
    tied = jax.jit(loop._batched_from_the_start)(odd, carry)
    for a, b in zip(jax.tree.leaves(carry), jax.tree.leaves(tied), strict=True):
        a, b = np.asarray(a), np.asarray(b)
        assert a.dtype == b.dtype and a.tobytes() == b.tobytes()
    stacked = stack(params, params.replace(alpha_a=jnp.asarray(3.0)))

    def unbatched(field):
        return jax.vmap(lambda p: getattr(loop._batched_from_the_start(p, carry), field),
                        out_axes=None)  # fmt: skip

    for field in ("plant", "controller", "accumulators", "sample"):
        with pytest.raises(ValueError, match="out_axes"):
            unbatched(field)(stacked)
    for field in ("operator", "start", "step"):
        jax.tree.map(np.asarray, unbatched(field)(stacked))


def test_rollout_is_differentiable_with_checkpointing():
    """d(mean effort)/d(alpha_a) through 600 closed-loop steps equals central differences."""
    scenario = scenario_lib.builtin("straight").replace(duration=1.2)

    def effort(alpha_a):
        params = PARAMS.replace(alpha_a=alpha_a)
        return loop.rollout(scenario, params, KINEMATIC, checkpoint=True)[0].effort_mean

    # one compile: the differences' values come from the gradient's program
    both = jax.jit(jax.value_and_grad(effort))
    gradient = both(jnp.asarray(10.0))[1]
    value = lambda alpha_a: both(alpha_a)[0]  # noqa: E731
    h = 1e-3
    central = (value(jnp.asarray(10.0 + h)) - value(jnp.asarray(10.0 - h))) / (2 * h)
    assert abs(float(gradient)) > 1e-4  # the operator is moving: the effect is not zero
    np.testing.assert_allclose(float(gradient), float(central), rtol=1e-5)


# --- MJX plant -------------------------------------------------------------------------------


@pytest.fixture(scope="module")
def mjx_plant():
    return MjxPlant.create(ROBOT)


def _replay(plant, commands, forces, dt):
    """Open-loop replay: (T, 8) commands, (T, 3) hand forces -> tool positions, wrenches."""

    def body(state, inputs):
        command, force = inputs
        sense = plant.observe(state)
        wrench = plant.wrench(state, sense, force)
        state = plant.step(
            state, Command(wheel_speeds=command[:2], joint_speeds=command[2:]), force, dt
        )
        return state, (sense.p_tool, sense.p_end, wrench)

    state = plant.init(jnp.zeros(3), ROBOT.q_home)
    return jax.lax.scan(body, state, (commands, forces))[1]


_replay_jit = jax.jit(_replay, static_argnums=3)


def _ramp(n, dt, rise=0.4):
    """(n,) minimum-jerk ramp from 0 to 1 over `rise` s: no step in the inputs."""
    tau = jnp.clip(jnp.arange(n, dtype=jnp.float64) * dt / rise, 0.0, 1.0)
    return tau**3 * (10.0 - 15.0 * tau + 6.0 * tau**2)


def _varying_commands(n, dt):
    t = jnp.arange(n, dtype=jnp.float64) * dt
    wheels = jnp.stack([4.0 + 2.0 * jnp.sin(t), 4.0 + 2.0 * jnp.cos(1.3 * t)], axis=1)
    joints = 0.1 * jnp.sin(t[:, None] * jnp.asarray([0.7, 1.1, 0.9, 1.3, 0.5, 1.7])[None, :])
    return _ramp(n, dt)[:, None] * jnp.concatenate([wheels, joints], axis=1)


def _steady_commands(n, dt, scale):
    """Constant speeds after a ramp: a slow, gently turning carry (0.13 m/s, 0.03 rad/s)."""
    command = jnp.asarray([2.0, 2.2, 0.02, -0.02, 0.02, 0.0, 0.02, 0.0])
    return scale * _ramp(n, dt)[:, None] * command[None, :]


def test_kinematic_and_mjx_plants_agree_on_the_tool_trajectory(mjx_plant):
    """Same commands, no hand force: MJX's servos track the kinematic plant.

    Tolerance 1 cm for the tool, 5 cm for the far end (2.5 m away: 20 mrad), over 2 s
    at up to 0.4 m/s and 0.4 rad/s (base) and 0.1 rad/s (joints): the velocity servos
    lag by a few ms, which the position feedback on the integrated command keeps from
    accumulating.
    """
    dt, n = 0.002, 1000
    commands = _varying_commands(n, dt)
    forces = jnp.zeros((n, 3))
    tool_kin, end_kin, _ = _replay_jit(KINEMATIC, commands, forces, dt)
    tool_mjx, end_mjx, _ = _replay_jit(mjx_plant, commands, forces, dt)
    assert float(jnp.linalg.norm(tool_kin[-1] - tool_kin[0])) > 0.5  # it did move
    np.testing.assert_allclose(tool_mjx, tool_kin, atol=1e-2)
    np.testing.assert_allclose(end_mjx, end_kin, atol=5e-2)


def test_mjx_physics_made_fusion_friendly_equals_mjxs_own_and_calls_no_lapack(mjx_plant):
    """The default plant runs MJX's step under `fusion_friendly`; MJX's own step (its
    LAPACK Cholesky and triangular solves, its dots) is the reference. 2 s of varying
    commands and hand force: positions to 1e-10 m, the F/T reading to 1e-7 N (N m)."""
    dt, n = 0.002, 1000  # the shapes of the tests beside it: the default plant's compile is shared
    commands = _varying_commands(n, dt)
    t = jnp.arange(n, dtype=jnp.float64) * dt
    forces = _ramp(n, dt)[:, None] * jnp.stack([8.0 + 0 * t, -4.0 * jnp.sin(t), 3.0 + 0 * t], 1)
    assert mjx_plant.fusion_friendly
    lapack = dataclasses.replace(mjx_plant, fusion_friendly=False)
    ours, reference = (_replay_jit(p, commands, forces, dt) for p in (mjx_plant, lapack))
    assert float(jnp.linalg.norm(reference[0][-1] - reference[0][0])) > 0.1  # it moved
    np.testing.assert_allclose(ours[0], reference[0], rtol=0, atol=1e-10)
    np.testing.assert_allclose(ours[1], reference[1], rtol=0, atol=1e-10)
    np.testing.assert_allclose(ours[2], reference[2], rtol=0, atol=1e-7)
    state = mjx_plant.init(jnp.zeros(3), ROBOT.q_home)
    command = Command(wheel_speeds=commands[0, :2], joint_speeds=commands[0, 2:])

    def calls(plant):
        jaxpr = jax.make_jaxpr(lambda s: plant.step(s, command, forces[0], dt))(state)
        return set(re.findall(r"= (cholesky|triangular_solve|dot_general)\b", str(jaxpr)))

    assert calls(lapack) == {"cholesky", "triangular_solve", "dot_general"}
    assert calls(mjx_plant) == set()


@pytest.mark.parametrize("motion", [0.0, 1.0], ids=["static", "slow"])
def test_mjx_ft_reading_equals_the_operator_force_at_the_tool(mjx_plant, motion):
    """The calibrated MJX F/T reading is the hand force transported to the tool.

    Tolerance: 0.1 N and 0.15 N m once the servos have taken the load (after 0.6 s),
    static and slow motion (constant speeds) alike. What remains is the plank's inertial
    force (5 kg, 2.5 m long: a base yaw acceleration of 0.1 rad/s^2 alone gives about
    1 N at its centre of mass, which is why the slow case keeps its speeds constant)
    and the one-physics-step sensor delay.
    """
    dt, n = 0.002, 1000
    commands = _steady_commands(n, dt, motion)
    t = jnp.arange(n, dtype=jnp.float64) * dt
    forces = _ramp(n, dt)[:, None] * jnp.stack(
        [8.0 + 2.0 * jnp.sin(t), -4.0 + 0 * t, 3.0 * jnp.cos(t)], axis=1
    )
    tool, end, wrench = _replay_jit(mjx_plant, commands, forces, dt)
    # the reading at step k is the force applied during step k - 1 (one-step delay)
    expected = jax.vmap(transported_wrench)(tool[1:], end[1:], forces[:-1])
    settle = 300  # the servos take the load in the first 0.6 s
    np.testing.assert_allclose(wrench[1 + settle :, :3], expected[settle:, :3], atol=0.1)
    np.testing.assert_allclose(wrench[1 + settle :, 3:], expected[settle:, 3:], atol=0.15)


@pytest.fixture(scope="module")
def corridor_mjx(mjx_plant):
    """The corridor on the default (MJX) plant: [default params, fixed admittance]."""
    scenario = scenario_lib.builtin("corridor")
    params = PARAMS
    metrics, log = _rollout_batch(scenario, stack(params, params.fixed_admittance()), mjx_plant)
    return scenario, params, metrics, log


def test_corridor_on_mjx_is_safe_passive_and_needs_less_effort(corridor_mjx, corridor):
    """The paper's headline claim on the default plant, plus the safety properties.

    Measured ratio of mean |F_h|, variable / fixed: about 0.976 on this plant (see
    docs/benchmarks.md); the tool path stays within 10 cm of the kinematic
    plant's closed loop over the whole 23 s run.
    """
    scenario, params, metrics, log = corridor_mjx
    for i in range(2):
        assert float(metrics.tank_min[i]) >= float(params.tank.energy_min)
        assert float(metrics.distance_min[i]) >= float(params.barriers.safety_distance) - 1e-3
        assert int(metrics.qp_faults[i]) == 0
        assert float(metrics.completion_time[i]) < scenario.duration
    assert float(metrics.effort_mean[0]) < float(metrics.effort_mean[1])
    _, _, _, log_kin = corridor
    np.testing.assert_allclose(log.p_tool, log_kin.p_tool, atol=0.1)


# --- command line ------------------------------------------------------------------------


def test_importing_the_cli_starts_no_backend_so_the_xla_flags_still_apply():
    import subprocess
    import sys

    code = (
        "import jaxwbc.cli, jaxwbc.sim, jaxwbc.export, jaxwbc.sweep.tune\n"
        "from jaxwbc import runtime\n"
        "jaxwbc.cli.build_parser()\n"
        "assert not runtime._jax_backend_started()\n"
        "runtime.configure(host_device_count=3)\n"
        "import jax\n"
        "assert jax.device_count() == 3, jax.devices()\n"
    )
    subprocess.run([sys.executable, "-c", code], check=True)


def test_simulate_writes_metrics_timeseries_and_figures(tmp_path):
    import argparse
    import json

    from jaxwbc.sim import command

    text = scenario_lib.builtin_text("straight").replace("duration = 12.5", "duration = 0.2")
    path = tmp_path / "short.toml"
    path.write_text(text)
    out = tmp_path / "out"
    args = argparse.Namespace(
        scenario=str(path), plant="kinematic", out=str(out), seed=1, no_plots=False, mcap=True
    )
    assert command.run(args) == 0
    summary = json.loads((out / "metrics.json").read_text())
    assert set(summary["metrics"]) == {"variable", "fixed"}
    assert summary["metrics"]["fixed"]["qp_faults"] == 0
    data = np.load(out / "timeseries.npz")
    assert data["variable/time"].shape == (10,)
    for name in ("force", "adaptation", "safety", "joints", "topview"):
        assert (out / f"{name}.png").stat().st_size > 1000
    # the same samples in the run-log format, read back by the mcap package's own reader
    from mcap.reader import make_reader

    with open(out / "variable.mcap", "rb") as stream:
        messages = [
            (channel.topic, json.loads(message.data))
            for _, channel, message in make_reader(stream).iter_messages()
        ]
    commands = [m for topic, m in messages if topic == "/jaxwbc/command"]
    assert len(commands) == 10
    np.testing.assert_array_equal(
        [c["wheel_speeds"] + c["joint_speeds"] for c in commands], data["variable/qdot"]
    )
