"""Gradient tuning: the loss's gradient against central finite differences, valid
settings by construction, and resuming an interrupted tuning to the same result."""

from __future__ import annotations

import csv
import dataclasses
import functools
import math

import jax
import jax.numpy as jnp
import numpy as np
import pytest

from jaxwbc import ConfigError
from jaxwbc.sweep import tune as tune_lib
from jaxwbc.sweep import tune_run

# One small gradient population shared by the tests of the tuning (one compile of its
# update and of its held-out loss per process, since `_compiled` caches by spec).
SPEC = tune_lib.TuneSpec.from_dict(
    {"scenario": "straight", "duration": 0.6, "steps": 3, "randomisations": 2,
     "population": 3, "seed": 2, "selection_draws": 2, "held_out": 3, "method": "gradient",
     "tune": ["alpha_a", "alpha_d", "beta", "eta"], "loss": {"effort_impulse": 0.1}}
)  # fmt: skip

GAINS = ("alpha_a", "alpha_d", "beta", "eta")
SHORT_CARRY = """
name = "short"
duration = 1.6
[operator]
waypoints = [[4.05, 0.0]]
pauses = [0.6]
speed = 0.6
start_delay = 0.1
"""


def _gradient_and_value(loss, at):
    """(the gradient at `at`, the loss as a function): one compile for both, the values
    of the differences from the same program as the gradient's (a rollout's compile
    costs far more than running it twice)."""
    both = jax.jit(jax.value_and_grad(loss))
    return np.asarray(both(at)[1]), lambda x: both(x)[0]


def assert_gradient_matches_central_differences(loss_of_gains, gains) -> None:
    """jax.grad against central differences (step 1e-4 relative), gain by gain."""
    gradient, value = _gradient_and_value(loss_of_gains, gains)
    for i, name in enumerate(GAINS):
        h = 1e-4 * max(1.0, float(gains[i]))
        step = jnp.zeros(len(gains)).at[i].set(h)
        central = (float(value(gains + step)) - float(value(gains - step))) / (2 * h)
        assert abs(gradient[i]) > 1e-6, (name, gradient)  # the gain does act on the loss
        np.testing.assert_allclose(gradient[i], central, rtol=1e-3, err_msg=name)


def test_loss_gradient_matches_central_differences_for_every_gain():
    from jaxwbc import Params

    base = Params.default()
    keys = tune_lib._keys(SPEC, 0, 0, SPEC.randomisations)

    def loss_of_gains(gains):  # effort + tracking, directly in the gains
        params = base.replace(**{n: gains[i] for i, n in enumerate(GAINS)})
        losses, _ = jax.vmap(lambda key: _one(params, key))(keys)
        return jnp.mean(losses)

    from jaxwbc.sim import loop
    from jaxwbc.sim import scenario as scenario_lib
    from jaxwbc.sim.plants import make_plant

    # A short push and stop, so that both intentions (and so all four gains) occur.
    scenario = scenario_lib.loads(SHORT_CARRY)
    plant = make_plant("kinematic")

    def _one(params, key):
        metrics = loop.rollout(scenario, params, plant, key, checkpoint=True)[0]
        return metrics.effort_mean + 10.0 * metrics.tracking_error_rms, None

    # A setting where the intention switch does not flip inside the difference step.
    gains = jnp.array([6.0, 15.0, 0.4, 0.3])
    assert_gradient_matches_central_differences(loss_of_gains, gains)


