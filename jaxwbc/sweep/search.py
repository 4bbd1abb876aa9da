"""The baselines of a tuning, at the gradient population's compute: a scrambled Halton
sweep, random search and CMA-ES (Hansen's evolution strategy, from the `cmaes` library),
each searching the spec's box of coordinates (`[start]`) with the same robust loss, the
same rollouts and the same final selection as the population.

Compute is counted in simulated seconds: every rollout's duration, a gradient rollout at
its cost relative to a forward one as measured in the tuning's own run
(`report["compute"]`). A baseline gets the settings that budget buys, each evaluated on
`randomisations` draws: the sweep and random search on one fixed set of draws, CMA-ES on
fresh draws per generation (as the population's steps), a generation of `population`
settings (at least Hansen's 4 + 3 ln d) evaluated as one vmapped batch. Each method's
`population` best settings by that loss are then compared on the population's selection
draws, and the least is the method's pick.

The picks, the defaults (`Params.default()`) and their fixed admittance are evaluated
on the held-out draws: each draw's loss, the ratio of means to the fixed admittance and
of the gradient's to each method with paired bootstrap CIs, the robust loss, the worst
draw and the draws that oscillate (the evaluation's criterion). Written to
comparison.json and comparison.md.
"""

from __future__ import annotations

import json
import time
from pathlib import Path

import jax.numpy as jnp
import numpy as np

from jaxwbc import files
from jaxwbc.control.oscillation import SUSTAINED_SECONDS
from jaxwbc.errors import ConfigError
from jaxwbc.evaluate.bootstrap import paired_ratio
from jaxwbc.sweep import tune as tune_lib
from jaxwbc.sweep.spec import halton

METHODS = ("halton", "random", "cmaes")


def compare(spec: tune_lib.TuneSpec, out: Path, report: dict, tuned, *, progress=True):
    """Run the baselines at `report`'s compute; write their comparison and return it
    (rows: fixed, defaults, gradient, then `METHODS`) with {method: its pick}."""
    budget = report["compute"]["simulated_seconds"]
    methods = {name: search(spec, name, budget, progress=progress) for name in METHODS}
    gradient = {"params": tuned, "settings": spec.population, "simulated_seconds": budget,
                "wall_seconds": report["compute"]["wall_seconds"]}  # fmt: skip
    comparison = _held_out_table(spec, {"gradient": gradient, **methods})
    files.atomic_write(out / "comparison.json", json.dumps(comparison, indent=1))
    files.atomic_write(out / "comparison.md", markdown(comparison))
    return comparison, {name: row["params"] for name, row in methods.items()}


