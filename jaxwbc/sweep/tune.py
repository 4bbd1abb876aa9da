"""Gradient tuning of controller gains through the whole closed loop, with optax.

The loss of a setting is the mean, over a batch of operator randomisations on one
scenario, of

    w_effort effort_mean + w_tracking tracking_error_rms
    + w_tank softplus((eps + tank_margin - tank_min) / tank_margin)   (tank depletion)
    + w_violation (sum of the worst CBF violations)                    (slack use)
    + w_faults qp_faults,

differentiated through the QP's implicit gradient and rematerialised per control step
(`jax.checkpoint`), so memory stays bounded for 20-30 s rollouts. (`qp_faults` is a
count: its gradient is zero; it only shows in the value.) Every optimiser step stays
valid by construction: beta = sigmoid(z), every other tuned gain = softplus(z), and when
both radii are tuned, R2 = R1 + softplus(z), so R1 < R2.

Spec (TOML), every key optional but `tune`:

    scenario = "straight"      # built-in name or scenario file
    plant = "kinematic"        # or "mjx"
    duration = 6.0             # s: override the scenario's duration
    tune = ["alpha_a", "alpha_d", "beta", "eta"]
    steps = 30
    learning_rate = 0.05       # in the unconstrained coordinates z
    optimizer = "adam"         # "adam" or "sgd"
    randomisations = 4         # operator draws per step (a new draw every step)
    held_out = 8               # draws never used in training, for the final report
    seed = 0
    [weights]
    effort = 1.0
    tracking = 10.0
    tank = 10.0
    violation = 1e3
    faults = 1.0
    tank_margin = 0.5          # J

Output directory: checkpoint.npz (z, optimiser state, step, loss history, written
atomically after every step; `--resume` continues from it), tuned_params.json (loadable
by `jaxwbc export --params`), report.json (loss curve, tuned gains, held-out metrics of
the paper defaults, the best sweep setting if `--sweep DIR` is given, and the tuned
gains) and loss.png.
"""

from __future__ import annotations

import dataclasses
import functools
import json
from pathlib import Path

import numpy as np

from jaxwbc import files, params_file, provenance, tables
from jaxwbc.errors import ConfigError
from jaxwbc.sim.plant import DEFAULT_PLANT

_KEYS = {"scenario", "plant", "duration", "tune", "steps", "learning_rate", "optimizer",
         "randomisations", "held_out", "seed", "weights", "loss", "population", "start",
         "evaluation_draws"}  # fmt: skip
# Where a population's starts are placed (Halton points), unless the spec's [start] says.
START_RANGES = {
    "alpha_a": (0.5, 20.0), "alpha_d": (0.5, 40.0), "beta": (0.05, 0.95), "eta": (0.02, 2.0),
    "inner_radius": (0.3, 0.45), "outer_radius": (0.9, 1.2), "gain_safety": (0.5, 5.0),
    "gain_inner_cylinder": (1.0, 10.0), "gain_outer_cylinder": (1.0, 10.0),
    "gain_joint_limits": (1.0, 10.0),
}  # fmt: skip
_WEIGHTS = {"effort": 1.0, "tracking": 10.0, "tank": 10.0, "violation": 1e3, "faults": 1.0,
            "tank_margin": 0.5}  # fmt: skip
TUNABLE = (
    "alpha_a", "alpha_d", "beta", "eta", "inner_radius", "outer_radius",
    "gain_safety", "gain_inner_cylinder", "gain_outer_cylinder", "gain_joint_limits",
)  # fmt: skip


@dataclasses.dataclass(frozen=True)
class TuneSpec:
    scenario: str = "straight"
    plant: str = DEFAULT_PLANT
    duration: float | None = 6.0
    tune: tuple[str, ...] = ("alpha_a", "alpha_d", "beta", "eta")
    steps: int = 30
    learning_rate: float = 0.05
    optimizer: str = "adam"
    randomisations: int = 4
    held_out: int = 8
    seed: int = 0
    weights: tuple[tuple[str, float], ...] = tuple(_WEIGHTS.items())
    loss: tuple[tuple[str, float], ...] = ()  # extra terms: (Metrics field, weight)
    population: int = 1  # starts descended at once (1: from the paper defaults)
    start: tuple[tuple[str, float, float], ...] = ()  # (field, low, high) of the starts
    evaluation_draws: int = 0  # held-out draws of the final paired evaluation (0: none)

    def to_json(self) -> str:
        return json.dumps(dataclasses.asdict(self), sort_keys=True)