def test_reparameterisation_round_trips_and_keeps_every_setting_valid():
    """Every coordinate of the full space: z of the defaults maps back to them, and any z
    at all is a valid setting (beta in (0, 1), clamps on the right side of M_f and D_f,
    R1 < R2, W > 0)."""
    spec = tune_lib.TuneSpec.from_dict({"tune": list(tune_lib.TUNABLE)})
    assert len(spec.tune) >= 12
    from jaxwbc import Params

    base = Params.default()
    z = tune_lib.to_unconstrained(spec, base)
    back = tune_lib.from_unconstrained(spec, jnp.asarray(z), base)
    for field in ("alpha_a", "beta", "smoothing", "mass_min", "damping_max", "qdot_weight",
                  "inner_radius", "outer_radius", "gain_safety", "load_mass_floor"):  # fmt: skip
        np.testing.assert_allclose(back.get(field), base.get(field), rtol=1e-12, err_msg=field)
    for z in np.random.default_rng(0).normal(scale=8.0, size=(50, len(spec.tune))):
        params = tune_lib.from_unconstrained(spec, jnp.asarray(z), base)
        params.validate()  # raises on any field out of its range
        assert float(params.get("outer_radius")) > float(params.get("inner_radius"))
        wheels = np.asarray(params.get("qdot_weight"))[:2]
        assert np.all(wheels == wheels[0])  # the wheel block moves as one coordinate
    low, high = tune_lib.start_box(spec)
    unit = np.random.default_rng(1).uniform(size=(20, len(spec.tune)))
    for point, z in zip(low + unit * (high - low), tune_lib.values_to_unconstrained(
            spec, low + unit * (high - low)), strict=True):  # fmt: skip
        params = tune_lib.from_unconstrained(spec, jnp.asarray(z), base).validate()
        for i, name in enumerate(spec.tune):
            expected = point[i]
            if name == "outer_radius":  # kept 5 cm outside R1
                expected = max(expected, point[spec.tune.index("inner_radius")] + 0.05)
            np.testing.assert_allclose(tune_lib.coordinate_value(name, params), expected,
                                       rtol=1e-9, err_msg=name)  # fmt: skip


def test_the_robust_loss_is_the_mean_plus_the_cvar_of_the_worst_share():
    """Against a plain-Python CVaR (sorted by hand) for shares that round up and down,
    and its gradient: 1/n on every draw plus w/k on the worst k."""
    rng = np.random.default_rng(3)
    for n, share, weight in ((10, 0.1, 1.0), (6, 0.1, 2.0), (20, 0.25, 0.5), (7, 1.0, 1.0)):
        spec = tune_lib.TuneSpec.from_dict({"weights": {"cvar": weight, "cvar_share": share}})
        losses = rng.normal(size=n) ** 2
        k = max(1, math.ceil(share * n - 1e-9))
        worst = sorted(losses.tolist(), reverse=True)[:k]
        expected = sum(losses) / n + weight * sum(worst) / k
        np.testing.assert_allclose(float(tune_lib.robust_loss(spec, jnp.asarray(losses))),
                                   expected, rtol=1e-12)  # fmt: skip
        gradient = np.asarray(jax.grad(functools.partial(tune_lib.robust_loss, spec))(losses))
        expected_gradient = np.full(n, 1 / n)
        expected_gradient[np.argsort(losses)[n - k :]] += weight / k
        np.testing.assert_allclose(gradient, expected_gradient, rtol=1e-12)


def test_a_loss_over_two_plants_is_the_robust_loss_of_both_plants_runs(monkeypatch):
    """Every draw runs on each plant: the two-plant loss's runs are the single-plant
    losses' runs, plant after plant, and its value the robust loss of all of them (so
    a setting that rings on one plant only is caught). The second plant stands in for
    MJX (compiling MJX here would cost minutes): the kinematic plant with a sensor that
    reads 1.5 times the force."""
    from jaxwbc import Params
    from jaxwbc.sim import plants as plant_lib

    @jax.tree_util.register_pytree_node_class
    class StrongSensor:
        def __init__(self, inner):
            self.inner, self.robot = inner, inner.robot

        def tree_flatten(self):
            return (self.inner,), None

        @classmethod
        def tree_unflatten(cls, _, children):
            return cls(*children)

        def __getattr__(self, name):  # init, observe, step: the kinematic plant's
            return getattr(self.inner, name)

        def wrench(self, state, sense, hand_force):
            return 1.5 * self.inner.wrench(state, sense, hand_force)

    make_plant = plant_lib.make_plant
    monkeypatch.setattr(  # where the tuning looks it up
        tune_lib,
        "make_plant",
        lambda name: (
            make_plant(name) if name == "kinematic" else StrongSensor(make_plant("kinematic"))
        ),
    )
    both = tune_lib.TuneSpec.from_dict(
        {
            "scenario": "straight",
            "duration": SPEC.duration,
            "randomisations": 2,
            "plant": ["kinematic", "mjx"],
        }
    )
    assert isinstance(tune_lib._simulations(both)[1][1], StrongSensor)  # not MJX
    keys = tune_lib._keys(both, tune_lib.TRAIN, 0, both.randomisations)
    params = Params.default().replace(alpha_a=7.0)
    value, (losses, metrics) = jax.jit(tune_lib.make_loss(both)[1])(params, keys)
    alone = [jax.jit(tune_lib.make_loss(dataclasses.replace(both, plants=(name,)))[1])(params, keys)
             for name in both.plants]  # fmt: skip
    expected = np.concatenate([np.asarray(one[1][0]) for one in alone])
    np.testing.assert_allclose(np.asarray(losses), expected, rtol=1e-9)
    assert not np.allclose(expected[:2], expected[2:])  # the plants do differ
    np.testing.assert_allclose(float(value), float(tune_lib.robust_loss(both, expected)),
                               rtol=1e-12)  # fmt: skip
    assert np.asarray(metrics.effort_mean).shape == (4,)
    assert tune_lib._runs_on(both.plants) == "kinematic and mjx plants"


