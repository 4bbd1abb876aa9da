"""Stability with every operator: the variable admittance's energy, not only its tank.

A tank keeps the port passive, but a passive loop can still cycle: a saturated hand is a
nearly lossless relay, and a mass that jumps up at every reversal pumped it (a 1.4 Hz
limit cycle at +-94 mm on two operators of the 0.25 m segment sweep). These tests hold
the law to the energy inequality per step and the closed loop to a settled response.
"""

from __future__ import annotations

import functools

import jax
import jax.numpy as jnp
import numpy as np
import pytest
from defaults import PARAMS, ROBOT
from hypothesis import HealthCheck, given, settings
from hypothesis import strategies as st

import jaxwbc
from jaxwbc.control import admittance

HAND_LIMIT = 25.0  # N: the simulated operator's force limit


def one_axis_loop(law: admittance.AdmittanceParams, stiffness, damping, position, speed, dt, T):
    """The law and a saturated spring-damper hand holding the load at 0, on one axis (no
    QP, tank or kinematics); the robot tracks the admittance exactly. Positions (n,)."""
    zeros = jnp.zeros(6)

    def body(carry, _):
        x, mass, damp, velocity = carry
        hand = jnp.clip(-stiffness * x - damping * velocity[0], -HAND_LIMIT, HAND_LIMIT)
        step = admittance.advance(law, mass, damp, velocity, zeros.at[0].set(hand), dt)
        x = x + dt * step.velocity[0]
        return (x, step.mass, step.damping, step.velocity), x

    start = (jnp.asarray(position), law.mass_default, law.damping_default, zeros.at[0].set(speed))
    _, xs = jax.lax.scan(body, start, None, length=round(T / dt))
    return np.asarray(xs)


@pytest.mark.parametrize("adaptation", ["per_axis", "vector"])
@pytest.mark.parametrize("dt", [0.0005, 0.002, 0.004])
@pytest.mark.parametrize("kick", ["position", "speed"])
def test_a_stiff_saturated_hand_settles_with_the_shipped_law(adaptation, dt, kick):
    # K = 1000 N/m, B = 5 N s/m at the 25 N limit: the law as it was (the mass following
    # the unclamped damping, no passivity bound) cycles at +-111 mm here.
    law = PARAMS.replace(adaptation=adaptation).validate().admittance
    position, speed = (0.1, 0.0) if kick == "position" else (0.0, 1.0)
    xs = one_axis_loop(law, 1000.0, 5.0, position, speed, dt, 10.0)
    tail = xs[-round(2.0 / dt) :]
    assert 0.5 * (tail.max() - tail.min()) < 1e-3


def _exact_step(mass, damping, velocity, force, dt, substeps=2000):
    """RK4 of M xdd + D xd = F over dt: (xd(dt), x(dt) - x(0)), the reference."""
    h = dt / substeps

    def f(v):
        return (force - damping * v) / mass

    def body(carry, _):
        v, x = carry
        k1 = f(v)
        k2 = f(v + 0.5 * h * k1)
        k3 = f(v + 0.5 * h * k2)
        k4 = f(v + h * k3)
        x = x + h / 6 * (v + 2 * (v + 0.5 * h * k1) + 2 * (v + 0.5 * h * k2) + (v + h * k3))
        return (v + h / 6 * (k1 + 2 * k2 + 2 * k3 + k4), x), None

    (v, x), _ = jax.lax.scan(body, (velocity, jnp.zeros_like(velocity)), None, length=substeps)
    return v, x


_axis = st.floats(-2.0, 2.0)
_force = st.floats(-80.0, 80.0)