def from_dict(data: dict, source: str = "tuning spec") -> TuneSpec:
    from jaxwbc.sim.plant import PLANTS

    tables.require_kind(data, "tune", source)
    top = tables.Table(data, allowed=_KEYS)
    raw = top.get("tune", list(TuneSpec.tune))
    if not isinstance(raw, list) or not raw or len(set(map(str, raw))) != len(raw):
        raise ConfigError("tune", raw, "a non-empty list of distinct fields")
    for name in raw:
        if name not in TUNABLE:
            raise ConfigError("tune", name, f"fields among {TUNABLE}")
    weights_table = top.table("weights", _WEIGHTS)
    weights = {key: weights_table.number(key, default, ge=0) for key, default in _WEIGHTS.items()}
    if weights["tank_margin"] <= 0:
        raise ConfigError("weights.tank_margin", weights["tank_margin"], "must be > 0 (J)")
    duration = top.get("duration", TuneSpec.duration)
    from jaxwbc.sim.metrics import Metrics

    scalar_metrics = [
        n for n in Metrics._fields if n not in ("joint_speed_peak", "wheel_speed_peak")
    ]
    loss_table = top.table("loss", scalar_metrics)
    loss = tuple(sorted((k, loss_table.number(k, None, ge=0)) for k in loss_table.data))
    population = top.integer("population", 1, ge=1)
    start_table = top.table("start", raw)
    start = []
    for name in raw:
        low, high = START_RANGES[name]
        if name in start_table:
            bounds = tables.Table(start_table.get(name), f"start.{name}.", {"low", "high"})
            low, high = bounds.number("low", low), bounds.number("high", high)
            if not low < high:
                raise ConfigError(f"start.{name}.high", high, f"must be > low = {low}")
        start.append((name, low, high))
    return TuneSpec(
        scenario=top.string("scenario", TuneSpec.scenario),
        plant=top.choice("plant", DEFAULT_PLANT, PLANTS),
        duration=None if duration is None else top.number("duration", duration, gt=0),
        tune=tuple(raw),
        steps=top.integer("steps", TuneSpec.steps, ge=1),
        learning_rate=top.number("learning_rate", TuneSpec.learning_rate, gt=0),
        optimizer=top.choice("optimizer", TuneSpec.optimizer, ("adam", "sgd")),
        randomisations=top.integer("randomisations", TuneSpec.randomisations, ge=1),
        held_out=top.integer("held_out", TuneSpec.held_out, ge=1),
        seed=top.integer("seed", TuneSpec.seed, ge=0),
        weights=tuple(sorted(weights.items())),
        loss=loss,
        population=population,
        start=tuple(start),
        evaluation_draws=top.integer("evaluation_draws", 0, ge=0),
    )


def load(path: str | Path | None) -> TuneSpec:
    if path is None:
        return TuneSpec()
    return from_dict(files.read_toml(path, "tuning spec"), str(path))


# --- reparameterisation ------------------------------------------------------------------


def _softplus_inverse(y):
    return y + np.log(-np.expm1(-y))


def to_unconstrained(spec: TuneSpec, params) -> np.ndarray:
    """z such that `from_unconstrained(spec, z, params)` returns `params`' tuned gains."""
    z = []
    for name in spec.tune:
        value = float(params.get(name))
        if name == "beta":
            z.append(np.log(value / (1 - value)))
        elif name == "outer_radius" and "inner_radius" in spec.tune:
            z.append(_softplus_inverse(value - float(params.get("inner_radius"))))
        else:
            z.append(_softplus_inverse(max(value, 1e-6)))
    return np.asarray(z)


def population_starts(spec: TuneSpec, params) -> np.ndarray:
    """(population, tuned) starting z: the paper defaults for a population of 1, else
    scrambled Halton points over the `start` ranges (each start a valid setting)."""
    if spec.population == 1:
        return to_unconstrained(spec, params)[None, :]
    from jaxwbc.sweep.spec import halton

    unit = halton(spec.population, len(spec.tune), spec.seed)
    starts = []
    for row in unit:
        values = {
            name: low + u * (high - low)
            for (name, low, high), u in zip(spec.start, row, strict=True)
        }
        if "inner_radius" in values and "outer_radius" in values:
            values["outer_radius"] = max(values["outer_radius"], values["inner_radius"] + 0.05)
        starts.append(to_unconstrained(spec, params.replace(**values)))
    return np.stack(starts)


def from_unconstrained(spec: TuneSpec, z, params):
    """`params` with the tuned gains set from z: always a valid setting."""
    import jax
    import jax.numpy as jnp

    values = {}
    for i, name in enumerate(spec.tune):
        if name == "beta":
            values[name] = jax.nn.sigmoid(z[i])
        else:
            values[name] = jax.nn.softplus(z[i])
    if "outer_radius" in values and "inner_radius" in values:
        values["outer_radius"] = values["inner_radius"] + values["outer_radius"]
    dtype = params.admittance.alpha_a.dtype
    return params.replace(**{k: jnp.asarray(v, dtype) for k, v in values.items()})