def test_full_space_gradient_matches_central_differences():
    """The clamps, W blocks and the lag through `from_unconstrained`: d loss / d z against
    central differences on the short carry."""
    from jaxwbc.sim import loop
    from jaxwbc.sim import scenario as scenario_lib
    from jaxwbc.sim.plants import make_plant

    spec = tune_lib.TuneSpec.from_dict({"tune": ["mass_min", "damping_max", "wheel_weight",
                                        "joint_weight", "smoothing"]})  # fmt: skip
    from jaxwbc import Params

    base = Params.default(alpha_a=6.0, alpha_d=15.0, beta=0.4, eta=0.3)
    scenario = scenario_lib.loads(SHORT_CARRY)
    plant = make_plant("kinematic")

    def loss_of_z(z):
        params = tune_lib.from_unconstrained(spec, z, base)
        metrics = loop.rollout(scenario, params, plant, checkpoint=True)[0]
        return metrics.effort_impulse + 10.0 * metrics.tracking_error_rms

    z0 = jnp.asarray(tune_lib.values_to_unconstrained(spec, np.array([0.4, 3.0, 0.004, 1.2,
                                                                     0.02])))  # fmt: skip
    gradient, value = _gradient_and_value(loss_of_z, z0)
    for i, name in enumerate(spec.tune):
        h = 1e-4
        step = jnp.zeros(len(z0)).at[i].set(h)
        central = (float(value(z0 + step)) - float(value(z0 - step))) / (2 * h)
        np.testing.assert_allclose(gradient[i], central, rtol=2e-3, atol=1e-6, err_msg=name)
    assert np.count_nonzero(np.abs(gradient) > 1e-6) >= 3  # the coordinates do act


@pytest.mark.parametrize(
    ("data", "key"),
    [({"tune": ["mass_default"]}, "tune"), ({"tune": []}, "tune"), ({"steps": 0}, "steps"),
     ({"weights": {"cvar_share": 0.0}}, "weights.cvar_share"), ({"clip_norm": 0}, "clip_norm"),
     ({"schedule": "step"}, "schedule"), ({"divergence": 1.0}, "divergence"),
     ({"method": "lbfgs"}, "method"), ({"budget": -1.0}, "budget"),
     ({"tune": ["beta"], "start": {"beta": {"low": 0.5, "high": 1.5}}}, "start.beta"),
     ({"weights": {"comfort": 1.0}}, "weights.comfort"), ({"optimizer": "lbfgs"}, "optimizer"),
     ({"learning_rate": -1.0}, "learning_rate"), ({"colour": 1}, "colour"),
     ({"plant": "pybullet"}, "plant"), ({"plant": []}, "plant"),
     ({"plant": ["mjx", "mjx"]}, "plant"), ({"sensor_delay": -0.002}, "sensor_delay"),
     ({"sensor_delay": []}, "sensor_delay"), ({"sensor_delay": [0.0, 0.0]}, "sensor_delay"),
     ({"sensor_delay": "4 ms"}, "sensor_delay")],
)  # fmt: skip
def test_bad_tuning_specs_name_the_key(data, key):
    with pytest.raises(ConfigError, match=key):
        tune_lib.TuneSpec.from_dict(data)


