"""The controller step: adaptation law, integration, passivity, safety in closed loop,
fault handling, configuration errors, and jit / vmap behaviour."""

from __future__ import annotations

import hypothesis.strategies as st
import jax
import jax.numpy as jnp
import numpy as np
import pytest
from defaults import DT, PARAMS
from defaults import ROBOT_UNLOADED as ROBOT
from hypothesis import HealthCheck, given, settings

import jaxwbc
from jaxwbc import ConfigError
from jaxwbc.control import admittance, controller, kinematics
from jaxwbc.control.tank import TankParams

# ROBOT is the unloaded one: the closed loops below give the controller the hand's wrench
# as the reading, a load with no inertia for the sensor (`jaxwbc.control.load`).
MAX_OBSTACLES = 2
STEPS = 2500  # every closed-loop safety test runs this long: one compile


def observation(wrench, base_pose, q_arm, obstacles, mask, time):
    return jaxwbc.Observation(
        wrench=wrench,
        base_pose=base_pose,
        q_arm=q_arm,
        obstacles=obstacles,
        obstacle_velocities=jnp.zeros_like(obstacles),
        obstacle_mask=mask,
        time=time,
    )


@jax.jit
def closed_loop(params, forces, obstacles, obstacle_mask, velocity0=None):
    """The controller on a perfect-tracking plant: q += dt qdot, base by exact unicycle.

    `forces` (T, 6) is the operator's wrench at the tool, world frame, step by step;
    `velocity0` the admittance velocity at the start (the load already moving).
    """
    base0 = jnp.zeros(3)
    q0 = ROBOT.q_home
    velocity0 = jnp.zeros(6) if velocity0 is None else velocity0
    obs0 = observation(forces[0], base0, q0, obstacles, obstacle_mask, 0.0)
    state0 = jaxwbc.init(params, ROBOT, obs0)._replace(velocity=velocity0)

    def body(carry, inputs):
        state, base, q = carry
        k, wrench = inputs
        obs = observation(wrench, base, q, obstacles, obstacle_mask, k * DT)
        command, state, info = jaxwbc.step(params, ROBOT, state, obs, DT)
        qdot = jnp.concatenate([command.wheel_speeds, command.joint_speeds])
        twist = kinematics.jacobian(ROBOT, base, q) @ qdot
        predicted = DT * wrench @ twist
        work_scale = DT * jnp.linalg.norm(wrench) * jnp.linalg.norm(twist)
        base = kinematics.integrate_base(ROBOT, base, command.wheel_speeds, DT)
        q = q + DT * command.joint_speeds
        p_tool, _ = kinematics.tool_pose(ROBOT, base, q)
        log = {
            "tank": info.tank_energy,
            "power": info.power,
            "predicted_work": predicted,
            "work_scale": work_scale,
            "clipped": info.tank_clipped,
            "energy_scale": info.energy_scale,
            "distance": info.distance,
            "h_outer": info.h_outer_cylinder,
            "h_inner": info.h_inner_cylinder,
            "q": q,
            "base": base,
            "wheels": command.wheel_speeds,
            "joints": command.joint_speeds,
            "fault": info.fault,
            "p_tool": p_tool,
        }
        return (state, base, q), log

    steps = jnp.arange(forces.shape[0])
    _, log = jax.lax.scan(body, (state0, base0, q0), (steps, forces))
    return log


def no_obstacles():
    return jnp.zeros((MAX_OBSTACLES, 3)), jnp.zeros((MAX_OBSTACLES,), bool)


def constant_force(force, steps):
    return jnp.tile(jnp.asarray(force, jnp.float64), (steps, 1))


# --- adaptation and integration ------------------------------------------------------


