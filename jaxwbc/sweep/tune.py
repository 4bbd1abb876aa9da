"""Gradient tuning of controller gains through the whole closed loop, with optax.

The loss of a setting is the mean, over a batch of operator randomisations on one
scenario, of

    w_effort effort_mean + w_tracking tracking_error_rms
    + w_tank softplus((eps + tank_margin - tank_min) / tank_margin)   (tank depletion)
    + w_violation (sum of the worst CBF violations)                    (slack use)
    + w_faults qp_faults
    + sum over the spec's [loss] table of weight x metric (a time metric of a run that
      did not finish counts the whole duration),

(`loss_of_metrics`, the one definition: the descent and the ranking of a sweep by
`--sweep DIR` both use it), differentiated through the QP's implicit gradient and
rematerialised per control step (`jax.checkpoint`), so memory stays bounded for 20-30 s
rollouts. (`qp_faults` is a count: its gradient is zero; it only shows in the value.)
Every optimiser step stays valid by construction: beta = sigmoid(z), every other tuned
gain = softplus(z), and when both radii are tuned, R2 = R1 + softplus(z), so R1 < R2.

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
    [loss]                     # extra terms: any scalar Metrics field and its weight
    effort_impulse = 0.1
    population = 1             # starts descended at once (Halton over [start.FIELD])
    evaluation_draws = 0       # held-out draws of the final paired evaluation

Output directory: checkpoint.npz (z, optimiser state, step, loss history, written
atomically after every step; `--resume` continues from it), tuned_params.json (loadable
by `jaxwbc export --params`), report.json (loss curve, tuned gains, the population's
spread, held-out metrics of the paper defaults, the best sweep setting if `--sweep DIR`
is given (the sweep's setting of least loss, `best_sweep`), and the tuned gains),
loss.png, and with `evaluation_draws` evaluation/ (`jaxwbc evaluate`'s files).
"""

from __future__ import annotations

import csv
import dataclasses
import functools
import io
import json
from collections.abc import Mapping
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


def loss_of_metrics(spec: TuneSpec, metrics: Mapping, energy_min, duration):
    """The loss of runs from their metrics: the module docstring's sum plus the spec's
    `[loss]` terms. The one definition of the loss: the descent applies it to a rollout's
    `Metrics` (traced), `best_sweep` to a sweep's results.csv columns (elementwise).

    Args:
        spec: the tuning spec (its `weights` and `loss`).
        metrics: {Metrics field: value}, each a scalar or a (settings,) column.
        energy_min: J, the tank's floor eps, broadcastable to the metrics.
        duration: s, what a time metric of a run that did not finish (inf) counts.

    Returns:
        The loss, shaped as the metrics.
    """
    import jax
    import jax.numpy as jnp

    w = dict(spec.weights)
    get = lambda name: jnp.asarray(metrics[name])  # noqa: E731
    dtype = get("effort_mean").dtype
    violation = sum(get(f"violation_{barrier}") for barrier in
                    ("safety", "inner_cylinder", "outer_cylinder", "joint_limits"))  # fmt: skip
    margin = w["tank_margin"]
    depletion = jax.nn.softplus((energy_min + margin - get("tank_min")) / margin)
    loss = (w["effort"] * get("effort_mean") + w["tracking"] * get("tracking_error_rms")
            + w["tank"] * depletion + w["violation"] * violation
            + w["faults"] * get("qp_faults").astype(dtype))  # fmt: skip
    for name, weight in spec.loss:
        value = get(name).astype(dtype)
        # not finished (inf) counts as the whole run; a never-entered stop as 0
        value = jnp.where(jnp.isfinite(value), value, duration)
        loss = loss + weight * value
    return loss


def make_loss(spec: TuneSpec):
    """(loss(z, keys), loss_of_params(params, keys), paper defaults): each returns
    (the mean loss over the keys' operators, their metrics)."""
    import jax
    import jax.numpy as jnp

    from jaxwbc.control.controller import Params
    from jaxwbc.sim import loop

    scenario, plant = _scenario_and_plant(spec)
    base = Params.default()

    def one(params, key):
        metrics = loop.rollout(scenario, params, plant, key, checkpoint=True)[0]
        loss = loss_of_metrics(spec, metrics._asdict(), params.tank.energy_min, scenario.duration)
        return loss, metrics

    def loss_of_params(params, keys):
        losses, metrics = jax.vmap(lambda key: one(params, key))(keys)
        return jnp.mean(losses), metrics

    def loss(z, keys):
        return loss_of_params(from_unconstrained(spec, z, base), keys)

    return loss, loss_of_params, base