def test_an_interrupted_tuning_resumes_to_the_same_gains(tmp_path, monkeypatch, swept):
    whole = tune_run.tune(SPEC, tmp_path / "whole", sweep=swept, progress=False)
    assert whole["loss"][-1] < whole["loss"][0]  # it does descend
    saves = []
    original = tune_lib._save_checkpoint

    def dying_save(*args):
        original(*args)
        saves.append(1)
        if len(saves) == 2:
            raise KeyboardInterrupt

    monkeypatch.setattr(tune_lib, "_save_checkpoint", dying_save)
    with pytest.raises(KeyboardInterrupt):
        tune_run.tune(SPEC, tmp_path / "cut", progress=False)
    monkeypatch.setattr(tune_lib, "_save_checkpoint", original)
    resumed = tune_run.tune(SPEC, tmp_path / "cut", resume=True, progress=False)
    np.testing.assert_allclose(resumed["loss"], whole["loss"], rtol=1e-12)
    for name in SPEC.tune:
        np.testing.assert_allclose(resumed["tuned"][name], whole["tuned"][name], rtol=1e-12)
    assert set(whole["held_out"]) == {"defaults", "best_sweep", "tuned"}
    assert whole["best_sweep"] == tune_lib.best_sweep(SPEC, swept)[1]
    assert (tmp_path / "whole" / "tuned_params.json").exists()


def test_the_shipped_tuning_specs_load_and_the_example_sweep_matches_its_runs():
    from pathlib import Path

    from jaxwbc.sweep import spec as spec_lib

    sweeps = Path(__file__).resolve().parents[1] / "sweeps"
    spec = tune_lib.TuneSpec.load(sweeps / "tune_effort.toml")
    assert spec.tune == GAINS and spec.steps == 30 and dict(spec.weights)["tracking"] == 10.0
    shuttle = tune_lib.TuneSpec.load(sweeps / "tune_shuttle.toml")
    sweep = spec_lib.SweepSpec.load(sweeps / "tune_shuttle_sweep.toml")
    ours = tune_lib._runs(shuttle.scenario, shuttle.duration, shuttle.plants)
    assert tune_lib._runs(sweep.scenario, sweep.duration, sweep.plant) == ours
    assert tuple(axis.field for axis in sweep.axes) == shuttle.tune and not sweep.fixed


GOAL_CARRY = SHORT_CARRY.replace("[operator]", '[operator]\nmodel = "goal_directed"').replace(
    "duration = 1.6", "duration = 2.0"
)


def test_the_evaluation_loss_gradient_matches_central_differences():
    """effort impulse + braking impulse + positive work under the goal-directed operator:
    the terms a population tuning uses, through its delay line and re-planning."""
    from jaxwbc import Params
    from jaxwbc.sim import loop
    from jaxwbc.sim import scenario as scenario_lib
    from jaxwbc.sim.plants import make_plant

    scenario = scenario_lib.loads(GOAL_CARRY)
    plant = make_plant("kinematic")
    base = Params.default()

    def loss_of_gains(gains):
        params = base.replace(**{n: gains[i] for i, n in enumerate(GAINS)})
        metrics = loop.rollout(scenario, params, plant, checkpoint=True)[0]
        return metrics.effort_impulse + 0.5 * metrics.braking_impulse + 0.1 * metrics.positive_work

    gains = jnp.array([6.0, 15.0, 0.4, 0.3])
    assert_gradient_matches_central_differences(loss_of_gains, gains)


