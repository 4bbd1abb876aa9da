"""Run a sweep in chunks of vmapped rollouts; resumable, every setting exactly once.

Output directory:

    spec.json              the canonical spec the directory was started with
    chunks/chunk_NNNNN.npz one per finished chunk, written atomically (temp + rename)
    results.csv            one row per setting: index, every varied field, every metric
    summary.json           best setting per metric; Pareto front of effort vs safety
    plots/                 each metric against each varied field (PNG)

A chunk is either complete on disk or absent, so an interrupted sweep (Ctrl-C,
kill -9) restarted with `resume=True` computes exactly the missing chunks; the table is
assembled from the chunk files, in setting order, so nothing is lost or duplicated.
All chunks have the same size (the last is padded with copies of its final setting,
which are dropped), so one compiled function serves every chunk.
"""

from __future__ import annotations

import csv
import functools
import io
import json
import math
import time
from pathlib import Path

import numpy as np

from jaxwbc import files
from jaxwbc.errors import ConfigError
from jaxwbc.sweep.spec import Spec

# Metrics where larger is better; every other metric is minimised.
MAXIMISED = {"distance_min", "tank_min"}
SAFETY_TOLERANCE = 1e-6  # m^2: worst CBF violation that still counts as safe


def _metric_columns(metrics) -> dict[str, np.ndarray]:
    """Flatten a batch of Metrics into (settings,) columns (vector metrics split)."""
    columns = {}
    for name, value in metrics._asdict().items():
        value = np.asarray(value)
        if value.ndim == 1:
            columns[name] = value
        else:
            for i in range(value.shape[1]):
                columns[f"{name}_{i}"] = value[:, i]
    return columns


def _evaluator(spec: Spec, devices):
    """The compiled chunk function: Params batch (chunk,) -> Metrics batch (chunk,).

    Cached on what it depends on, so a resumed or repeated sweep in the same process
    reuses the compiled function instead of compiling again.
    """
    return _cached_evaluator(
        spec.scenario, spec.plant, spec.duration, spec.randomisations, tuple(devices)
    )


@functools.cache
def _cached_evaluator(scenario_name, plant_name, duration, randomisations, devices):
    import jax
    import jax.numpy as jnp

    from jaxwbc.sim import scenario as scenario_lib
    from jaxwbc.sim.batch import batched
    from jaxwbc.sim.loop import rollout
    from jaxwbc.sim.plant import make_plant

    scenario = scenario_lib.load(scenario_name)
    if duration is not None:
        scenario = scenario.replace(duration=duration)
    plant = make_plant(plant_name)

    def one(params, keys):
        if randomisations == 1:
            return rollout(scenario, params, plant)[0]
        metrics = jax.vmap(lambda key: rollout(scenario, params, plant, key)[0])(keys)
        return jax.tree.map(lambda x: jnp.mean(x, axis=0), metrics)

    return batched(one, list(devices)), scenario


def _keys(spec: Spec, indices: np.ndarray):
    import jax

    root = jax.random.key(spec.seed)
    per_setting = jax.vmap(
        lambda i: jax.random.split(jax.random.fold_in(root, i), spec.randomisations)
    )
    return per_setting(np.asarray(indices))


def run(spec: Spec, out: str | Path, *, resume: bool = False, progress: bool = True) -> Path:
    """Run (or finish) the sweep `spec` into the directory `out`; return results.csv."""
    import jax

    from jaxwbc.sweep.spec import batch_params

    out = Path(out)
    chunks_dir = out / "chunks"
    spec_file = out / "spec.json"
    if spec_file.exists():
        if not resume:
            raise ConfigError(
                "--out", str(out), "holds a sweep already: pass --resume or a new directory"
            )
        if spec_file.read_text() != spec.to_json():
            raise ConfigError(
                "--resume",
                str(out),
                "the spec differs from the one this directory was started with",
            )
    chunks_dir.mkdir(parents=True, exist_ok=True)
    files.atomic_write(spec_file, spec.to_json())

    devices = jax.devices()
    chunk = math.ceil(min(spec.chunk, spec.settings) / len(devices)) * len(devices)
    n_chunks = math.ceil(spec.settings / chunk)
    params = batch_params(spec)
    pending = [c for c in range(n_chunks) if not _chunk_path(chunks_dir, c).exists()]

    if pending:
        evaluate, _ = _evaluator(spec, devices)
        bar = _progress(spec.settings, n_chunks - len(pending), chunk, progress)
        for c in pending:
            indices = np.minimum(np.arange(c * chunk, (c + 1) * chunk), spec.settings - 1)
            batch = jax.tree.map(lambda x, i=indices: x[i], params)
            metrics = jax.device_get(evaluate(batch, _keys(spec, indices)))
            valid = np.arange(c * chunk, min((c + 1) * chunk, spec.settings))
            columns = {k: v[: valid.size] for k, v in _metric_columns(metrics).items()}
            _write_chunk(_chunk_path(chunks_dir, c), valid, columns)
            bar(valid.size)
    return _assemble(spec, out, params, n_chunks)


def _chunk_path(folder: Path, index: int) -> Path:
    return folder / f"chunk_{index:05d}.npz"


def _write_chunk(path: Path, indices: np.ndarray, columns: dict) -> None:
    """One chunk file: the settings' indices and their metric columns."""
    files.atomic_savez(path, setting=indices, **columns)