@settings(max_examples=60, deadline=None, suppress_health_check=[HealthCheck.too_slow])
@given(
    velocity=st.lists(_axis, min_size=6, max_size=6),
    force=st.lists(_force, min_size=6, max_size=6),
    mass_fraction=st.lists(st.floats(0.0, 1.0), min_size=6, max_size=6),
    damping_fraction=st.lists(st.floats(0.0, 1.0), min_size=6, max_size=6),
    alpha_a=st.floats(0.0, 40.0),
    alpha_d=st.floats(0.0, 100.0),
    beta=st.floats(0.05, 0.95),
    eta=st.floats(0.01, 2.0),
    smoothing=st.sampled_from([0.0, 0.02, 0.1]),
    dt=st.sampled_from([0.0005, 0.002, 0.01]),
    adaptation=st.sampled_from(["per_axis", "vector"]),
    load_mass=st.sampled_from([0.0, 2.0, 5.0, 50.0]),
)
def test_every_step_of_the_admittance_is_passive(
    velocity, force, mass_fraction, damping_fraction, alpha_a, alpha_d, beta, eta, smoothing,
    dt, adaptation, load_mass,
):  # fmt: skip
    """S_{k+1} - S_k <= F (x_{k+1} - x_k) per axis, S = 1/2 M xd^2, against an RK4
    reference of the step, for any previous M and D within the clamps and any held load
    (whose mass raises the floor the law's mass moves towards)."""
    law = PARAMS.replace(
        alpha_a=alpha_a, alpha_d=alpha_d, beta=beta, eta=eta, smoothing=smoothing,
        adaptation=adaptation,
    ).validate().admittance  # fmt: skip
    lerp = lambda lo, hi, s: lo + (hi - lo) * jnp.asarray(s)  # noqa: E731
    mass = lerp(law.mass_min, law.mass_max, mass_fraction)
    damping = lerp(law.damping_min, law.damping_max, damping_fraction)
    velocity, force = jnp.asarray(velocity), jnp.asarray(force)
    floor = admittance.mass_floor(law, load_mass)
    step = admittance.advance(law, mass, damping, velocity, force, dt, floor=floor)
    v_ref, dx = _exact_step(mass, step.damping, velocity, force, dt)
    np.testing.assert_allclose(step.velocity, v_ref, rtol=1e-9, atol=1e-12)
    stored = admittance.storage(step.mass, step.velocity) - admittance.storage(mass, velocity)
    supplied = force * dx
    assert np.all(np.asarray(stored - supplied) <= 1e-9 * (1 + np.abs(np.asarray(supplied))))
    # and the damping stays within its clamps, the mass within its own
    assert np.all((step.damping >= law.damping_min) & (step.damping <= law.damping_max))
    assert np.all((step.mass >= law.mass_min - 1e-12) & (step.mass <= law.mass_max + 1e-12))
    # a mass below the floor only rises towards it (the lag), one above never drops below
    assert np.all(step.mass >= np.minimum(mass, floor) - 1e-12)


def test_the_linear_mass_floor_is_the_loads_share_up_to_the_nominal_mass():
    """With the plank (5 kg) the linear axes' floor is 0.7 x 5 = 3.5 kg; a load heavier
    than M_f / 0.7 lifts it only to M_f; no load leaves `mass_min`; the angular axes keep
    theirs. A hard push from rest, which drives the accelerating law to its lowest mass,
    then meets that floor."""
    law = PARAMS.admittance
    mass_min, mass_f = np.asarray(law.mass_min), np.asarray(law.mass_default)
    for load, linear in ((0.0, mass_min[:3]), (5.0, np.full(3, 0.7 * 5.0)), (50.0, mass_f[:3])):
        floor = np.asarray(admittance.mass_floor(law, load))
        np.testing.assert_allclose(floor[:3], linear, rtol=1e-12)
        np.testing.assert_allclose(floor[3:], mass_min[3:], rtol=0)
    floor = admittance.mass_floor(law, 5.0)
    push = jnp.asarray([200.0, 200.0, 200.0, 500.0, 500.0, 500.0])
    adapted = admittance.adapt(law, jnp.zeros(6), push, floor)
    np.testing.assert_allclose(adapted.mass, floor, rtol=1e-12)
    assert np.all(np.asarray(admittance.adapt(law, jnp.zeros(6), push).mass) == mass_min)
    assert float(jaxwbc.Params.paper().admittance.load_mass_floor) == 0.0


@settings(max_examples=60, deadline=None)
@given(
    velocity=st.lists(_axis, min_size=6, max_size=6),
    force=st.lists(_force, min_size=6, max_size=6),
    alpha_d=st.floats(0.0, 200.0),
    beta=st.floats(0.05, 0.95),
    eta=st.floats(0.001, 2.0),
)
def test_the_decelerating_mass_never_exceeds_its_bound(velocity, force, alpha_d, beta, eta):
    law = PARAMS.replace(alpha_d=alpha_d, beta=beta, eta=eta).validate().admittance
    adapted = admittance.adapt(law, jnp.asarray(velocity), jnp.asarray(force))
    decelerating = np.asarray(adapted.intention) == admittance.DECELERATING
    mass = np.asarray(adapted.mass)
    bound = np.asarray(law.mass_default) * (1 + admittance.DECELERATING_MASS_MARGIN)
    assert np.all(mass[decelerating] <= bound[decelerating] + 1e-12)


# --- the two operators of the 0.25 m segment sweep that cycled ----------------------