def test_a_population_descends_each_start_on_its_own():
    from jaxwbc import Params

    spec = SPEC
    base = Params.default()
    starts = tune_lib.population_starts(spec, base)
    assert starts.shape == (3, 4) and len({tuple(s) for s in starts.tolist()}) == 3
    for z in starts:  # every start is a valid setting inside its ranges
        params = tune_lib.from_unconstrained(spec, jnp.asarray(z), base).validate()
        for name, low, high in spec.start:
            assert low - 1e-9 <= tune_lib.coordinate_value(name, params) <= high + 1e-9
    loss_fn, _, update, optimizer, _ = tune_lib._compiled(spec)
    keys = tune_lib._keys(spec, 0, 0, spec.randomisations)
    z = jnp.asarray(starts)
    state = jax.vmap(optimizer.init)(z)
    z_after, _, values = update(z, state, keys)
    for i in range(3):  # the batched step's loss is each start's own loss
        alone, _ = jax.jit(loss_fn)(z[i], keys)
        np.testing.assert_allclose(values[i], alone, rtol=1e-10)
    # the starts share one gradient pass: moving one start leaves the others' steps
    # unchanged to the bit
    moved = z.at[2].add(1.0)
    z_moved, _, values_moved = update(moved, state, keys)
    assert values_moved[2] != values[2] and (z_moved[2] != z_after[2] + 1.0).any()
    np.testing.assert_array_equal(np.asarray(z_moved[:2]), np.asarray(z_after[:2]))
    np.testing.assert_array_equal(np.asarray(values_moved[:2]), np.asarray(values[:2]))
    with pytest.raises(ConfigError, match=r"loss\.comfort"):
        tune_lib.TuneSpec.from_dict({"loss": {"comfort": 1.0}})
    with pytest.raises(ConfigError, match=r"start\.beta\.high"):
        tune_lib.TuneSpec.from_dict({"population": 4, "start": {"beta": {"low": 0.5, "high": 0.2}}})


_SPLIT_CHILD = """
import json, sys
from jaxwbc import runtime
runtime.configure(host_device_count=2)
import jax, jax.numpy as jnp, numpy as np
jax.config.update("jax_enable_x64", True)
from jaxwbc.sweep import tune as tune_lib
spec = tune_lib.TuneSpec.from_dict(json.loads(sys.argv[1]))
out = {}
for way, devices in (("split", None), ("one", tuple(jax.devices()[:1]))):
    _, base, _, _, forward = tune_lib._compiled(spec, devices)
    z = jnp.asarray(tune_lib.population_starts(spec, base))
    robust, losses = [], []
    for generation in range(2):  # two batches on fresh draws, as a search runs them
        values = forward(z + generation, tune_lib._keys(spec, 0, generation, 2))
        robust.append(np.asarray(values[0]).tolist())
        losses.append(np.asarray(values[1]).tolist())
    out[way] = {"robust": robust, "losses": losses, "devices": len(values[0].sharding.device_set),
                "compiles": forward._cache_size()}
print(json.dumps(out))
"""


def test_the_settings_split_over_two_devices_get_the_losses_they_get_on_one():
    """`jaxwbc tune` splits each batch of settings over one XLA device per core (one
    device runs on about one core): with its default method (CMA-ES) every generation
    is one such batch. Each device evaluates its share, compiled once, and every
    setting's losses are the ones it gets on a single device (to rounding: XLA
    vectorises a batch of one setting per device differently from a batch of two). The
    gradient population's update goes through the same `split_over`; only the forward
    batches are checked here (the update's compile would double the test's time)."""
    import json
    import subprocess
    import sys

    spec = {"scenario": "straight", "duration": 1.2, "randomisations": 2, "population": 2,
            "tune": list(GAINS), "seed": 3, "method": "cmaes"}  # fmt: skip
    result = subprocess.run([sys.executable, "-c", _SPLIT_CHILD, json.dumps(spec)],
                            capture_output=True, text=True, timeout=600)  # fmt: skip
    assert result.returncode == 0, result.stderr[-2000:]
    out = json.loads(result.stdout.strip().splitlines()[-1])
    assert (out["split"]["devices"], out["one"]["devices"]) == (2, 1)
    assert out["split"]["compiles"] == out["one"]["compiles"] == 1
    np.testing.assert_allclose(out["split"]["robust"], out["one"]["robust"], rtol=1e-12)
    np.testing.assert_allclose(out["split"]["losses"], out["one"]["losses"], rtol=1e-12)
    robust = np.asarray(out["split"]["robust"])
    assert robust[0, 0] != robust[0, 1] and (robust[0] != robust[1]).all()  # two settings


@pytest.fixture(scope="module")
def swept(tmp_path_factory):
    """A finished sweep of SPEC's runs (the straight carry for its duration), 8 settings."""
    from jaxwbc import testing
    from jaxwbc.sweep import run as run_lib
    from jaxwbc.sweep import spec as spec_lib

    text = testing.small_sweep_spec(duration=SPEC.duration, settings=8, chunk=4)
    out = tmp_path_factory.mktemp("sweep")
    run_lib.run(spec_lib.SweepSpec.loads(text), out, progress=False)
    return out


