"""Gradient tuning: the loss's gradient against central finite differences, valid
settings by construction, and resuming an interrupted tuning to the same result."""

from __future__ import annotations

import csv
import math

import jax
import jax.numpy as jnp
import numpy as np
import pytest

from jaxwbc import ConfigError
from jaxwbc.sweep import tune as tune_lib

SPEC = tune_lib.from_dict(
    {"scenario": "straight", "duration": 1.2, "steps": 4, "randomisations": 2,
     "held_out": 2, "learning_rate": 0.2, "seed": 1}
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


def assert_gradient_matches_central_differences(loss_of_gains, gains) -> None:
    """jax.grad against central differences (step 1e-4 relative), gain by gain."""
    gradient = np.asarray(jax.jit(jax.grad(loss_of_gains))(gains))
    value = jax.jit(loss_of_gains)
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
    from jaxwbc.sim.plant import make_plant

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
    spec = tune_lib.from_dict({"tune": ["beta", "eta", "inner_radius", "outer_radius"]})
    from jaxwbc import Params

    base = Params.default()
    z = tune_lib.to_unconstrained(spec, base)
    back = tune_lib.from_unconstrained(spec, jnp.asarray(z), base)
    for name in spec.tune:
        np.testing.assert_allclose(float(back.get(name)), float(base.get(name)), rtol=1e-12)
    for z in np.random.default_rng(0).normal(scale=8.0, size=(50, 4)):
        params = tune_lib.from_unconstrained(spec, jnp.asarray(z), base)
        params.validate()  # beta in (0, 1), eta > 0, R1 < R2 whatever z is
        assert float(params.get("outer_radius")) > float(params.get("inner_radius"))


@pytest.mark.parametrize(
    ("data", "key"),
    [({"tune": ["mass_default"]}, "tune"), ({"tune": []}, "tune"), ({"steps": 0}, "steps"),
     ({"weights": {"comfort": 1.0}}, "weights.comfort"), ({"optimizer": "lbfgs"}, "optimizer"),
     ({"learning_rate": -1.0}, "learning_rate"), ({"colour": 1}, "colour")],
)  # fmt: skip
def test_bad_tuning_specs_name_the_key(data, key):
    with pytest.raises(ConfigError, match=key):
        tune_lib.from_dict(data)


def test_an_interrupted_tuning_resumes_to_the_same_gains(tmp_path, monkeypatch, swept):
    whole = tune_lib.tune(SPEC, tmp_path / "whole", sweep=swept, progress=False)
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
        tune_lib.tune(SPEC, tmp_path / "cut", progress=False)
    monkeypatch.setattr(tune_lib, "_save_checkpoint", original)
    resumed = tune_lib.tune(SPEC, tmp_path / "cut", resume=True, progress=False)
    np.testing.assert_allclose(resumed["loss"], whole["loss"], rtol=1e-12)
    for name in SPEC.tune:
        np.testing.assert_allclose(resumed["tuned"][name], whole["tuned"][name], rtol=1e-12)
    assert set(whole["held_out"]) == {"paper_defaults", "best_sweep", "tuned"}
    assert whole["best_sweep"] == tune_lib.best_sweep(SPEC, swept)[1]
    assert (tmp_path / "whole" / "tuned_params.json").exists()


def test_the_shipped_tuning_specs_load_and_the_example_sweep_matches_its_runs():
    from pathlib import Path

    from jaxwbc.sweep import spec as spec_lib

    sweeps = Path(__file__).resolve().parents[1] / "sweeps"
    spec = tune_lib.load(sweeps / "tune_effort.toml")
    assert spec.tune == GAINS and spec.steps == 30 and dict(spec.weights)["tracking"] == 10.0
    shuttle = tune_lib.load(sweeps / "tune_shuttle.toml")
    sweep = spec_lib.load(sweeps / "tune_shuttle_sweep.toml")
    ours = tune_lib._runs(shuttle.scenario, shuttle.duration, shuttle.plant)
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
    from jaxwbc.sim.plant import make_plant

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

    spec = tune_lib.from_dict({"scenario": "straight", "duration": 0.6, "steps": 1,
                               "randomisations": 2, "population": 3, "seed": 2,
                               "loss": {"effort_impulse": 0.1}})  # fmt: skip
    base = Params.default()
    starts = tune_lib.population_starts(spec, base)
    assert starts.shape == (3, 4) and len({tuple(s) for s in starts.tolist()}) == 3
    for z in starts:  # every start is a valid setting inside its ranges
        params = tune_lib.from_unconstrained(spec, jnp.asarray(z), base).validate()
        for name, low, high in spec.start:
            assert low - 1e-9 <= float(params.get(name)) <= high + 1e-9
    loss_fn, _, update, optimizer = tune_lib._compiled(spec)
    keys = tune_lib._keys(spec, 0, 0, spec.randomisations)
    z = jnp.asarray(starts)
    _, _, values = update(z, jax.vmap(optimizer.init)(z), keys)
    for i in range(3):  # the batched step's loss is each start's own loss
        alone, _ = jax.jit(loss_fn)(z[i], keys)
        np.testing.assert_allclose(values[i], alone, rtol=1e-10)
    with pytest.raises(ConfigError, match=r"loss\.comfort"):
        tune_lib.from_dict({"loss": {"comfort": 1.0}})
    with pytest.raises(ConfigError, match=r"start\.beta\.high"):
        tune_lib.from_dict({"population": 4, "start": {"beta": {"low": 0.5, "high": 0.2}}})


@pytest.fixture(scope="module")
def swept(tmp_path_factory):
    """A finished sweep of SPEC's runs (the straight carry for 1.2 s), 8 settings."""
    from jaxwbc import testing
    from jaxwbc.sweep import run as run_lib
    from jaxwbc.sweep import spec as spec_lib

    text = testing.small_sweep_spec(duration=SPEC.duration, settings=8, chunk=4)
    out = tmp_path_factory.mktemp("sweep")
    run_lib.run(spec_lib.loads(text), out, progress=False)
    return out


def _softplus(x: float) -> float:
    return max(x, 0.0) + math.log1p(math.exp(-abs(x)))


def test_the_best_sweep_setting_is_the_one_of_least_tuning_loss(swept):
    """Recompute the loss of every results.csv row by hand (the module docstring's sum,
    plain Python) and check that `best_sweep` picks its minimum, not the least effort."""
    from jaxwbc import Params

    weights = {"effort": 0.5, "tracking": 10.0, "tank": 10.0, "violation": 1e3, "faults": 1.0,
               "tank_margin": 0.5}  # fmt: skip
    terms = {"jerk_rms": 100.0, "braking_impulse": 3.0, "completion_time": 0.01}
    spec = tune_lib.from_dict({"scenario": "straight", "duration": SPEC.duration,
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
                + weights["faults"] * value("qp_faults"))  # fmt: skip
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
    [({"duration": 2.0}, "for 1.2 s", "for 2 s"),
     ({"scenario": "shuttle"}, "'straight'", "'shuttle'"),
     ({"plant": "mjx"}, "kinematic plant", "mjx plant")],
)  # fmt: skip
def test_a_sweep_of_other_runs_is_refused_naming_both(swept, change, theirs, ours):
    spec = tune_lib.from_dict({"scenario": "straight", "duration": SPEC.duration} | change)
    with pytest.raises(ConfigError, match="--sweep") as raised:
        tune_lib.best_sweep(spec, swept)
    message = str(raised.value)
    assert "\n" not in message
    assert message.index(theirs) < message.index("the tuning spec runs") < message.index(ours)
