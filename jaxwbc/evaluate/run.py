"""Paired evaluation of controllers over operator draws: does the variable admittance help?

For every scenario of the spec, `draws` operators are drawn (the scenario's `[randomise]`
ranges; the same keys for every controller: common random numbers) and each controller
runs on each of them. The controllers are `fixed` (the preset with alpha_a = alpha_d = 0:
M = M_f, D = D_f throughout), `variable` (the preset itself) and one per parameter file
(named after the file). Outputs in the directory:

    pairs.csv     one row per scenario x draw x controller: every metric
    report.json   {scenario: {metric: {"mean": {controller: value}, "ratio": {"point",
                  "ci_low", "ci_high"}, "ratios": {controller: {...}}, "n"}}}: the ratio is
                  variable mean / fixed mean over the paired draws (`bootstrap`), and
                  "ratios" has one entry per controller other than fixed
    stability.json {scenario: {controller: ...}}: the draws that oscillate (`stability`),
                  the energy audit's worst margin and failures, the worst effort ratio
    report.md     the same as a table
    figures/      the force distribution over time per controller (the paper's Fig.
                  effort_confront), for an impulse scenario the speed traces, and the
                  benefit against segment duration (`segments`)
    segments.json the effort-impulse ratio of one straight segment per length
    run.json      provenance

The spec is `jaxwbc.evaluate.spec.EvaluationSpec`.
"""

from __future__ import annotations

import csv
import io
import json
import time
from pathlib import Path

import jax
import jax.numpy as jnp
import numpy as np

from jaxwbc import files, params_file, provenance
from jaxwbc.control import oscillation
from jaxwbc.errors import ConfigError
from jaxwbc.evaluate import plots, segments
from jaxwbc.evaluate.bootstrap import paired_ratio
from jaxwbc.evaluate.spec import PRESETS, EvaluationSpec
from jaxwbc.sim.batch import batched, draw_keys, padded_indices
from jaxwbc.sim.loop import rollout
from jaxwbc.sim.metrics import AUDIT_TOLERANCE
from jaxwbc.sim.plants import make_plant


def controllers(preset: str, params_files=(), dtype=None) -> dict:
    """{name: Params}: fixed, variable, and one per parameter file (validated)."""
    base = PRESETS[preset](dtype)
    found = {"fixed": base.fixed_admittance(), "variable": base}
    for path in params_files:
        name = Path(path).stem
        if name in found:
            raise ConfigError("--params", str(path), f"a file name other than {sorted(found)}")
        found[name] = params_file.read(path, dtype)
    return found


def simulate(scenario, plant, named_params: dict, keys, devices=None):
    """(Metrics, hand-force log, far-end speed log) with leading axes (controller, draw)."""

    names = list(named_params)
    stacked = jax.tree.map(lambda *leaves: jnp.stack(leaves), *named_params.values())
    c, d = len(names), keys.shape[0]
    params = jax.tree.map(lambda x: jnp.repeat(x, d, axis=0), stacked)
    draws = jnp.tile(keys, c)
    devices = jax.devices() if devices is None else devices
    total = c * d
    index = padded_indices(0, total, total, devices)
    params = jax.tree.map(lambda x: x[index], params)
    draws = draws[index]

    def one(p, key):
        metrics, log = rollout(scenario, p, plant, key)
        speed = jnp.linalg.norm(jnp.diff(log.p_end, axis=0), axis=1) / (
            scenario.dt * scenario.log_every
        )
        return metrics, jnp.linalg.norm(log.hand_force, axis=1), speed

    metrics, force, speed = jax.device_get(batched(one, devices)(params, draws))
    shape = lambda x: np.asarray(x)[:total].reshape(c, d, *np.shape(x)[1:])  # noqa: E731
    return jax.tree.map(shape, metrics), shape(force), shape(speed)


def scalar_columns(metrics) -> dict[str, np.ndarray]:
    """{metric: (controllers, draws)} of the scalar metrics."""
    return {name: np.asarray(value, np.float64) for name, value in metrics._asdict().items()
            if np.ndim(value) == 2}  # fmt: skip


def evaluate(spec: EvaluationSpec, out: str | Path, params_files=(), progress: bool = True) -> dict:
    """Run the evaluation `spec` into `out`; return the report (module docstring)."""
    named = controllers(spec.preset, params_files)
    return evaluate_controllers(spec, out, named, progress=progress)