def _softplus(x: float) -> float:
    return max(x, 0.0) + math.log1p(math.exp(-abs(x)))


def test_the_best_sweep_setting_is_the_one_of_least_tuning_loss(swept):
    """Recompute the loss of every results.csv row by hand (the module docstring's sum,
    plain Python) and check that `best_sweep` picks its minimum, not the least effort."""
    from jaxwbc import Params

    weights = {"effort": 0.5, "tracking": 10.0, "tank": 10.0, "violation": 1e3, "faults": 1.0,
               "tank_margin": 0.5, "oscillation": 10.0}  # fmt: skip
    terms = {"jerk_rms": 100.0, "braking_impulse": 3.0, "completion_time": 0.01}
    spec = tune_lib.TuneSpec.from_dict({"scenario": "straight", "duration": SPEC.duration,
                               "weights": weights, "loss": terms})  # fmt: skip
    with open(swept / "results.csv", newline="") as f:
        rows = list(csv.DictReader(f))
    eps = float(Params.default().tank.energy_min)  # the sweep does not vary it
    margin = weights["tank_margin"]

    def by_hand(row):
        value = lambda name: float(row[name])  # noqa: E731
        loss = (weights["effort"] * value("effort_mean")
                + weights["tracking"] * value("tracking_error_rms")
                + weights["tank"] * _softplus((eps + margin - value("tank_min")) / margin)
                + weights["violation"] * sum(value(f"violation_{b}") for b in
                                             ("safety", "inner_cylinder", "outer_cylinder",
                                              "joint_limits"))
                + weights["faults"] * value("qp_faults")
                + weights["oscillation"] * max(value("oscillation_index_max") - 3, 0))  # fmt: skip
        for name, weight in terms.items():  # a run that did not finish: its duration
            loss += weight * (value(name) if math.isfinite(value(name)) else SPEC.duration)
        return loss

    losses = [by_hand(row) for row in rows]
    pick = int(np.argmin(losses))
    params, record = tune_lib.best_sweep(spec, swept)
    assert record["setting"] == pick and record["settings"] == len(rows) == 8
    np.testing.assert_allclose(record["loss"], losses[pick], rtol=1e-12)
    for name in ("alpha_a", "eta"):
        np.testing.assert_allclose(float(params.get(name)), float(rows[pick][name]), rtol=1e-12)
        assert record[name] == float(params.get(name))
    assert float(params.get("tank_energy_init")) == 2.0  # the sweep's [fixed] too
    effort = [float(row["effort_mean"]) for row in rows]
    assert pick != int(np.argmin(effort))  # the old ranking (least effort) differs here


@pytest.mark.parametrize(
    ("change", "theirs", "ours"),
    [({"duration": 2.0}, f"for {SPEC.duration:g} s", "for 2 s"),
     ({"scenario": "shuttle"}, "'straight'", "'shuttle'"),
     ({"plant": "mjx"}, "kinematic plant", "mjx plant"),
     ({"sensor_delay": 0.004}, "kinematic plant", "kinematic plant with readings 4 ms old"),
     ({"sensor_delay": [0.0, 0.004]}, "kinematic plant", "with readings 0 and 4 ms old")],
)  # fmt: skip
def test_a_sweep_of_other_runs_is_refused_naming_both(swept, change, theirs, ours):
    spec = tune_lib.TuneSpec.from_dict({"scenario": "straight", "duration": SPEC.duration} | change)
    with pytest.raises(ConfigError, match="--sweep") as raised:
        tune_lib.best_sweep(spec, swept)
    message = str(raised.value)
    assert "\n" not in message
    assert message.index(theirs) < message.index("the tuning spec runs") < message.index(ours)