def _progress(total: int, done_chunks: int, chunk: int, enabled: bool):
    from tqdm import tqdm

    bar = tqdm(total=total, unit="setting", disable=not enabled, smoothing=0.3)
    bar.update(min(done_chunks * chunk, total))
    started = time.perf_counter()
    fresh = [0]

    def update(n):
        fresh[0] += n
        bar.update(n)
        bar.set_postfix(settings_per_s=f"{fresh[0] / (time.perf_counter() - started):.1f}")
        if bar.n >= total:
            bar.close()

    return update


def _assemble(spec: Spec, out: Path, params, n_chunks: int) -> Path:
    parts = [np.load(_chunk_path(out / "chunks", c)) for c in range(n_chunks)]
    setting = np.concatenate([p["setting"] for p in parts])
    if not np.array_equal(setting, np.arange(spec.settings)):
        raise RuntimeError(f"{out}: chunk files do not cover every setting exactly once")
    metric_names = [k for k in parts[0].files if k != "setting"]
    metrics = {k: np.concatenate([p[k] for p in parts]) for k in metric_names}
    varied = {axis.field: np.asarray(params.get(axis.field)) for axis in spec.axes}
    table = out / "results.csv"
    text = io.StringIO()
    writer = csv.writer(text, lineterminator="\r\n")
    writer.writerow(["setting", *varied, *metrics])
    for i in range(spec.settings):
        writer.writerow(
            [i, *(repr(float(v[i])) for v in varied.values()),
             *(repr(float(m[i])) for m in metrics.values())]
        )  # fmt: skip
    files.atomic_write(table, text.getvalue())
    eps = np.asarray(params.tank.energy_min)
    summary = summarise(varied, metrics, eps)
    files.atomic_write(out / "summary.json", json.dumps(summary, indent=2))
    _plots(out / "plots", varied, metrics, grid=spec.design == "grid")
    return table


def summarise(varied: dict, metrics: dict, eps: np.ndarray) -> dict:
    """Best setting per metric; Pareto front of effort vs safety margin.

    The front is taken among the settings that stayed passive (tank never below eps)
    and safe (no CBF violation beyond SAFETY_TOLERANCE, no QP fault): minimise
    `effort_mean`, maximise `distance_min`.
    """
    best = {}
    for name, values in metrics.items():
        finite = np.where(np.isfinite(values))[0]
        if finite.size == 0:
            continue
        pick = finite[np.argmax(values[finite]) if name in MAXIMISED else np.argmin(values[finite])]
        best[name] = {"setting": int(pick), "value": float(values[pick]),
                      **{k: float(v[pick]) for k, v in varied.items()}}  # fmt: skip
    violation = sum(metrics[k] for k in metrics if k.startswith("violation_"))
    ok = (metrics["tank_min"] >= eps - 1e-9) & (violation <= SAFETY_TOLERANCE)
    ok &= metrics["qp_faults"] == 0
    candidates = np.where(ok)[0]
    effort, margin = metrics["effort_mean"][candidates], metrics["distance_min"][candidates]
    front = [
        int(i)
        for i, e, d in zip(candidates, effort, margin, strict=True)
        if not np.any((effort <= e) & (margin >= d) & ((effort < e) | (margin > d)))
    ]
    front.sort(key=lambda i: metrics["effort_mean"][i])
    return {
        "settings": int(next(iter(metrics.values())).shape[0]),
        "passive_and_safe": int(candidates.size),
        "best": best,
        "pareto_effort_vs_distance": [
            {
                "setting": i,
                "effort_mean": float(metrics["effort_mean"][i]),
                "distance_min": float(metrics["distance_min"][i]),
                **{k: float(v[i]) for k, v in varied.items()},
            }
            for i in front
        ],
    }


def _plots(folder: Path, varied: dict, metrics: dict, grid: bool = False) -> None:
    import matplotlib

    matplotlib.use("Agg")
    import matplotlib.pyplot as plt

    folder.mkdir(exist_ok=True)
    shown = [m for m in ("effort_mean", "effort_p95", "tracking_error_rms", "tank_min",
                         "distance_min", "jerk_rms") if m in metrics]  # fmt: skip
    for field, values in varied.items():
        fig, axes = plt.subplots(2, 3, figsize=(12, 6), constrained_layout=True)
        for ax, name in zip(axes.ravel(), shown, strict=False):
            ax.scatter(values, metrics[name], s=4, alpha=0.6)
            ax.set_xlabel(field)
            ax.set_ylabel(name)
        fig.savefig(folder / f"{field}.png", dpi=90)
        plt.close(fig)
    if grid and len(varied) == 2:  # a 2-D grid: heat maps of the main metrics
        (x_name, x), (y_name, y) = varied.items()
        xs, ys = np.unique(x), np.unique(y)
        fig, axes = plt.subplots(1, 3, figsize=(14, 4), constrained_layout=True)
        for ax, name in zip(axes, ("effort_mean", "distance_min", "tank_min"), strict=True):
            image = np.full((ys.size, xs.size), np.nan)
            image[np.searchsorted(ys, y), np.searchsorted(xs, x)] = metrics[name]
            shown_image = ax.imshow(image, origin="lower", aspect="auto",
                                    extent=(xs[0], xs[-1], ys[0], ys[-1]))  # fmt: skip
            fig.colorbar(shown_image, ax=ax, label=name)
            ax.set_xlabel(x_name)
            ax.set_ylabel(y_name)
        fig.savefig(folder / "heatmap.png", dpi=90)
        plt.close(fig)