@pytest.fixture(scope="module")
def segment_draws():
    from jaxwbc.evaluate import segments
    from jaxwbc.evaluate.spec import EvaluationSpec
    from jaxwbc.sim import scenario as scenario_lib
    from jaxwbc.sim.loop import rollout
    from jaxwbc.sim.plants import make_plant

    # the evaluation's segment figure: 100 draws of seed 0, its longest-segment duration
    duration = 2.0 + max(EvaluationSpec.load(None).segment_lengths) / (0.6667 * 0.6) + 3.0
    text = segments.SEGMENT.format(duration=duration, end=segments.START_X + 0.25)
    scenario = scenario_lib.loads(text)
    keys = jax.random.split(jax.random.key(0), 100)[jnp.array([13, 60])]
    plant = make_plant("kinematic")
    both = jax.tree.map(lambda *x: jnp.stack(x), PARAMS.fixed_admittance(), PARAMS)
    run = jax.vmap(jax.vmap(lambda p, k: rollout(scenario, p, plant, k)[0], (None, 0)), (0, None))
    metrics = jax.jit(run)(both, keys)
    return metrics, float(PARAMS.tank.energy_min)


def test_the_operators_that_cycled_now_need_less_effort_than_with_the_fixed_admittance(
    segment_draws,
):
    metrics, eps = segment_draws
    fixed, variable = np.asarray(metrics.effort_impulse)
    assert np.all(variable < fixed)
    jerk_fixed, jerk_variable = np.asarray(metrics.jerk_rms)
    assert np.all(jerk_variable < 3 * jerk_fixed)
    assert np.all(np.asarray(metrics.tank_min)[1] > eps + 1e-3)


# --- the real port: the plank's inertia in the reading ---------------------------------


# One compile per flag setting (the presets'), shared by every run below.
_step = jax.jit(jaxwbc.step, static_argnames="dt")


@functools.cache
def _mjx_plant_parts():
    from jaxwbc.sim import mjx_plant

    return jax.jit(mjx_plant.servo_setpoint, static_argnums=5), jax.jit(mjx_plant.calibrated_wrench)


def _at_rest(params, seconds=2.0, dt=0.002, push=None, delay=0):
    """The controller on the shipped model in native MuJoCo (the MJX plant's model, servos
    and calibration, without its compile), no hand force, or `push` (N, world) at the far
    end for the first half, the controller given readings `delay` periods old:
    (readings (n, 6), tanks (n,), oscillation indices (n,))."""
    import collections

    import mujoco

    from jaxwbc.sim import mjx_plant
    from jaxwbc.sim import model as model_lib

    model = model_lib.load_model()
    data = mujoco.MjData(model)
    n = mjx_plant._CONTROLLED
    data.qpos[:n] = np.concatenate([np.zeros(3), np.asarray(ROBOT.q_home)])
    mujoco.mj_forward(model, data)
    name = lambda kind, label: mujoco.mj_name2id(model, kind, label)  # noqa: E731
    tool = name(mujoco.mjtObj.mjOBJ_SITE, "tool")
    plank = name(mujoco.mjtObj.mjOBJ_BODY, "plank")
    force = model.sensor_adr[name(mujoco.mjtObj.mjOBJ_SENSOR, "ft_force")]
    torque = model.sensor_adr[name(mujoco.mjtObj.mjOBJ_SENSOR, "ft_torque")]
    h = float(model.opt.timestep)
    servo_setpoint, calibrate = _mjx_plant_parts()
    servo = functools.partial(servo_setpoint, ROBOT)
    step = functools.partial(_step, params, ROBOT, dt=dt)

    def observe():
        wrench = calibrate(
            data.site_xmat[tool].reshape(3, 3), data.sensordata[force : force + 3],
            data.sensordata[torque : torque + 3], data.xipos[plank] - data.site_xpos[tool],
            model.body_mass[plank],
        )  # fmt: skip
        return jaxwbc.Observation.create(wrench, data.qpos[:3], data.qpos[3:n])

    end = name(mujoco.mjtObj.mjOBJ_SITE, "plank_end")
    first = observe()
    state, reference = jaxwbc.init(params, ROBOT, first), jnp.asarray(data.qpos[:n])
    in_transit = collections.deque([first] * delay)
    readings, tanks, indices = [], [], []
    steps = round(seconds / dt)
    for k in range(steps):
        if push is not None:
            hand = np.asarray(push, np.float64) if k < steps // 2 else np.zeros(3)
            data.xfrc_applied[plank] = np.asarray(
                mjx_plant.end_force_wrench(data.site_xpos[end], data.xipos[plank], hand)
            )
        in_transit.append(observe())
        obs = in_transit.popleft()
        command, state, info = step(state, obs)
        readings.append(np.asarray(obs.wrench))
        tanks.append(float(info.tank_energy))
        indices.append(float(info.oscillation_index))
        for _ in range(round(dt / h)):
            ctrl, reference = servo(
                reference, jnp.asarray(data.qpos[:n]), command.wheel_speeds,
                command.joint_speeds, h,
            )  # fmt: skip
            data.ctrl[:] = np.asarray(ctrl)
            mujoco.mj_step(model, data)
    return np.array(readings), np.array(tanks), np.array(indices)