def evaluate_controllers(
    spec: EvaluationSpec, out: str | Path, named: dict, *, progress=True
) -> dict:
    """`evaluate` with the controllers given ({name: Params}, one of them "fixed", the
    baseline of every ratio; "ratio" is the "variable" one's when there is one)."""

    if "fixed" not in named:
        raise ConfigError("controllers", sorted(named), "must include 'fixed', the baseline")
    out = Path(out)
    out.mkdir(parents=True, exist_ok=True)
    scenarios = [entry.load() for entry in spec.scenarios]  # errors before compiling
    provenance.record(out, "evaluate", spec_text=spec.to_json(),
                      controllers=list(named), devices=len(jax.devices()))  # fmt: skip
    plant = make_plant(spec.plant)
    report, rows, traces, stability = {}, [], {}, {}
    for s, scenario in enumerate(scenarios):
        began = time.perf_counter()
        keys = draw_keys(spec.seed, s, count=spec.draws)
        metrics, force, speed = simulate(scenario, plant, named, keys)
        columns = scalar_columns(metrics)
        report[scenario.name] = _scenario_report(columns, list(named), spec)
        for c, name in enumerate(named):
            for d in range(spec.draws):
                rows.append({"scenario": scenario.name, "draw": d, "controller": name,
                             **{m: float(v[c, d]) for m, v in columns.items()}})  # fmt: skip
        traces[scenario.name] = (scenario, force, speed)
        stability[scenario.name] = stability_report(columns, list(named))
        if progress:
            e = report[scenario.name]["effort_impulse"]["ratio"]
            print(f"{scenario.name}: {spec.draws} draws x {len(named)} controllers in "
                  f"{time.perf_counter() - began:.0f} s; effort impulse vs fixed "
                  f"{e['point']:.3f} [{e['ci_low']:.3f}, {e['ci_high']:.3f}]")  # fmt: skip
            for name, entry in stability[scenario.name].items():
                print(f"  {name}: {entry['oscillating']} of {entry['draws']} draws oscillate, "
                      f"{entry['audit_failures']} fail the energy audit (worst margin "
                      f"{entry['audit_margin_min']:.4f} J)")  # fmt: skip
    _write_pairs(out / "pairs.csv", rows)
    files.atomic_write(out / "report.json", json.dumps(report, indent=1, default=_number))
    files.atomic_write(out / "stability.json", json.dumps(stability, indent=1, default=_number))
    files.atomic_write(out / "report.md", markdown(report, spec, stability))

    plots.write_all(out / "figures", traces, list(named))
    if spec.segment_lengths and "variable" in named:
        began = time.perf_counter()
        result = segments.benefit_vs_segment(
            named, spec.segment_lengths, spec.draws, spec.seed, spec.plant
        )
        files.atomic_write(out / "segments.json", json.dumps(result, indent=1))
        segments.plot(result, out / "figures" / "benefit_vs_segment.png")
        if progress:
            print(f"benefit vs segment duration: {len(result['lengths'])} lengths in "
                  f"{time.perf_counter() - began:.0f} s; ratios "
                  + ", ".join(f"{r:.3f}" for r in result["ratio"]))  # fmt: skip
    return report


OSCILLATION_SECONDS = oscillation.SUSTAINED_SECONDS
"""A draw oscillates when the oscillation index stays above its threshold this long..."""
EFFORT_BLOWUP = 2.0
"""... or when its effort impulse is more than this many times the fixed admittance's."""


def stability_report(columns: dict, names: list[str]) -> dict:
    """{controller: counts and worst cases} of one scenario's paired draws."""
    fixed = names.index("fixed")
    effort = columns["effort_impulse"]
    result = {}
    for c, name in enumerate(names):
        ratio = effort[c] / effort[fixed]
        sustained = columns["oscillation_time"][c] > OSCILLATION_SECONDS
        blowup = ratio > EFFORT_BLOWUP
        margin = columns["passivity_margin"][c]
        worst = int(np.argmax(ratio))
        result[name] = {
            "draws": int(effort.shape[1]),
            "oscillating": int(np.sum(sustained | blowup)),
            "sustained_oscillation": int(np.sum(sustained)),
            "effort_blowup": int(np.sum(blowup)),
            "oscillating_draws": [int(d) for d in np.flatnonzero(sustained | blowup)],
            "audit_failures": int(np.sum(margin < -AUDIT_TOLERANCE)),
            "audit_margin_min": float(np.min(margin)),
            "oscillation_index_max": float(np.max(columns["oscillation_index_max"][c])),
            "worst_effort_ratio": float(ratio[worst]),
            "worst_effort_draw": worst,
        }
    return result