def _scenario_and_plant(spec: TuneSpec):
    from jaxwbc.sim import scenario as scenario_lib
    from jaxwbc.sim.plant import make_plant

    scenario = scenario_lib.load(spec.scenario)
    if spec.duration is not None:
        scenario = scenario.replace(duration=spec.duration)
    return scenario, make_plant(spec.plant)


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

    loss_fn, _, base = make_loss(spec)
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
    swept = None if sweep is None else best_sweep(spec, sweep)
    out.mkdir(parents=True, exist_ok=True)
    provenance.record(out, "tune", spec_text=spec.to_json(), devices=len(jax.devices()))
    _, base, update, optimizer = _compiled(spec)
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
    candidates = {"paper_defaults": base}
    if swept is not None:
        candidates["best_sweep"] = swept[0]
        report["best_sweep"] = swept[1]
    candidates["tuned"] = tuned
    report["held_out"] = _held_out(spec, make_loss(spec)[1], candidates)
    if spec.evaluation_draws:
        report["evaluation"] = _evaluation(spec, out, candidates)
    files.atomic_write(out / "report.json", json.dumps(report, indent=1))
    _plot_loss(out / "loss.png", history)
    return report


def best_sweep(spec: TuneSpec, sweep: str | Path):
    """(Params, record) of the finished sweep's setting that minimises `spec`'s loss.

    The loss is `loss_of_metrics` on the sweep's results.csv columns, so the sweep is
    ranked by what the tuning minimises. A sweep's metrics are means over its
    randomisations (one: the nominal operator), so with more than one the sweep's value
    is the loss of the mean metrics: the same as the mean loss for the linear terms, not
    for the tank penalty or a run that did not finish. The sweep must have run the same
    scenario, duration and plant as `spec` (else `ConfigError` naming both). Read before
    the first optimiser step, so a wrong `--sweep DIR` fails at once.
    """
    import jax

    from jaxwbc.sweep import spec as sweep_spec_lib

    folder = Path(sweep)
    text = files.read_text(folder / "spec.json", "sweep spec (is --sweep a sweep directory?)")
    swept = sweep_spec_lib.Spec.from_json(text)
    theirs = _runs(swept.scenario, swept.duration, swept.plant)
    ours = _runs(spec.scenario, spec.duration, spec.plant)
    if theirs != ours:
        raise ConfigError(
            "--sweep",
            str(sweep),
            f"the sweep ran {theirs}, the tuning spec runs {ours}; rank a sweep of the same runs",
        )
    columns = _read_columns(folder / "results.csv", swept.settings)
    batch = sweep_spec_lib.batch_params(swept)
    eps, duration = np.asarray(batch.tank.energy_min), _duration(spec.scenario, spec.duration)
    losses = np.asarray(loss_of_metrics(spec, columns, eps, duration))
    if not np.isfinite(losses).any():
        raise ConfigError("--sweep", str(sweep), "no setting with a finite loss")
    pick = int(np.nanargmin(np.where(np.isfinite(losses), losses, np.nan)))
    params = jax.tree.map(lambda x: x[pick], batch)
    record = {"directory": str(sweep), "settings": swept.settings, "setting": pick,
              "loss": float(losses[pick]),
              **{axis.field: float(params.get(axis.field)) for axis in swept.axes}}  # fmt: skip
    return params, record


def _duration(scenario: str, duration: float | None) -> float:
    """s: a spec's duration, or its scenario's when the spec does not override it."""
    from jaxwbc.sim import scenario as scenario_lib

    return float(scenario_lib.load(scenario).duration if duration is None else duration)


def _runs(scenario: str, duration: float | None, plant: str) -> str:
    """What a spec simulates, in words: the scenario, its duration (s), the plant."""
    return f"scenario {scenario!r} for {_duration(scenario, duration):g} s on the {plant} plant"


def _read_columns(path: Path, settings: int) -> dict[str, np.ndarray]:
    """{column: (settings,) float64} of a finished sweep's results.csv."""
    rows = list(csv.DictReader(io.StringIO(files.read_text(path, "sweep results"))))
    if len(rows) != settings:
        raise ConfigError("--sweep", str(path.parent), f"{len(rows)} of {settings} settings: "
                          "finish it first (jaxwbc sweep --resume)")  # fmt: skip
    return {name: np.array([float(row[name]) for row in rows]) for name in rows[0]}


def _held_out(spec: TuneSpec, loss_of_params, candidates: dict) -> dict:
    """Loss and mean metrics of each {name: Params} on draws never used in training."""
    import jax

    keys = _keys(spec, 1, 0, spec.held_out)
    evaluate = jax.jit(lambda params: loss_of_params(params, keys))
    result = {}
    for name, params in candidates.items():
        loss, metrics = evaluate(params)
        result[name] = {"loss": float(loss)} | {
            field: float(np.mean(value)) for field, value in metrics._asdict().items()
            if np.ndim(value) == 1
        }  # fmt: skip
    return result


def _evaluation(spec: TuneSpec, out: Path, candidates: dict) -> dict:
    """`jaxwbc evaluate` of fixed and each {name: Params} on held-out draws."""
    from jaxwbc.evaluate import run as evaluate_lib

    named = {"fixed": candidates["paper_defaults"].fixed_admittance(), **candidates}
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
