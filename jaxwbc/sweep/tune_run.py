"""A tuning run, as `jaxwbc tune` makes it: the spec's method (the gradient population
of `jaxwbc.sweep.tune`, or a baseline of `jaxwbc.sweep.search`), the baselines beside it
on request, and the outputs: tuned_params.json, report.json with the held-out loss of
the defaults, the best sweep setting and the tuned gains, loss.png, and the evaluation.

It sits above both methods, so neither imports the other's driver.
"""

from __future__ import annotations

import json
from pathlib import Path

import jax
import numpy as np

from jaxwbc import files, params_file, provenance
from jaxwbc.evaluate import run as evaluate_lib
from jaxwbc.evaluate.spec import EvaluatedScenario, EvaluationSpec
from jaxwbc.sweep import search
from jaxwbc.sweep import tune as tune_lib


def tune(
    spec: tune_lib.TuneSpec,
    out: str | Path,
    *,
    resume: bool = False,
    sweep: str | None = None,
    progress: bool = True,
    baselines: bool = False,
) -> dict:
    """Run (or continue) a tuning; write the outputs (`jaxwbc.sweep.tune`); return the report.

    The spec's `method` writes tuned_params.json: the gradient population, or a baseline
    of `jaxwbc.sweep.search` run alone with `budget`. With `baselines`, the population and
    every baseline run at the population's compute and their comparison is written.
    """
    out = Path(out)
    swept = None if sweep is None else tune_lib.best_sweep(spec, sweep)
    if baselines or spec.method == "cmaes":
        search.require_cmaes()
    out.mkdir(parents=True, exist_ok=True)
    provenance.record(out, "tune", spec_text=spec.to_json(), devices=len(jax.devices()))
    base = tune_lib._compiled(spec)[1]
    report, history, gradient = {}, [], None
    if spec.method == "gradient" or baselines:
        report, gradient, history = tune_lib._descend(spec, out, resume, progress)
    picks = {}
    if baselines:
        report["comparison"], picks = search.compare(spec, out, report, gradient,
                                                     progress=progress)  # fmt: skip
    elif spec.method != "gradient":
        rollouts = (spec.steps * spec.population * spec.randomisations * spec.runs_per_draw
                    * tune_lib.GRADIENT_COST)  # fmt: skip
        budget = spec.budget or rollouts * tune_lib._duration(spec.scenario, spec.duration)
        row = search.search(spec, spec.method, budget, progress=progress)
        picks[spec.method] = row.pop("params")
        report["compute"] = row
    tuned = gradient if spec.method == "gradient" else picks[spec.method]
    params_file.write(out / "tuned_params.json", tuned)
    report["method"] = spec.method
    report["tuned"] = {n: tune_lib.coordinate_value(n, tuned) for n in spec.tune}
    candidates = {"defaults": base}
    if swept is not None:
        candidates["best_sweep"] = swept[0]
        report["best_sweep"] = swept[1]
    if gradient is not None and spec.method != "gradient":
        candidates["gradient"] = gradient
    candidates["tuned"] = tuned
    report["held_out"] = _held_out(spec, candidates)
    if spec.evaluation_draws:
        report["evaluation"] = _evaluation(spec, out, candidates)
    files.atomic_write(out / "report.json", json.dumps(report, indent=1))
    if history:
        _plot_loss(out / "loss.png", history)
    return report


def _held_out(spec: tune_lib.TuneSpec, candidates: dict) -> dict:
    """Robust loss, worst draw and mean metrics of each {name: Params} on draws never
    used in training."""
    evaluate = tune_lib.held_out_loss(spec)
    result = {}
    for name, params in candidates.items():
        loss, (losses, metrics) = evaluate(params)
        result[name] = {"loss": float(loss), "worst_draw_loss": float(np.max(losses))} | {
            field: float(np.mean(value)) for field, value in metrics._asdict().items()
            if np.ndim(value) == 1
        }  # fmt: skip
    return result


def _evaluation(spec: tune_lib.TuneSpec, out: Path, candidates: dict) -> dict:
    """`jaxwbc evaluate` of fixed and each {name: Params} on held-out draws, on each plant
    at each reading delay (evaluation/, or evaluation/PLANT/, evaluation/DELAY/ or
    evaluation/PLANT/DELAY/ with several: {"PLANT" or "DELAY" or "PLANT/DELAY": report})."""
    named = {"fixed": candidates["defaults"].fixed_admittance(), **candidates}
    reports = {}
    for plant in spec.plants:
        for delay in spec.sensor_delay:
            evaluation = EvaluationSpec(
                scenarios=(EvaluatedScenario(spec.scenario, None, spec.duration, delay),),
                plant=plant, draws=spec.evaluation_draws,
                seed=spec.seed + 1_000_003,  # never the training draws' stream
            )  # fmt: skip
            parts = []  # a level of folders only where the spec has more than one
            if len(spec.plants) > 1:
                parts.append(plant)
            if len(spec.sensor_delay) > 1:
                parts.append(f"delay_{1e3 * delay:g}ms")
            folder = out / "evaluation" / "/".join(parts)
            report = evaluate_lib.evaluate_controllers(evaluation, folder, named)
            reports["/".join(parts)] = next(iter(report.values()))
    return reports if len(reports) > 1 else next(iter(reports.values()))


def _plot_loss(path: Path, history) -> None:
    import matplotlib

    matplotlib.use("Agg")
    import matplotlib.pyplot as plt

    fig, ax = plt.subplots(figsize=(6, 3.5), constrained_layout=True)
    losses = np.asarray(history, np.float64).reshape(len(history), -1)
    ax.plot(np.arange(1, len(history) + 1), losses, lw=0.8, alpha=0.6)
    ax.set_xlabel("optimiser step")
    ax.set_ylabel("training loss")
    fig.savefig(path, dpi=100)
    plt.close(fig)