def search(spec: tune_lib.TuneSpec, name: str, budget: float, *, progress=True) -> dict:
    """One baseline (`METHODS`) with `budget` simulated seconds: its pick's `params`, the
    settings it evaluated and its compute (simulated and wall seconds)."""
    from tqdm import tqdm

    _, base, _, _, forward = tune_lib._compiled(spec)
    # a draw is one rollout per plant and reading delay
    duration = tune_lib._duration(spec.scenario, spec.duration) * spec.runs_per_draw
    selection = spec.population * spec.selection_draws * duration
    settings = max(spec.population, int((budget - selection) // (spec.randomisations * duration)))
    selection_keys = tune_lib._keys(spec, tune_lib.SELECTION, 0, spec.selection_draws)
    low, high = tune_lib.start_box(spec)

    def losses_of(unit, index):
        """The robust training loss of (n, d) unit-box points, batches of `population`."""
        z = tune_lib.values_to_unconstrained(spec, low + unit * (high - low))
        keys = tune_lib._keys(spec, tune_lib.SEARCH, index, spec.randomisations)
        values = []
        for begin in range(0, len(z), spec.population):
            chunk = z[begin : begin + spec.population]
            padded = np.concatenate([chunk, np.repeat(chunk[-1:], spec.population - len(chunk), 0)])
            values.append(np.asarray(forward(jnp.asarray(padded), keys)[0])[: len(chunk)])
            bar.update(len(chunk))
        return z, np.concatenate(values)

    began = time.perf_counter()
    bar = tqdm(total=settings, unit="setting", desc=name, disable=not progress)
    z, losses = _SEARCHES[name](spec, losses_of, settings, len(low))
    bar.close()
    finite = np.where(np.isfinite(losses), losses, np.inf)
    best = z[np.argsort(finite)[: spec.population]]
    chosen = np.asarray(forward(jnp.asarray(best), selection_keys)[0])
    pick = best[int(np.argmin(np.where(np.isfinite(chosen), chosen, np.inf)))]
    return {
        "params": tune_lib.from_unconstrained(spec, jnp.asarray(pick), base).validate(),
        "settings": len(z),
        "simulated_seconds": float(duration * (len(z) * spec.randomisations
                                               + spec.population * spec.selection_draws)),
        "wall_seconds": time.perf_counter() - began,
    }  # fmt: skip


def require_cmaes() -> None:
    """Fail at once, before the tuning, when the CMA-ES baseline cannot run."""
    try:
        import cmaes  # noqa: F401
    except ImportError:
        raise ConfigError("method", "cmaes", "needs the cmaes package (a dependency of "
                          "jaxwbc: pip install cmaes)") from None  # fmt: skip


def _halton(spec, losses_of, settings, dimensions):
    return losses_of(halton(settings, dimensions, spec.seed + 1), 0)


def _random(spec, losses_of, settings, dimensions):
    rng = np.random.default_rng(spec.seed + 2)
    return losses_of(rng.uniform(size=(settings, dimensions)), 0)


def _cmaes(spec, losses_of, settings, dimensions):
    """CMA-ES over the unit box (its bounds handling), started at the box's centre with a
    step of a quarter of it; each generation is one batch on fresh draws."""
    from cmaes import CMA

    # Hansen's default population (4 + 3 ln d) at least: below it the library's
    # recombination weights degenerate (cmu = 0 for 3)
    size = max(spec.population, 4 + int(3 * np.log(dimensions)))
    optimizer = CMA(mean=np.full(dimensions, 0.5), sigma=0.25,
                    bounds=np.tile([0.0, 1.0], (dimensions, 1)), population_size=size,
                    seed=spec.seed)  # fmt: skip
    every_z, every_loss = [], []
    for generation in range(max(1, round(settings / size))):  # the budget to half a generation
        unit = np.stack([optimizer.ask() for _ in range(size)])
        z, losses = losses_of(unit, 1 + generation)
        told = np.where(np.isfinite(losses), losses, np.nanmax(np.r_[losses, 1e6]) * 10)
        optimizer.tell(list(zip(unit, told, strict=True)))
        every_z.append(z)
        every_loss.append(losses)
    return np.concatenate(every_z), np.concatenate(every_loss)


_SEARCHES = {"halton": _halton, "random": _random, "cmaes": _cmaes}


def _held_out_table(spec, methods: dict) -> dict:
    """Each method's pick, the defaults and the fixed admittance on the held-out
    draws: per-draw losses, ratios with paired CIs, worst draw, oscillating draws."""
    base = tune_lib._compiled(spec)[1]
    evaluate = tune_lib.held_out_loss(spec)
    rows = {"fixed": {"params": base.fixed_admittance()},
            "defaults": {"params": base}, **methods}  # fmt: skip
    draws = {}
    for name, row in rows.items():
        robust, (losses, metrics) = evaluate(row["params"])
        draws[name] = np.asarray(losses, np.float64)
        row["robust_loss"] = float(robust)
        row["oscillating_draws"] = int(np.sum(np.asarray(metrics.oscillation_time)
                                              > SUSTAINED_SECONDS))  # fmt: skip
    table = {}
    for name, row in rows.items():
        vs_fixed = paired_ratio(draws[name], draws["fixed"], seed=spec.seed)
        gradient_vs = paired_ratio(draws["gradient"], draws[name], seed=spec.seed)
        worst = int(np.argmax(draws[name]))
        table[name] = {
            "settings": row.get("settings"),
            "simulated_seconds": row.get("simulated_seconds"),
            "wall_seconds": row.get("wall_seconds"),
            "mean_loss": float(np.mean(draws[name])),
            "robust_loss": row["robust_loss"],
            "vs_fixed": vs_fixed._asdict(),
            "gradient_vs_this": gradient_vs._asdict(),
            "worst_draw": {"draw": worst, "loss": float(draws[name][worst])},
            "oscillating_draws": row["oscillating_draws"],
            "gains": {n: tune_lib.coordinate_value(n, row["params"]) for n in spec.tune},
        }
    return {"held_out_draws": spec.held_out * spec.runs_per_draw, "plants": list(spec.plants),
            "sensor_delays": list(spec.sensor_delay), "coordinates": list(spec.tune),
            "methods": table}  # fmt: skip


def markdown(comparison: dict) -> str:
    """The comparison as a Markdown table (docs/results.md has one)."""
    n = comparison["held_out_draws"]
    lines = [
        f"{len(comparison['coordinates'])} coordinates; {n} held-out runs on the "
        f"{tune_lib._runs_on(comparison.get('plants', ['kinematic']))}"
        f"{tune_lib._delays_in_words(comparison.get('sensor_delays', [0.0]))}; ratios of mean loss "
        "with paired bootstrap 95% CIs.",
        "",
        "| method | settings | simulated s | wall s | loss / fixed [95% CI] | "
        "gradient / this [95% CI] | robust loss | worst draw | oscillating |",
        "|---|---:|---:|---:|---:|---:|---:|---:|---:|",
    ]
    fmt = lambda r: f"{r['point']:.3f} [{r['ci_low']:.3f}, {r['ci_high']:.3f}]"  # noqa: E731
    for name, row in comparison["methods"].items():
        cells = [name, row["settings"] or "", _number(row["simulated_seconds"]),
                 _number(row["wall_seconds"]), fmt(row["vs_fixed"]),
                 fmt(row["gradient_vs_this"]) if name != "gradient" else "",
                 f"{row['robust_loss']:.4g}",
                 f"{row['worst_draw']['loss']:.4g} (draw {row['worst_draw']['draw']})",
                 f"{row['oscillating_draws']} / {n}"]  # fmt: skip
        lines.append("| " + " | ".join(str(c) for c in cells) + " |")
    return "\n".join(lines) + "\n"


def _number(value) -> str:
    return "" if value is None else f"{value:.0f}"