# --- loss ----------------------------------------------------------------------------


def make_loss(spec: TuneSpec):
    """loss(z, keys) -> (scalar, metrics): the mean loss over the keys' operators."""
    import jax
    import jax.numpy as jnp

    from jaxwbc.control.controller import Params
    from jaxwbc.sim import loop
    from jaxwbc.sim import scenario as scenario_lib
    from jaxwbc.sim.plant import make_plant

    scenario = scenario_lib.load(spec.scenario)
    if spec.duration is not None:
        scenario = scenario.replace(duration=spec.duration)
    plant = make_plant(spec.plant)
    base = Params.default()
    w = dict(spec.weights)

    def one(params, key):
        metrics = loop.rollout(scenario, params, plant, key, checkpoint=True)[0]
        violation = (
            metrics.violation_safety
            + metrics.violation_inner_cylinder
            + metrics.violation_outer_cylinder
            + metrics.violation_joint_limits
        )
        depletion = jax.nn.softplus(
            (params.tank.energy_min + w["tank_margin"] - metrics.tank_min) / w["tank_margin"]
        )
        loss = (w["effort"] * metrics.effort_mean + w["tracking"] * metrics.tracking_error_rms
                + w["tank"] * depletion + w["violation"] * violation
                + w["faults"] * metrics.qp_faults.astype(depletion.dtype))  # fmt: skip
        for name, weight in spec.loss:
            value = getattr(metrics, name).astype(depletion.dtype)
            # not finished (inf) counts as the whole run; a never-entered stop as 0
            value = jnp.where(jnp.isfinite(value), value, scenario.duration)
            loss = loss + weight * value
        return loss, metrics

    def loss(z, keys):
        params = from_unconstrained(spec, z, base)
        losses, metrics = jax.vmap(lambda key: one(params, key))(keys)
        return jnp.mean(losses), metrics

    return loss, base, scenario, plant


def _keys(spec: TuneSpec, purpose: int, index: int, count: int):
    import jax

    root = jax.random.fold_in(jax.random.key(spec.seed), purpose)
    return jax.random.split(jax.random.fold_in(root, index), count)


def _optimizer(spec: TuneSpec):
    import optax

    if spec.optimizer == "sgd":
        return optax.sgd(spec.learning_rate)
    return optax.adam(spec.learning_rate)


def _save_checkpoint(path: Path, spec: TuneSpec, z, opt_state, step, history) -> None:
    import jax

    leaves = jax.tree.leaves(opt_state)
    optimiser = {f"opt_{i}": np.asarray(leaf) for i, leaf in enumerate(leaves)}
    files.atomic_savez(path, spec=np.asarray(spec.to_json()), z=np.asarray(z), step=step,
                       history=np.asarray(history, np.float64), **optimiser)  # fmt: skip


@functools.cache
def _compiled(spec: TuneSpec):
    """(loss, base params, jitted update, optimizer): one compile per spec and process."""
    import jax

    loss_fn, base, _, _ = make_loss(spec)
    optimizer = _optimizer(spec)

    def one(z, opt_state, keys):
        (value, _), grad = jax.value_and_grad(loss_fn, has_aux=True)(z, keys)
        updates, opt_state = optimizer.update(grad, opt_state, z)
        return z + updates, opt_state, value

    # every start of the population takes its own step on the same draws
    update = jax.jit(jax.vmap(one, in_axes=(0, 0, None)))
    return loss_fn, base, update, optimizer


