"""The goal-directed operator, the impulse test against the closed form, the paired
bootstrap against a known ratio, and `evaluate`'s outputs against each other."""

from __future__ import annotations

import csv
import json
import math

import jax
import jax.numpy as jnp
import numpy as np
import pytest

import jaxwbc
from jaxwbc import params_file, sim
from jaxwbc.evaluate import bootstrap
from jaxwbc.evaluate import run as evaluate_lib
from jaxwbc.evaluate.spec import EvaluationSpec

FIXED = jaxwbc.Params.default().fixed_admittance()


def test_the_impulse_response_of_the_fixed_admittance_is_the_closed_form():
    scenario = sim.builtin_scenario("impulse")
    metrics, _ = jax.jit(lambda p: sim.rollout(scenario, p, "kinematic"))(FIXED)
    force = float(scenario.operator.impulse_force[0])
    held = float(scenario.operator.impulse_duration)
    mass = float(FIXED.admittance.mass_default[0])
    damping = float(FIXED.admittance.damping_default[0])
    tau = mass / damping
    peak = force / damping * (1 - math.exp(-held / tau))
    coast = scenario.duration - float(scenario.operator.start_delay) - held
    assert float(metrics.peak_speed) == pytest.approx(peak, rel=0.01)
    assert float(metrics.stopping_distance) == pytest.approx(
        peak * tau * (1 - math.exp(-coast / tau)), rel=0.01
    )
    assert float(metrics.stopping_time) == pytest.approx(tau * math.log(100), rel=0.01)


def test_the_goal_directed_operator_reaches_every_stop_within_its_limit():
    scenario = sim.builtin_scenario("shuttle")
    keys = jax.random.split(jax.random.key(1), 4)
    metrics, log = jax.jit(jax.vmap(lambda k: sim.rollout(scenario, FIXED, "kinematic", k)))(keys)
    n = scenario.operator.waypoints.shape[0]
    np.testing.assert_array_equal(np.asarray(metrics.stops_reached), n)
    # stated: every operator drawn finishes the ten stops well inside 35 s of the 40 s run
    assert float(jnp.max(metrics.completion_time)) < 35.0
    limit = float(scenario.operator.force_limit)
    assert float(jnp.max(metrics.effort_max)) <= limit + 1e-9
    assert float(jnp.max(jnp.linalg.norm(log.hand_force, axis=-1))) <= limit + 1e-9
    assert int(jnp.sum(metrics.qp_faults)) == 0


def test_the_paired_bootstrap_finds_a_known_ratio():
    rng = np.random.default_rng(0)
    baseline = rng.lognormal(2.0, 0.4, size=400)
    compared = 0.8 * baseline * rng.normal(1.0, 0.05, size=400)
    ratio = bootstrap.paired_ratio(compared, baseline, resamples=4000)
    assert ratio.ci_low < 0.8 < ratio.ci_high and ratio.point == pytest.approx(0.8, rel=0.01)
    assert ratio.ci_high - ratio.ci_low < 0.02  # pairing: the spread of the baseline cancels
    unpaired = 0.8 * rng.permutation(baseline) * rng.normal(1.0, 0.05, size=400)
    wide = bootstrap.paired_ratio(unpaired, baseline, resamples=4000)
    assert wide.ci_high - wide.ci_low > 3 * (ratio.ci_high - ratio.ci_low)
    exact = bootstrap.paired_ratio(0.8 * baseline, baseline)
    assert exact.ci_low == pytest.approx(0.8) and exact.ci_high == pytest.approx(0.8)
    partial = bootstrap.paired_ratio([1.0, np.inf, 2.0], [1.0, 1.0, np.nan])
    assert partial.n == 1 and partial.point == 1.0


def test_evaluate_writes_pairs_and_a_report_that_agree(tmp_path):
    spec_file = tmp_path / "spec.toml"
    spec_file.write_text('draws = 4\nresamples = 200\n[[scenarios]]\nname = "straight"\n'
                         'operator = "goal_directed"\nduration = 3.0\n')  # fmt: skip
    twin = params_file.write(tmp_path / "twin.json", jaxwbc.Params.default())
    spec = EvaluationSpec.load(spec_file)
    report = evaluate_lib.evaluate(spec, tmp_path / "out", [twin], progress=False)
    with open(tmp_path / "out" / "pairs.csv") as f:
        rows = list(csv.DictReader(f))
    assert len(rows) == 4 * 3 and {r["controller"] for r in rows} == {"fixed", "variable", "twin"}
    on_disk = json.loads((tmp_path / "out" / "report.json").read_text())
    for metric in ("effort_impulse", "braking_impulse", "completion_time", "jerk_rms"):
        entry = on_disk["straight"][metric]
        for controller in ("fixed", "variable", "twin"):
            values = np.array([float(r[metric]) for r in rows if r["controller"] == controller])
            finite = values[np.isfinite(values)]
            if finite.size:
                assert entry["mean"][controller] == pytest.approx(np.mean(finite), rel=1e-12)
            else:
                assert entry["mean"][controller] is None
        # the twin is the variable controller: on the same draws it gives the same numbers
        twin_ratio = entry["ratios"]["twin"]
        assert twin_ratio["point"] == pytest.approx(entry["ratio"]["point"], rel=1e-12, nan_ok=True)
    by_key = {(r["draw"], r["controller"]): r for r in rows}
    for draw in range(4):
        assert by_key[(str(draw), "twin")] == {
            **by_key[(str(draw), "variable")],
            "controller": "twin",
        }
    assert report["straight"]["effort_impulse"]["n"] == 4
    assert (tmp_path / "out" / "report.md").read_text().count("| effort_impulse |") == 1
    assert (tmp_path / "out" / "figures" / "straight.png").stat().st_size > 0


def test_a_spec_delays_its_scenarios_readings_in_whole_periods(tmp_path):
    """`sensor_delay` in a [[scenarios]] table reaches the scenario as control periods;
    one that is not a whole number of them is refused, naming the field and the value."""
    spec_file = tmp_path / "spec.toml"
    spec_file.write_text('[[scenarios]]\nname = "stress"\nsensor_delay = 0.004\n')
    (entry,) = EvaluationSpec.load(spec_file).scenarios
    assert entry.load().sensor_delay_steps == 2  # dt = 2 ms
    spec_file.write_text('[[scenarios]]\nname = "stress"\nsensor_delay = 0.005\n')
    (entry,) = EvaluationSpec.load(spec_file).scenarios
    with pytest.raises(jaxwbc.ConfigError) as error:
        entry.load()
    assert error.value.field == "sensor_delay" and error.value.value == 0.005