def test_adaptation_law_matches_hand_computed_values():
    # M_f = (4, 4, 4, 10, 10, 10), D_f = (20, 20, 20, 50, 50, 50), alpha_a = 10,
    # alpha_d = 20, beta = 0.5, eta = 0.2. The wrench is chosen so that the desired
    # acceleration (F - D_f xd) / M_f takes the values below.
    velocity = np.array([0.5, 0.5, 0.0, -1.0, 1.0, 1.0])
    desired = np.array([0.4, -0.25, 1.0, -3.0, 10.0, -20.0])
    mass_f = np.array([4.0, 4, 4, 10, 10, 10])
    damping_f = np.array([20.0, 20, 20, 50, 50, 50])
    force = mass_f * desired + damping_f * velocity
    adapted = admittance.adapt(PARAMS.admittance, jnp.asarray(velocity), jnp.asarray(force))
    expected_damping = [
        20 - 10 * 0.4,  # accelerating: 16
        20 + 20 * 0.25,  # decelerating: 25
        20 - 10 * 1.0,  # a push from rest counts as accelerating: 10
        50 - 10 * 3.0,  # accelerating (both negative): 20
        12.5,  # accelerating, 50 - 100 < damping_min: clamped
        200.0,  # decelerating, 50 + 400 > damping_max: clamped
    ]
    expected_mass = [
        4 * 16 / 20,  # 3.2
        (4 / 20) * (1 - 0.5 * (1 - np.exp(-0.2 * 5))) * 25,  # 3.42: below M_f, as printed
        4 * 10 / 20,  # 2
        10 * 20 / 50,  # 4
        2.5,  # 10 * (-50) / 50 < mass_min: clamped
        10.0 + 0.1 * (1 - np.exp(-100.0)),  # from the clamped D: 20 > M_f, bent to M_f + 1%
    ]
    np.testing.assert_allclose(adapted.damping, expected_damping, rtol=1e-14)
    np.testing.assert_allclose(adapted.mass, expected_mass, rtol=1e-14)
    np.testing.assert_array_equal(adapted.intention, [1, -1, 1, 1, 1, -1])


def test_integration_is_exact_for_constant_force_and_never_overshoots():
    mass, damping = jnp.array([4.0, 1.0, 0.01]), jnp.array([20.0, 5.0, 200.0])
    force, velocity = jnp.array([10.0, -3.0, 7.0]), jnp.array([0.0, 1.0, 0.0])
    dt, steps = 0.01, 50
    for _ in range(steps):
        new_velocity, acceleration = admittance.integrate(mass, damping, velocity, force, dt)
        np.testing.assert_allclose(acceleration, (new_velocity - velocity) / dt)
        velocity = new_velocity
        # dt D / M = 200 on the third axis: explicit Euler would diverge; this must not.
        assert np.all(np.abs(velocity) <= np.abs(force / damping) + 1.0)
    t = dt * steps
    steady = force / damping
    analytic = steady + (jnp.array([0.0, 1.0, 0.0]) - steady) * jnp.exp(-damping * t / mass)
    np.testing.assert_allclose(velocity, analytic, rtol=1e-12, atol=1e-15)


# --- passivity ---------------------------------------------------------------------------

PASSIVITY_STEPS = 300