@pytest.mark.parametrize("preset", ["default", "paper", "paper_twist"])
def test_at_rest_with_the_plank_every_preset_reads_nothing_and_the_tank_holds(preset):
    """No hand force, the robot at rest holding the 5 kg plank (10.4 kg m^2 about the
    grasp): the reading stays below 1 N RMS over 2 s and the tank neither fills nor
    drains. Before the load's inertia was compensated, `paper` read a sign-flipping
    force growing to 354 N on MJX and its tank filled by 5 J from nothing."""
    params = getattr(jaxwbc.Params, preset)()
    readings, tanks, _ = _at_rest(params)
    force_rms = np.sqrt(np.mean(np.sum(readings[:, :3] ** 2, axis=1)))
    assert force_rms < 1.0
    np.testing.assert_allclose(tanks, float(params.tank.energy_init), rtol=0, atol=1e-6)


def test_without_the_compensation_the_paper_preset_does_not_stand_still():
    """The reference for the test above: the same run with `load_compensation` off."""
    readings, _, _ = _at_rest(jaxwbc.Params.paper(load_compensation=False))
    assert np.sqrt(np.mean(np.sum(readings[:, :3] ** 2, axis=1))) > 10.0


@pytest.mark.parametrize("preset", ["default", "paper_twist"])
def test_a_push_on_the_plank_leaves_the_preset_calm_and_its_tank_above_the_floor(preset):
    """15 N on the far end for 1.5 s, then let go, on the shipped model with the plank's
    inertia in the reading: the oscillation index stays below the evaluation's threshold
    and the tank never goes below eps."""
    from jaxwbc.control.oscillation import DETECTION_THRESHOLD

    params = getattr(jaxwbc.Params, preset)()
    _, tanks, indices = _at_rest(params, seconds=3.0, push=[15.0, 0.0, 0.0])
    assert indices.max() < DETECTION_THRESHOLD
    assert tanks.min() >= float(params.tank.energy_min) - 1e-9


def test_with_the_readings_6_ms_old_a_push_across_the_plank_leaves_the_default_calm():
    """The default on the shipped model, the readings three periods old, 15 N across the
    plank for 1.5 s: the law's linear mass stops at the load's floor (3.5 kg) and the
    oscillation index stays below the evaluation's threshold. The reference is the same
    run with the floor at `mass_min` (1 kg): the neutral loop of `admittance` (the load's
    5 kg against the rendered mass) rings, above the threshold for longer than the
    evaluation's criterion (measured 18.5 N, 2.4 s, against 1.7 N)."""
    from jaxwbc.control.oscillation import DETECTION_THRESHOLD, SUSTAINED_SECONDS

    dt, push = 0.002, [0.0, 15.0, 0.0]
    _, tanks, calm = _at_rest(PARAMS, seconds=3.0, dt=dt, push=push, delay=3)
    assert calm.max() < DETECTION_THRESHOLD
    assert tanks.min() >= float(PARAMS.tank.energy_min) - 1e-9
    unfloored = PARAMS.replace(load_mass_floor=0.0).validate()
    _, _, ringing = _at_rest(unfloored, seconds=3.0, dt=dt, push=push, delay=3)
    assert np.sum(ringing > DETECTION_THRESHOLD) * dt > SUSTAINED_SECONDS


@pytest.mark.parametrize("preset", ["paper", "paper_twist"])
def test_with_the_load_compensation_a_push_grows_into_an_oscillation(preset):
    """The reference for the test above, and the reason `paper_twist` goes without the
    compensation: the commanded motion it adds back is not the motion the servos make
    within the period. `paper` keeps it (it cannot stand still without) and so cannot
    take a push on this plant.

    Both grow past 100x the threshold within 0.42 s, with either build of the native QP.
    With `paper_twist` the tank is driven below its floor at 0.35 s (energy it never
    held). With `paper`, whether the tank's floor is crossed as well depends on the last
    bits of the solve: the portable build's rounding crossed it at 1.71 s, the AVX2 +
    FMA build's had not by 4 s (tank minimum 0.96 J against the 0.5 J floor). So
    that claim is asserted where it does not hang on rounding."""
    from jaxwbc.control.oscillation import DETECTION_THRESHOLD

    params = getattr(jaxwbc.Params, preset)(load_compensation=True)
    _, tanks, indices = _at_rest(params, seconds=3.0, push=[15.0, 0.0, 0.0])
    assert indices.max() > 100 * DETECTION_THRESHOLD
    if preset == "paper_twist":
        assert tanks.min() < float(params.tank.energy_min)  # energy the tank never held


