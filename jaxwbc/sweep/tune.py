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
         "randomisations", "held_out", "seed", "weights"}  # fmt: skip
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

    @jax.jit
    def update(z, opt_state, keys):
        (value, _), grad = jax.value_and_grad(loss_fn, has_aux=True)(z, keys)
        updates, opt_state = optimizer.update(grad, opt_state, z)
        return z + updates, opt_state, value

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
    best_sweep = None if sweep is None else best_sweep_setting(sweep)
    out.mkdir(parents=True, exist_ok=True)
    provenance.record(out, "tune", spec_text=spec.to_json(), devices=len(jax.devices()))
    loss_fn, base, update, optimizer = _compiled(spec)
    z = jnp.asarray(to_unconstrained(spec, base))
    opt_state = optimizer.init(z)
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
        history.append(float(value))
        _save_checkpoint(checkpoint, spec, z, opt_state, step, history)
        bar.update(1)
        bar.set_postfix(loss=f"{float(value):.4g}")
    bar.close()

    tuned = from_unconstrained(spec, z, base).validate()
    params_file.write(out / "tuned_params.json", tuned)
    report = {"loss": history, "tuned": {n: float(tuned.get(n)) for n in spec.tune}}
    report["held_out"] = _held_out(spec, loss_fn, base, tuned, best_sweep)
    files.atomic_write(out / "report.json", json.dumps(report, indent=1))
    _plot_loss(out / "loss.png", history)
    return report


def best_sweep_setting(sweep: str | Path) -> dict[str, float]:
    """The varied fields of a finished sweep's best `effort_mean` setting.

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
    for name, value in fields.items():
        Params.resolve(name, value)
    return fields


def _held_out(spec: TuneSpec, loss_fn, base, tuned, best_sweep) -> dict:
    """Metrics on operator draws never used in training: defaults, best sweep, tuned."""
    import jax
    import jax.numpy as jnp

    candidates = {"paper_defaults": base, "tuned": tuned}
    if best_sweep is not None:
        dtype = base.admittance.alpha_a.dtype
        candidates["best_sweep"] = base.replace(
            **{k: jnp.asarray(v, dtype) for k, v in best_sweep.items()}
        ).validate()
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


def _plot_loss(path: Path, history) -> None:
    import matplotlib

    matplotlib.use("Agg")
    import matplotlib.pyplot as plt

    fig, ax = plt.subplots(figsize=(6, 3.5), constrained_layout=True)
    ax.plot(np.arange(1, len(history) + 1), history)
    ax.set_xlabel("optimiser step")
    ax.set_ylabel("training loss")
    fig.savefig(path, dpi=100)
    plt.close(fig)