def force_sequence(kind: str, magnitude: float, period: int, seed: int):
    """Adversarial operator wrenches: sign flips, spikes, pushes against the motion."""
    rng = np.random.default_rng(seed)
    t = np.arange(PASSIVITY_STEPS)
    direction = rng.normal(size=6) * np.array([1, 1, 0.3, 0.05, 0.05, 0.2])
    direction /= np.linalg.norm(direction[:3])
    if kind == "flip":
        scale = np.where((t // period) % 2 == 0, 1.0, -1.0)
    elif kind == "spike":
        scale = np.where(t % period == 0, 20.0, 0.1)
    elif kind == "oppose":  # push to get moving, then pull back hard
        scale = np.where(t < period, 1.0, -3.0)
    else:
        return jnp.asarray(rng.normal(size=(PASSIVITY_STEPS, 6)) * magnitude)
    return jnp.asarray(scale[:, None] * direction[None, :] * magnitude)


@settings(max_examples=25, deadline=None, suppress_health_check=[HealthCheck.too_slow])
@given(
    kind=st.sampled_from(["flip", "spike", "oppose", "random"]),
    magnitude=st.floats(1.0, 80.0),
    period=st.integers(5, 150),
    seed=st.integers(0, 2**16),
    alpha_a=st.floats(0.0, 20.0),
    alpha_d=st.floats(0.0, 60.0),
    beta=st.floats(0.05, 0.95),
    eta=st.floats(0.01, 2.0),
    tank_margin=st.floats(0.01, 5.0),
    initial_speed=st.floats(0.0, 0.8),
)
def test_tank_never_drops_below_eps_and_energy_balances(
    kind, magnitude, period, seed, alpha_a, alpha_d, beta, eta, tank_margin, initial_speed
):
    params = PARAMS.replace(
        alpha_a=jnp.asarray(alpha_a),
        alpha_d=jnp.asarray(alpha_d),
        beta=jnp.asarray(beta),
        eta=jnp.asarray(eta),
        tank_energy_init=PARAMS.tank.energy_min + tank_margin,
    ).validate()
    forces = force_sequence(kind, magnitude, period, seed)
    velocity0 = jnp.zeros(6).at[0].set(initial_speed)
    log = closed_loop(params, forces, *no_obstacles(), velocity0)
    tank = np.asarray(log["tank"])
    # The tank holds the measured work (the motion of step k, counted at step k + 1);
    # the row bounds the work it predicts, dt F . J qdot, to first order in dt. So the
    # floor holds up to what the prediction missed: the base's arc and J's change over
    # the step, second order in dt (relative to the work, of the order of omega dt).
    missed = DT * np.asarray(log["power"])[1:] - np.asarray(log["predicted_work"])[:-1]
    shortfall = np.sum(np.maximum(-missed, 0.0))
    assert shortfall <= 1e-2 * np.sum(np.asarray(log["work_scale"])) + 1e-9
    assert tank.min() >= float(params.tank.energy_min) - shortfall - 1e-9
    balance = float(params.tank.energy_init) + np.cumsum(
        DT * np.asarray(log["power"]) - np.asarray(log["clipped"])
    )
    np.testing.assert_allclose(tank, balance, rtol=0, atol=1e-9)
    assert np.all(np.asarray(log["fault"]) == 0)


def test_tank_row_binds_when_the_operator_pulls_against_the_motion():
    """The load moves at 0.5 m/s and the operator pulls back at 40 N: the admittance
    would return energy faster than the near-empty tank holds; the row must bind."""
    params = PARAMS.replace(tank_energy_init=jnp.asarray(0.6))
    forces = constant_force([-40.0, 0.0, 0.0, 0, 0, 0], PASSIVITY_STEPS)
    log = closed_loop(params, forces, *no_obstacles(), jnp.zeros(6).at[0].set(0.5))
    tank = np.asarray(log["tank"])
    # the floor up to what the row's first-order prediction missed (see above)
    missed = DT * np.asarray(log["power"])[1:] - np.asarray(log["predicted_work"])[:-1]
    shortfall = np.sum(np.maximum(-missed, 0.0))
    assert tank.min() >= float(params.tank.energy_min) - shortfall - 1e-9
    assert tank.min() <= float(params.tank.energy_min) + 1e-6  # the row was active
    # at the floor the tank scales the admittance's own velocity (no period-2 loop)
    assert np.asarray(log["energy_scale"]).min() < 1.0


# --- safety in closed loop -----------------------------------------------------------


def test_plank_pushed_towards_an_obstacle_keeps_the_safety_distance():
    # The plank points along +x from the tool at (0.95, 0, 1.0) to x = 3.45; the
    # operator pushes it forward past an obstacle 0.28 m beside its axis (0.18 m from
    # its surface), as in the paper's corridor: the arm must lift or swing it clear.
    obstacles = jnp.array([[4.2, 0.28, 1.0], [0.0, 0.0, 0.0]])
    mask = jnp.array([True, False])
    log = closed_loop(PARAMS, constant_force([15.0, 0.0, 0.0, 0, 0, 0], STEPS), obstacles, mask)
    distance = np.asarray(log["distance"])[:, 0]
    assert distance.min() >= float(PARAMS.barriers.safety_distance) - 1e-3
    assert distance.min() <= float(PARAMS.barriers.safety_distance) + 0.05  # it got there
    # ...and without the barrier the same push goes through the safety distance.
    unsafe = PARAMS.replace(enable_safety=False)
    free = np.asarray(
        closed_loop(unsafe, constant_force([15.0, 0, 0, 0, 0, 0], STEPS), obstacles, mask)[
            "distance"
        ]
    )
    assert free[:, 0].min() < float(PARAMS.barriers.safety_distance) - 0.05


def test_tool_stops_at_the_outer_cylinder_while_the_base_keeps_moving():
    # A 40 N push asks for 2 m/s, more than the base's 1.5 m/s: the arm reaches out.
    log = closed_loop(PARAMS, constant_force([40.0, 0.0, 0.0, 0, 0, 0], STEPS), *no_obstacles())
    outer = float(PARAMS.barriers.outer_radius)
    radius = np.sqrt(outer**2 - np.asarray(log["h_outer"]))  # d1, tool from arm axis
    assert radius.max() <= outer + 1e-3
    reached = np.flatnonzero(radius > outer - 0.01)
    assert reached.size > 0, "the tool never reached R2"
    after = slice(reached[0], None)
    assert radius[after].min() >= outer - 0.02  # it stays at the boundary: arm halted
    wheels = np.abs(np.asarray(log["wheels"])[after])
    assert wheels.min() > 1.0  # while the base keeps carrying the load (rad/s)
    base_x = np.asarray(log["base"])[:, 0]
    assert base_x[-1] - base_x[reached[0]] > 1.0


def test_joint_limits_hold():
    q_home = np.asarray(ROBOT.q_home)
    # Tight limits around home on the shoulder and elbow; the push drives both.
    q_max = np.asarray(PARAMS.barriers.joint_position_max).copy()
    q_min = np.asarray(PARAMS.barriers.joint_position_min).copy()
    q_max[1], q_min[2] = q_home[1] + 0.05, q_home[2] - 0.05
    params = PARAMS.replace(
        joint_position_max=jnp.asarray(q_max), joint_position_min=jnp.asarray(q_min)
    ).validate()
    log = closed_loop(params, constant_force([30.0, 0.0, 10.0, 0, 0, 0], STEPS), *no_obstacles())
    q = np.asarray(log["q"])
    assert np.all(q <= q_max + 1e-3) and np.all(q >= q_min - 1e-3)
    assert q[:, 1].max() >= q_max[1] - 0.01 or q[:, 2].min() <= q_min[2] + 0.01


# every barrier off and a full tank: the QP is left with its cost and its speed box
UNCONSTRAINED = PARAMS.replace(
    enable_safety=False, enable_inner_cylinder=False, enable_outer_cylinder=False,
    enable_joint_limits=False, tank_energy_init=jnp.asarray(1e6),
    tank_energy_max=jnp.asarray(1e6),
)  # fmt: skip


def test_with_every_barrier_off_and_a_full_tank_the_qp_does_nothing():
    params = UNCONSTRAINED
    rng = np.random.default_rng(11)
    for _ in range(5):
        base = jnp.asarray(rng.uniform(-1, 1, 3))
        q_arm = ROBOT.q_home + jnp.asarray(rng.uniform(-0.3, 0.3, 6))
        obs = jaxwbc.Observation.create(rng.normal(size=6) * 5, base, q_arm, dtype=jnp.float64)
        state = jaxwbc.init(params, ROBOT, obs)
        state = state._replace(velocity=jnp.asarray(rng.normal(size=6) * 0.1))
        command, _, info = jax.jit(jaxwbc.step)(params, ROBOT, state, obs, DT)
        qdot = np.concatenate([command.wheel_speeds, command.joint_speeds])
        J = np.asarray(kinematics.jacobian(ROBOT, base, q_arm))
        # min ||qdot||_W s.t. J qdot = xd_a (W = I would be the paper's plain J^+).
        scale = 1 / np.sqrt(np.asarray(params.motion.qdot_weight))
        expected = scale * (np.linalg.pinv(J * scale) @ np.asarray(info.admittance_velocity))
        np.testing.assert_allclose(qdot, expected, atol=1e-10)
        assert int(info.fault) == 0


def test_a_binding_speed_bound_slows_the_motion_along_its_own_direction():
    """The admittance turns while driving on (0.5 m/s, 0.4 rad/s) with the wheels bound
    to 3 rad/s: the command is the unbounded one, W-pinv J xd_a computed here, scaled as
    a whole into the box, so the steering survives (clipping the binding wheel alone
    would cut it), and the admittance keeps the scaled velocity: its kinetic energy
    1/2 xd^T M xd can only fall (the passivity of the scaling)."""
    free = UNCONSTRAINED
    bound = free.replace(wheel_speed_max=jnp.asarray(3.0))
    base, q_arm = jnp.zeros(3), ROBOT.q_home
    obs = jaxwbc.Observation.create([10.0, 0, 0, 0, 0, 2.0], base, q_arm, dtype=jnp.float64)
    step = jax.jit(jaxwbc.step)
    results = {}
    for name, params in (("free", free), ("bound", bound)):
        state = jaxwbc.init(params, ROBOT, obs)
        state = state._replace(velocity=jnp.asarray([0.5, 0, 0, 0, 0, 0.4]))
        results[name] = step(params, ROBOT, state, obs, DT)
    _, free_state, free_info = results["free"]
    command, bound_state, bound_info = results["bound"]
    J = np.asarray(kinematics.jacobian(ROBOT, base, q_arm))
    scale = 1 / np.sqrt(np.asarray(PARAMS.motion.qdot_weight))
    unbounded = scale * (np.linalg.pinv(J * scale) @ np.asarray(free_info.admittance_velocity))
    assert float(free_info.speed_scale) == 1.0
    box = np.concatenate([[3.0, 3.0], np.asarray(PARAMS.motion.joint_speed_max)])
    s = 1.0 / np.max(np.abs(unbounded) / box)
    assert s < 0.5  # the bound binds, and the wheels differ: the base steers
    assert abs(unbounded[1] - unbounded[0]) > 0.1 * abs(unbounded[0])
    qdot = np.concatenate([command.wheel_speeds, command.joint_speeds])
    np.testing.assert_allclose(qdot, s * unbounded, atol=1e-9)
    assert np.all(np.abs(qdot) <= box + 1e-9)
    np.testing.assert_allclose(float(bound_info.speed_scale), s, rtol=1e-12)
    np.testing.assert_allclose(bound_state.velocity, s * free_state.velocity, atol=1e-12)

    def kinetic(state):
        return 0.5 * float(np.sum(np.asarray(state.mass) * np.asarray(state.velocity) ** 2))

    np.testing.assert_allclose(kinetic(bound_state), s**2 * kinetic(free_state), rtol=1e-9)
    assert int(bound_info.fault) == 0


# --- faults and configuration --------------------------------------------------------


def test_nan_wrench_gives_zero_command_and_fault_then_recovers():
    step = jax.jit(jaxwbc.step)
    obs = jaxwbc.Observation.create([10.0, 2.0, 0, 0, 0, 0], [0, 0, 0], ROBOT.q_home)
    state = jaxwbc.init(PARAMS, ROBOT, obs)
    for _ in range(5):
        _, state, _ = step(PARAMS, ROBOT, state, obs, DT)
    bad = obs._replace(wrench=obs.wrench.at[1].set(jnp.nan))
    command, after_bad, info = step(PARAMS, ROBOT, state, bad, DT)
    assert int(info.fault) == controller.FAULT_NON_FINITE_OBSERVATION
    assert np.all(np.asarray(command.wheel_speeds) == 0) and np.all(
        np.asarray(command.joint_speeds) == 0
    )
    for name in ("velocity", "acceleration", "mass", "damping", "tank_energy"):
        np.testing.assert_array_equal(getattr(after_bad, name), getattr(state, name))
    for leaf in jax.tree.leaves(info):
        assert np.all(np.isfinite(np.asarray(leaf)))
    # The next finite reading continues as if the bad one had not been there, except
    # that the base was told to stand still (qdot = 0) for one period.
    command_next, _, info_next = step(PARAMS, ROBOT, after_bad, obs, DT)
    command_ref, _, _ = step(PARAMS, ROBOT, state._replace(qdot=jnp.zeros(8)), obs, DT)
    assert int(info_next.fault) == 0
    np.testing.assert_allclose(command_next.joint_speeds, command_ref.joint_speeds, atol=1e-12)
    assert np.abs(np.asarray(command_next.joint_speeds)).max() > 1e-3


@pytest.mark.parametrize(
    ("overrides", "field"),
    [
        ({"beta": 1.2}, "beta"),
        ({"beta": 0.0}, "beta"),
        ({"inner_radius": 1.2, "outer_radius": 1.1}, "outer_radius"),
        ({"mass_default": [-4.0] * 6}, "mass_default"),
        ({"tank_energy_min": 5.0, "tank_energy_init": 5.0}, "tank_energy_init"),
        ({"eta": 0.0}, "eta"),
        ({"alpha_d": -1.0}, "alpha_d"),
        ({"damping_min": [0.0] * 6}, "damping_min"),
        ({"qdot_weight": [1.0] * 6}, "qdot_weight"),
        ({"wheel_speed_max": float("nan")}, "wheel_speed_max"),
        ({"no_such_gain": 1.0}, "no_such_gain"),
    ],
)
def test_bad_configuration_names_the_field(overrides, field):
    with pytest.raises(ConfigError, match=f"Params.{field}"):
        jaxwbc.Params.default(**overrides)


def test_validation_checks_every_setting_of_a_batch():
    batch = jax.tree.map(lambda x: jnp.stack([x, x]), PARAMS)
    batch = batch.replace(beta=jnp.array([0.5, 1.5]))
    with pytest.raises(ConfigError, match=r"Params\.beta=1\.5"):
        batch.validate()


# --- transformations ---------------------------------------------------------------------


def test_jit_vmap_plain_agree_over_a_batch_of_params_without_recompiling():
    obs = jaxwbc.Observation.create(
        [12.0, -4.0, 1.0, 0.5, 0.2, 2.0], [0.3, -0.2, 0.4], ROBOT.q_home,
        obstacles=[[2.0, 0.6, 1.0]], max_obstacles=MAX_OBSTACLES,
    )  # fmt: skip
    alphas = [0.0, 2.0, 4.0]
    batch = jax.tree.map(lambda *x: jnp.stack(x), *[
        PARAMS.replace(alpha_a=jnp.asarray(a), beta=jnp.asarray(0.2 + a / 10))
        for a in alphas
    ])  # fmt: skip

    def two_steps(params):
        state = jaxwbc.init(params, ROBOT, obs)
        state = state._replace(velocity=jnp.array([0.1, 0.0, 0.0, 0.0, 0.0, 0.05]))
        _, state, _ = jaxwbc.step(params, ROBOT, state, obs, DT)
        command, state, info = jaxwbc.step(params, ROBOT, state, obs, DT)
        return command, info.damping

    batched = jax.jit(jax.vmap(two_steps))(batch)
    compiled = jax.jit(two_steps)
    for i in range(len(alphas)):
        params = jax.tree.map(lambda x, i=i: x[i], batch)
        jitted = compiled(params)
        row = jax.tree.map(lambda x, i=i: x[i], batched)
        for a, b in zip(jax.tree.leaves(jitted), jax.tree.leaves(row), strict=True):
            np.testing.assert_allclose(b, a, atol=1e-12)
    # Eager execution dispatches (and compiles) every operation: one step is enough.
    state = jaxwbc.init(PARAMS, ROBOT, obs)
    plain = jaxwbc.step(PARAMS, ROBOT, state, obs, DT)
    jitted = jax.jit(jaxwbc.step)(PARAMS, ROBOT, state, obs, DT)
    for a, b in zip(jax.tree.leaves(plain), jax.tree.leaves(jitted), strict=True):
        np.testing.assert_allclose(a, b, atol=1e-12)
    assert compiled._cache_size() == 1
    # The gains do act: a larger alpha_a lowers the damping of the pushed axis more.
    damping = np.asarray(batched[1])[:, 0]
    assert damping[0] > damping[1] > damping[2]


# --- parameter groups ------------------------------------------------------------------


def test_flat_dotted_and_nested_names_reach_the_same_field():
    by_flat = jaxwbc.Params.default(alpha_a=3.0, tank_energy_min=0.25)
    by_dotted = jaxwbc.Params.default(**{"admittance.alpha_a": 3.0, "tank.energy_min": 0.25})
    for params in (by_flat, by_dotted):
        assert float(params.admittance.alpha_a) == 3.0
        assert float(params.tank.energy_min) == 0.25
        assert float(params.get("tank_energy_min")) == 0.25
    assert jax.tree.all(jax.tree.map(lambda a, b: bool(jnp.all(a == b)), by_flat, by_dotted))
    changed = PARAMS.replace(inner_radius=0.5, **{"barriers.enable_safety": False})
    assert float(changed.barriers.inner_radius) == 0.5 and changed.barriers.enable_safety is False
    assert float(PARAMS.barriers.inner_radius) == 0.35  # replace copies


def test_each_group_declares_its_fields_once_and_validates_on_its_own():
    names = jaxwbc.Params.names()
    declared = [
        f"{group.prefix}{field}"
        for group in jaxwbc.Params.GROUPS.values()
        for field in (*group.declarations(), *group.flags())
    ]
    assert len(declared) == len(set(declared)) == len(names)  # flat names are unique
    for group in jaxwbc.Params.GROUPS.values():
        default = group.default(jnp.float64)
        for field, declaration in group.declarations().items():
            assert np.shape(getattr(default, field)) == declaration.shape, field
    with pytest.raises(ConfigError, match=r"TankParams\.energy_init=0\.1: must be > energy_min"):
        TankParams.default(energy_init=0.1)


@pytest.mark.parametrize(
    ("arguments", "field"),
    [
        (([1.0, 2.0, 3.0], [0, 0, 0], "home"), "Observation.wrench"),
        ((np.zeros(6), [0, 0], "home"), "Observation.base_pose"),
        ((np.zeros(6), [0, 0, 0], "short"), "Observation.q_arm"),
        ((np.zeros(6), [0, 0, 0], "home", [[1.0, 2.0]]), "Observation.obstacles"),
        ((np.zeros(6), [0, 0, 0], "home", [[1.0, 2.0, 3.0]], [[0.0, 0.0]]),
         "Observation.obstacle_velocities"),
        ((np.zeros(6), [0, 0, 0], "home", None, None, None, [0.0, 1.0]), "Observation.time"),
        ((np.zeros(6), "abc", "home"), "Observation.base_pose"),
    ],
)  # fmt: skip
def test_observation_create_checks_every_shape(arguments, field):
    q_home = np.asarray(ROBOT.q_home)
    q = {"home": q_home, "short": q_home[:4]}
    arguments = tuple(q.get(a, a) if isinstance(a, str) and a in q else a for a in arguments)
    with pytest.raises(ConfigError, match=field):
        jaxwbc.Observation.create(*arguments)


def test_the_vector_law_uses_one_intention_and_the_vector_magnitude():
    params = PARAMS.replace(adaptation="vector").validate()
    velocity = np.array([0.2, -0.1, 0.0, 0.0, 0.0, 0.05])
    force = np.array([12.0, 3.0, -1.0, 0.5, 0.0, -2.0])
    adapted = admittance.adapt(params.admittance, jnp.asarray(velocity), jnp.asarray(force))
    mass_f = np.asarray(PARAMS.admittance.mass_default)
    damping_f = np.asarray(PARAMS.admittance.damping_default)
    xdd = (force - damping_f * velocity) / mass_f
    magnitude = np.linalg.norm(xdd)
    accelerating = xdd @ velocity >= 0
    assert accelerating  # this push speeds the task vector up as a whole
    expected = np.clip(damping_f - float(PARAMS.admittance.alpha_a) * magnitude,
                       PARAMS.admittance.damping_min, PARAMS.admittance.damping_max)  # fmt: skip
    np.testing.assert_allclose(adapted.damping, expected, rtol=1e-12)
    np.testing.assert_array_equal(adapted.intention, np.ones(6))
    # per axis, the y axis (xdd_y xd_y < 0) would be decelerating instead
    per_axis = admittance.adapt(PARAMS.admittance, jnp.asarray(velocity), jnp.asarray(force))
    assert int(per_axis.intention[1]) == admittance.DECELERATING


def test_the_paper_preset_is_the_papers_reading():
    paper = jaxwbc.Params.paper()
    np.testing.assert_array_equal(paper.motion.qdot_weight, np.ones(8))
    assert paper.barriers.safety_arm_only is True and paper.admittance.adaptation == "vector"
    assert float(paper.admittance.alpha_a) == float(PARAMS.admittance.alpha_a)