# --- the stress scenario and the benefit -----------------------------------------------


@pytest.fixture(scope="module")
def stress_draws():
    from jaxwbc.evaluate.run import simulate
    from jaxwbc.sim import scenario as scenario_lib
    from jaxwbc.sim.plants import make_plant

    scenario = scenario_lib.load("stress")
    keys = jax.random.split(jax.random.key(7), 6)
    named = {"fixed": PARAMS.fixed_admittance(), "variable": PARAMS}
    metrics, _, _ = simulate(scenario, make_plant("kinematic"), named, keys)
    return metrics


def test_on_the_stress_scenario_every_draw_passes_the_energy_audit(stress_draws):
    from jaxwbc.sim.metrics import AUDIT_TOLERANCE

    margin = np.asarray(stress_draws.passivity_margin)
    assert np.all(margin >= -AUDIT_TOLERANCE), margin
    # the operator drives the load: the robot takes more from the hand than it gives
    assert np.all(np.asarray(stress_draws.energy_taken) > np.asarray(stress_draws.energy_given))


def test_on_the_stress_scenario_the_variable_admittance_does_not_oscillate(stress_draws):
    from jaxwbc.evaluate.run import EFFORT_BLOWUP, OSCILLATION_SECONDS

    fixed, variable = np.asarray(stress_draws.effort_impulse)
    assert np.all(variable < EFFORT_BLOWUP * fixed)
    assert np.all(np.asarray(stress_draws.oscillation_time)[1] <= OSCILLATION_SECONDS)


def test_after_the_impulse_the_variable_admittance_stops_the_load_sooner():
    from jaxwbc.sim import scenario as scenario_lib
    from jaxwbc.sim.loop import rollout

    scenario = scenario_lib.load("impulse")
    both = jax.tree.map(lambda *x: jnp.stack(x), PARAMS.fixed_admittance(), PARAMS)
    metrics, _ = jax.jit(jax.vmap(lambda p: rollout(scenario, p)))(both)
    fixed, variable = np.asarray(metrics.stopping_distance)
    assert variable < 0.9 * fixed


def test_under_the_collaborative_speed_box_the_shuttle_does_not_ring():
    """`jaxwbc run`'s default profile lowers the wheels' box to 0.6 m/s, below the
    shuttle operator's pace: the box binds on every leg. Scaled into the box along its
    direction (`problem.speed_limited_scale`) the motion keeps its steering and the
    oscillation index stays below its threshold throughout; clipped drive by drive, the
    arm steered instead and the same rollout rang (index 5.9 N, 0.79 s above 3 N here;
    17.6 N, 3.5 s on MJX)."""
    from jaxwbc.control.oscillation import DETECTION_THRESHOLD
    from jaxwbc.deploy.speed_profile import PROFILES
    from jaxwbc.sim import scenario as scenario_lib
    from jaxwbc.sim.loop import rollout

    params = PROFILES["collaborative"].params(PARAMS, ROBOT)
    scenario = scenario_lib.load("shuttle")
    metrics, log = jax.jit(lambda p: rollout(scenario, p))(params)
    box = float(params.motion.wheel_speed_max)
    assert np.abs(np.asarray(log.qdot)[:, :2]).max() >= 0.999 * box  # it binds
    assert float(metrics.oscillation_time) == 0.0
    assert float(metrics.oscillation_index_max) < DETECTION_THRESHOLD


def test_the_shipped_parameter_files_are_the_presets_they_stand_for():
    from pathlib import Path

    from jaxwbc import params_file

    folder = Path(__file__).parent.parent / "evaluations"
    twist = jaxwbc.Params.paper_twist()
    for name, expected in (("paper_twist", twist), ("paper_twist_fixed", twist.fixed_admittance())):
        read = params_file.read(folder / f"{name}.json")
        assert jax.tree.structure(read) == jax.tree.structure(expected)  # the same flags
        for leaf, reference in zip(jax.tree.leaves(read), jax.tree.leaves(expected), strict=True):
            np.testing.assert_allclose(np.asarray(leaf), np.asarray(reference), rtol=1e-12)