def test_a_tuning_with_late_readings_simulates_them_and_names_a_bad_delay():
    """`sensor_delay` reaches the tuning's and its evaluation's scenario as whole control
    periods; with a list every draw runs at each delay on each plant (plant-major, the
    order the loss concatenates them in, and the compute counts); a delay that is not
    a whole number of periods is refused, naming the key."""
    spec = tune_lib.TuneSpec.from_dict({"scenario": "straight", "sensor_delay": 0.004})
    ((scenario, _),) = tune_lib._simulations(spec)
    assert scenario.sensor_delay_steps == 2 and spec.runs_per_draw == 1
    spec = tune_lib.TuneSpec.from_dict({"scenario": "straight", "plant": ["kinematic", "mjx"],
                                        "sensor_delay": [0.0, 0.004]})  # fmt: skip
    runs = [(scenario.sensor_delay_steps, plant) for scenario, plant in tune_lib._simulations(spec)]
    assert [steps for steps, _ in runs] == [0, 2, 0, 2] and spec.runs_per_draw == 4
    plants = [plant for _, plant in runs]
    assert plants[0] is plants[1] and plants[2] is plants[3]  # one plant for both delays
    from jaxwbc.sim.kinematic_plant import KinematicPlant
    from jaxwbc.sim.mjx_plant import MjxPlant

    assert (type(plants[0]), type(plants[2])) == (KinematicPlant, MjxPlant)
    assert tune_lib.TuneSpec.from_json(spec.to_json()) == spec
    spec = tune_lib.TuneSpec.from_dict({"scenario": "straight", "sensor_delay": 0.003})
    with pytest.raises(ConfigError) as raised:
        tune_lib._simulations(spec)
    assert raised.value.field == "sensor_delay"


def test_the_guard_restarts_a_diverging_start_from_its_best_point_then_drops_it():
    spec = tune_lib.TuneSpec.from_dict({"population": 3, "restarts": 1, "divergence": 10.0})
    z0 = np.zeros((3, 2))
    guard = tune_lib._Guard.start(z0)
    finite = np.ones((3, 2))
    assert not guard.check(spec, 0, z0, np.array([1.0, 2.0, 3.0]), finite).any()
    z1 = z0 + 1
    reset = guard.check(spec, 1, z1, np.array([0.5, np.nan, 3.0]), finite)
    assert reset.tolist() == [False, True, False]
    np.testing.assert_array_equal(guard.best_z[0], z1[0])  # improved: its best moves
    np.testing.assert_array_equal(guard.best_z[1], z0[1])  # the NaN start keeps step 0's
    # above 10x its first loss (2): diverged again, and with one restart allowed, dropped
    reset = guard.check(spec, 2, z1, np.array([0.4, 25.0, 3.0]), np.full((3, 2), np.nan))
    assert reset.tolist() == [True, True, True]  # a non-finite step resets every start
    assert guard.dropped.tolist() == [False, True, False]
    assert [e["action"] for e in guard.events if e["start"] == 1] == [
        "restarted from its best", "dropped"]  # fmt: skip
    assert guard.check(spec, 3, z1, np.array([0.3, 1.0, 3.0]), finite).tolist() == [
        False, True, False]  # a dropped start stays held  # fmt: skip


def test_cmaes_beats_random_search_at_equal_evaluations_on_a_quadratic():
    """The baselines' searches on a known bowl (no rollouts): CMA-ES through the cmaes
    library must find the minimum that random search at the same count only nears."""
    from jaxwbc.sweep import search

    spec = tune_lib.TuneSpec.from_dict({"population": 8, "seed": 4})
    centre = np.array([0.3, 0.7, 0.45, 0.6])

    def losses_of(unit, index):
        return unit, np.sum((unit - centre) ** 2, axis=1)

    results = {name: search._SEARCHES[name](spec, losses_of, 480, 4) for name in
               ("cmaes", "random", "halton")}  # fmt: skip
    best = {name: float(np.min(losses)) for name, (_, losses) in results.items()}
    assert all(len(z) == 480 for z, _ in results.values())
    assert best["cmaes"] < 1e-4 < best["random"] and best["cmaes"] < best["halton"]