def tune(
    spec: TuneSpec,
    out: str | Path,
    *,
    resume: bool = False,
    sweep: str | None = None,
    progress: bool = True,
) -> dict:
    """Run (or continue) a tuning; write the outputs (module docstring); return the report."""
    import jax
    import jax.numpy as jnp
    from tqdm import tqdm

    out = Path(out)
    best_sweep = None if sweep is None else best_sweep_params(sweep)
    out.mkdir(parents=True, exist_ok=True)
    provenance.record(out, "tune", spec_text=spec.to_json(), devices=len(jax.devices()))
    loss_fn, base, update, optimizer = _compiled(spec)
    z = jnp.asarray(population_starts(spec, base))
    opt_state = jax.vmap(optimizer.init)(z)
    step, history = 0, []
    checkpoint = out / "checkpoint.npz"
    if checkpoint.exists():
        if not resume:
            raise ConfigError("--out", str(out), "holds a tuning already: pass --resume")
        saved = np.load(checkpoint)
        if str(saved["spec"]) != spec.to_json():
            raise ConfigError("--resume", str(out), "the spec differs from the checkpoint's")
        z = jnp.asarray(saved["z"])
        treedef = jax.tree.structure(opt_state)
        opt_state = jax.tree.unflatten(
            treedef, [jnp.asarray(saved[f"opt_{i}"]) for i in range(treedef.num_leaves)]
        )
        step, history = int(saved["step"]), list(saved["history"])

    bar = tqdm(total=spec.steps, initial=step, unit="step", disable=not progress)
    while step < spec.steps:
        z, opt_state, value = update(z, opt_state, _keys(spec, 0, step, spec.randomisations))
        step += 1
        history.append(np.asarray(value, np.float64).tolist())
        _save_checkpoint(checkpoint, spec, z, opt_state, step, history)
        bar.update(1)
        bar.set_postfix(loss=f"{float(np.min(value)):.4g}")
    bar.close()

    final = np.asarray(history[-1]) if history else np.zeros(len(z))
    best = int(np.argmin(final))
    tuned = from_unconstrained(spec, z[best], base).validate()
    params_file.write(out / "tuned_params.json", tuned)
    curve = [float(np.min(losses)) for losses in history]
    report = {"loss": curve, "tuned": {n: float(tuned.get(n)) for n in spec.tune}}
    if spec.population > 1:
        optima = [from_unconstrained(spec, z[i], base) for i in range(len(z))]
        report["population"] = {
            "starts": spec.population,
            "best_start": best,
            "final_loss": {"min": float(final.min()), "median": float(np.median(final)),
                           "max": float(final.max())},
            "optima": {n: {"min": float(min(o.get(n) for o in optima)),
                           "median": float(np.median([float(o.get(n)) for o in optima])),
                           "max": float(max(o.get(n) for o in optima))} for n in spec.tune},
        }  # fmt: skip
    report["held_out"] = _held_out(spec, loss_fn, base, tuned, best_sweep)
    if spec.evaluation_draws:
        report["evaluation"] = _evaluation(spec, out, base, tuned, best_sweep)
    files.atomic_write(out / "report.json", json.dumps(report, indent=1))
    _plot_loss(out / "loss.png", history)
    return report


def best_sweep_params(sweep: str | Path):
    """The paper defaults with a finished sweep's best `effort_mean` setting (validated).

    Read before the first optimiser step, so a wrong `--sweep DIR` fails at once.
    """
    from jaxwbc.control.controller import Params

    path = Path(sweep) / "summary.json"
    summary = files.read_json(path, "sweep summary (is --sweep a finished sweep directory?)")
    try:
        best = summary["best"]["effort_mean"]
    except (KeyError, TypeError):
        raise ConfigError(
            "--sweep", str(sweep), "a sweep summary with a best effort_mean"
        ) from None
    fields = {k: v for k, v in best.items() if k not in ("setting", "value")}
    return Params.default(**fields)


def _held_out(spec: TuneSpec, loss_fn, base, tuned, best_sweep) -> dict:
    """Metrics on operator draws never used in training: defaults, best sweep, tuned."""
    import jax
    import jax.numpy as jnp

    candidates = {"paper_defaults": base, "tuned": tuned}
    if best_sweep is not None:
        candidates["best_sweep"] = best_sweep
    keys = _keys(spec, 1, 0, spec.held_out)
    evaluate = jax.jit(lambda z: loss_fn(z, keys))
    result = {}
    for name, params in candidates.items():
        loss, metrics = evaluate(jnp.asarray(to_unconstrained(spec, params)))
        result[name] = {"loss": float(loss)} | {
            field: float(np.mean(value)) for field, value in metrics._asdict().items()
            if np.ndim(value) == 1
        }  # fmt: skip
    return result


def _evaluation(spec: TuneSpec, out: Path, base, tuned, best_sweep) -> dict:
    """`jaxwbc evaluate` of fixed, paper defaults, best sweep and tuned on held-out draws."""

    from jaxwbc.evaluate import run as evaluate_lib

    named = {"fixed": base.fixed_admittance(), "paper_defaults": base}
    if best_sweep is not None:
        named["best_sweep"] = best_sweep
    named["tuned"] = tuned
    evaluation = {
        "preset": "default", "plant": spec.plant, "draws": spec.evaluation_draws,
        "seed": spec.seed + 1_000_003,  # never the training draws' stream
        "resamples": 2000,
        "scenarios": [{"name": spec.scenario, "operator": None, "duration": spec.duration}],
    }  # fmt: skip
    report = evaluate_lib.evaluate_controllers(evaluation, out / "evaluation", named)
    return next(iter(report.values()))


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