def _scenario_report(columns: dict, names: list[str], spec: EvaluationSpec) -> dict:
    fixed = names.index("fixed")
    headline = "variable" if "variable" in names else next(n for n in names if n != "fixed")
    result = {}
    for metric, values in columns.items():
        ratios = {}
        for c, name in enumerate(names):
            if name == "fixed":
                continue
            ratio = paired_ratio(values[c], values[fixed], resamples=spec.resamples,
                                 seed=spec.seed)  # fmt: skip
            ratios[name] = ratio._asdict()
        finite = np.isfinite(values)
        result[metric] = {
            "mean": {
                name: float(np.mean(values[c][finite[c]])) if finite[c].any() else None
                for c, name in enumerate(names)
            },
            "ratio": {k: v for k, v in ratios[headline].items() if k != "n"},
            "ratios": ratios,
            "n": ratios[headline]["n"],
        }
    return result


def _number(value):
    return float(value)


def _write_pairs(path: Path, rows: list[dict]) -> None:
    text = io.StringIO()
    writer = csv.DictWriter(text, fieldnames=list(rows[0]), lineterminator="\n")
    writer.writeheader()
    for row in rows:
        writer.writerow({k: repr(v) if isinstance(v, float) else v for k, v in row.items()})
    files.atomic_write(path, text.getvalue())


REPORTED = (
    "effort_impulse", "effort_mean", "effort_sq_impulse", "effort_p95", "effort_max",
    "braking_impulse", "positive_work", "time_above_15", "time_above_20", "completion_time",
    "overshoot_max", "settling_time_mean", "jerk_rms", "peak_speed", "stopping_time",
    "stopping_distance", "tank_min", "distance_min", "qp_faults", "energy_taken",
    "energy_given", "passivity_margin", "oscillation_index_max", "oscillation_time",
)  # fmt: skip


def markdown(report: dict, spec: EvaluationSpec, stability: dict | None = None) -> str:
    """The report as Markdown tables, one per scenario."""
    lines = [f"Preset `{spec.preset}`, {spec.plant} plant, {spec.draws} operator "
             f"draws per scenario (the same draws for every controller); ratio = mean / fixed "
             f"mean with a paired bootstrap 95% CI.", ""]  # fmt: skip
    for scenario, metrics in report.items():
        names = list(next(iter(metrics.values()))["mean"])
        compared = [n for n in names if n != "fixed"]  # one ratio column each
        lines += [f"### {scenario}", "",
                  "| metric | " + " | ".join(names) + " | "
                  + " | ".join(f"{n} / fixed [95% CI]" for n in compared) + " | n |",
                  "|---|" + "---:|" * (len(names) + len(compared) + 1)]  # fmt: skip
        for metric in REPORTED:
            if metric not in metrics:
                continue
            entry = metrics[metric]
            means = " | ".join(_cell(entry["mean"][n]) for n in names)
            ratios = " | ".join(_ratio_cell(entry["ratios"][n]) for n in compared)
            lines.append(f"| {metric} | {means} | {ratios} | {entry['n']} |")
        lines.append("")
        if stability and scenario in stability:
            lines += [
                f"Stability: a draw oscillates when the oscillation index stays above its "
                f"threshold for more than {OSCILLATION_SECONDS:g} s or its effort impulse "
                f"exceeds {EFFORT_BLOWUP:g}x the fixed admittance's; the audit fails when "
                f"taken + T(0) - T(t) - given < -{AUDIT_TOLERANCE:g} J.", "",
                "| controller | oscillating draws | audit failures | worst audit margin (J) "
                "| worst effort ratio (draw) |",
                "|---|---:|---:|---:|---:|",
            ]  # fmt: skip
            for name, entry in stability[scenario].items():
                lines.append(
                    f"| {name} | {entry['oscillating']} / {entry['draws']} | "
                    f"{entry['audit_failures']} | {entry['audit_margin_min']:.4f} | "
                    f"{entry['worst_effort_ratio']:.3f} ({entry['worst_effort_draw']}) |"
                )
            lines.append("")
    return "\n".join(lines)


def _ratio_cell(r: dict) -> str:
    if not np.isfinite(r["point"]):
        return "n/a"
    return f"{r['point']:.3f} [{r['ci_low']:.3f}, {r['ci_high']:.3f}]"


def _cell(value) -> str:
    return "n/a" if value is None or not np.isfinite(value) else f"{value:.4g}"