def test_a_tuning_with_baselines_spends_equal_compute_and_reports_restarts(tmp_path, monkeypatch):
    """One population tuning with its baselines: a start made to fail at step 1 is
    restarted and reported; each baseline's compute is the population's to within one
    batch; the table's held-out losses are those of the picks recomputed on their own."""
    spec = SPEC
    loss_fn, base, update, optimizer, forward = tune_lib._compiled(spec)
    calls = []

    def failing_update(z, opt_state, keys):
        z, opt_state, values = update(z, opt_state, keys)
        calls.append(1)
        return z, opt_state, values.at[1].set(jnp.nan) if len(calls) == 2 else values

    monkeypatch.setattr(tune_lib, "_compiled",
                        lambda _: (loss_fn, base, failing_update, optimizer, forward))  # fmt: skip
    report = tune_run.tune(spec, tmp_path, progress=False, baselines=True)
    events = report["population"]["restarts"]
    assert len(events) == 1 and math.isnan(events[0].pop("loss"))
    assert events == [{"step": 1, "start": 1, "action": "restarted from its best"}]
    saved = np.load(tmp_path / "checkpoint.npz")
    np.testing.assert_array_equal(saved["best_z"][1], tune_lib.population_starts(spec, base)[1])
    compute = report["compute"]
    assert compute["gradient_cost"] > 1  # a gradient rollout costs more than a forward one
    duration = spec.duration
    # within one setting's draws; CMA-ES spends whole generations (Hansen's size for 4
    # coordinates, 8), to within half of one
    setting = spec.randomisations * duration
    table = report["comparison"]["methods"]
    for name, slack in (("halton", 1), ("random", 1), ("cmaes", 1 + 8 / 2)):
        difference = abs(table[name]["simulated_seconds"] - compute["simulated_seconds"])
        assert difference <= slack * setting + 1e-9, name
    rows = [line for line in (tmp_path / "comparison.md").read_text().splitlines()
            if line.startswith("| ") and not line.startswith("| method")]  # fmt: skip
    assert [row.split(" | ")[0][2:] for row in rows] == list(table)
    assert list(table) == ["fixed", "defaults", "gradient", "halton", "random", "cmaes"]
    # the gradient's pick on the held-out draws, recomputed through make_loss alone
    from jaxwbc import params_file

    tuned = params_file.read(tmp_path / "tuned_params.json")
    keys = tune_lib._keys(spec, tune_lib.HELD_OUT, 0, spec.held_out)
    robust, (losses, _) = jax.jit(tune_lib.make_loss(spec)[1])(tuned, keys)
    row = table["gradient"]
    np.testing.assert_allclose(row["mean_loss"], float(np.mean(losses)), rtol=1e-9)
    np.testing.assert_allclose(row["robust_loss"], float(robust), rtol=1e-9)
    assert row["worst_draw"]["loss"] == pytest.approx(float(np.max(losses)), rel=1e-9)
    assert table["fixed"]["vs_fixed"]["point"] == 1.0


def test_the_final_evaluation_runs_each_plant_at_each_delay_in_a_folder_of_its_own(
    tmp_path, monkeypatch
):
    """With two plants and two delays the final evaluation is four `jaxwbc evaluate` runs,
    each of one plant at one delay, written to evaluation/PLANT/delay_Xms and reported
    under that name; with one of each it is one run in evaluation/ itself."""
    from jaxwbc import Params

    calls = []

    def recording(evaluation, folder, named):
        (scenario,) = evaluation.scenarios
        calls.append((evaluation.plant, scenario.sensor_delay, folder.relative_to(tmp_path)))
        return {"report": {"plant": evaluation.plant, "delay": scenario.sensor_delay}}

    monkeypatch.setattr(tune_run.evaluate_lib, "evaluate_controllers", recording)
    candidates = {"defaults": Params.default()}
    both = dataclasses.replace(SPEC, plants=("kinematic", "mjx"), sensor_delay=(0.0, 0.004))
    reports = tune_run._evaluation(both, tmp_path, candidates)
    expected = [
        (plant, delay, f"evaluation/{plant}/delay_{ms}ms")
        for plant in ("kinematic", "mjx")
        for delay, ms in ((0.0, "0"), (0.004, "4"))
    ]
    assert [(p, d, str(f)) for p, d, f in calls] == expected
    assert reports == {
        f"{p}/delay_{ms}ms": {"plant": p, "delay": d}
        for p in ("kinematic", "mjx")
        for d, ms in ((0.0, "0"), (0.004, "4"))
    }
    calls.clear()
    one = tune_run._evaluation(SPEC, tmp_path, candidates)
    assert [str(f) for _, _, f in calls] == ["evaluation"]
    assert one == {"plant": SPEC.plants[0], "delay": 0.0}
