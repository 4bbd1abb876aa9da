"""Run a sweep in chunks of vmapped rollouts; resumable, every setting exactly once.

Output directory:

    spec.json              the canonical spec the directory was started with
    run.json               provenance of the last driver started on it (`jaxwbc.provenance`)
    chunks/chunk_NNNNN.npz one per finished chunk, written atomically (temp + rename)
    chunks/*.claim         chunks being computed, with their owner (`claims`)
    chunks.log             one JSON line per computed chunk: who, where, how long
    results.csv            one row per setting: index, every varied field, every metric
    summary.json           best setting per metric; Pareto front of effort vs safety
    plots/                 each metric against each varied field (PNG)

Exactly once: a chunk is either complete on disk or absent, and a driver claims a chunk
before computing it (`jaxwbc.sweep.claims`), so an interrupted sweep (Ctrl-C, kill -9)
restarted with `resume=True` computes exactly the missing chunks, and two drivers on one
directory (or one driver and its Ray tasks) share the chunks without computing one
twice. The table is assembled from the chunk files, in setting order. Chunk boundaries
depend on the spec alone; every chunk evaluates the same number of lanes (padded with
copies of its final setting, which are dropped), so one compiled function serves every
chunk. With `ray=...` each chunk is one Ray task (`jaxwbc.sweep.cluster`); results come
back to the driver, which writes the files, so no shared filesystem is needed.
"""

from __future__ import annotations

import csv
import functools
import io
import json
import math
import time
from pathlib import Path

import jax
import jax.numpy as jnp
import numpy as np

from jaxwbc import files, provenance
from jaxwbc.errors import ConfigError
from jaxwbc.sim import scenario as scenario_lib
from jaxwbc.sim.batch import batched, draw_keys, padded_indices
from jaxwbc.sim.loop import rollout
from jaxwbc.sim.plants import make_plant
from jaxwbc.sweep import claims as claims_lib
from jaxwbc.sweep import cluster
from jaxwbc.sweep.spec import SweepSpec, batch_params

# Metrics where larger is better; every other metric is minimised.
MAXIMISED = {"distance_min", "tank_min"}
# The worst barrier violation that still counts as safe, as a distance (and an angle for
# the joint limits). The barriers are soft (slacks with finite weights), so a push
# against one exceeds it by micrometres: the default sweep's outer cylinder by 28 um
# (6.2e-5 m^2 at R2 = 1.1 m). 1 mm is far below what any tracking on a real robot
# resolves, and far above that rounding; a violation beyond it is a real breach.
SAFETY_TOLERANCE = 1e-3  # m
JOINT_TOLERANCE = 1e-3  # rad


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


def _evaluator(spec: SweepSpec, devices):
    """The compiled chunk function: Params batch (chunk,) -> Metrics batch (chunk,).

    Cached on what it depends on, so a resumed or repeated sweep in the same process
    reuses the compiled function instead of compiling again.
    """
    return _cached_evaluator(
        spec.scenario, spec.plant, spec.duration, spec.randomisations, tuple(devices)
    )


@functools.cache
def _cached_evaluator(scenario_name, plant_name, duration, randomisations, devices):
    scenario = scenario_lib.load(scenario_name, duration=duration)
    plant = make_plant(plant_name)

    def one(params, keys):
        if randomisations == 1:
            return rollout(scenario, params, plant)[0]
        metrics = jax.vmap(lambda key: rollout(scenario, params, plant, key)[0])(keys)
        return jax.tree.map(lambda x: jnp.mean(x, axis=0), metrics)

    return batched(one, list(devices)), scenario


def _keys(spec: SweepSpec, indices: np.ndarray):
    per_setting = jax.vmap(lambda i: draw_keys(spec.seed, i, count=spec.randomisations))
    return per_setting(np.asarray(indices))


def chunk_layout(spec: SweepSpec) -> tuple[int, int]:
    """(settings per chunk, number of chunks): a function of the spec alone, so every
    driver and worker on a directory agrees on which settings chunk c holds."""
    chunk = min(spec.chunk, spec.settings)
    return chunk, math.ceil(spec.settings / chunk)


def compute_chunk(spec: SweepSpec, index: int, devices) -> dict[str, np.ndarray]:
    """The metric columns of chunk `index`'s settings, computed on `devices`.

    Every chunk evaluates the same number of lanes (the chunk size rounded up to a
    multiple of the devices; the last chunk padded with copies of its final setting,
    dropped here), so one compiled function serves every chunk.
    """

    chunk, _ = chunk_layout(spec)
    evaluate, _ = _evaluator(spec, devices)
    indices = padded_indices(index * chunk, chunk, spec.settings, devices)
    batch = jax.tree.map(lambda x: x[indices], batch_params(spec))
    metrics = jax.device_get(evaluate(batch, _keys(spec, indices)))
    valid = min((index + 1) * chunk, spec.settings) - index * chunk
    return {k: v[:valid] for k, v in _metric_columns(metrics).items()}


def run(
    spec: SweepSpec,
    out: str | Path,
    *,
    resume: bool = False,
    progress: bool = True,
    ray: str | None = None,
    task_cpus: int = 1,
    stale_after: float = claims_lib.STALE_AFTER_S,
) -> Path:
    """Run (or finish) the sweep `spec` into the directory `out`; return results.csv.

    Args:
        spec: the sweep.
        out: its directory (module docstring).
        resume: finish the sweep already started in `out`, or join a driver running on
            it (the claims share the chunks out).
        progress: show a progress bar.
        ray: None to compute on this process's devices; else the Ray cluster that runs
            one task per chunk ("auto", "local" or an address; `jaxwbc.sweep.cluster`).
        task_cpus: with Ray, the CPUs (and XLA devices) each chunk task shards over.
        stale_after: seconds without a heartbeat after which another owner's claim is
            taken over.
    """

    executor = None
    if ray is not None:
        # fails at once if ray is missing
        executor = cluster.RayExecutor(ray, compute_chunk, task_cpus)
    out = Path(out)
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
    (out / "chunks").mkdir(parents=True, exist_ok=True)
    files.atomic_write(spec_file, spec.to_json())
    params = batch_params(spec)
    driver = _Driver(spec, out, stale_after, progress)
    provenance.record(
        out, "sweep", spec_text=spec.to_json(), owner=driver.claims.owner,
        devices=executor.describe() if executor else len(jax.devices()),
    )  # fmt: skip
    try:
        if executor is None:
            _run_local(driver, jax.devices())
        else:
            _run_on_cluster(driver, executor)
    finally:
        driver.close()
    return _assemble(spec, out, params, driver.n_chunks)


POLL_S = 0.5  # s: how often a driver with nothing left to claim looks for others' chunks


class _Driver:
    """One driver's view of a sweep directory: what is missing, claims, finished chunks."""

    def __init__(self, spec: SweepSpec, out: Path, stale_after: float, progress: bool):
        self.spec = spec
        self.folder = out / "chunks"
        self.log = out / "chunks.log"
        self.chunk, self.n_chunks = chunk_layout(spec)
        self.claims = claims_lib.Claims(self.folder, claims_lib.new_owner(), stale_after)
        self.bar = _Progress(spec.settings, self.chunk, progress)
        self.refresh()

    def missing(self) -> list[int]:
        return [c for c in range(self.n_chunks) if not _chunk_path(self.folder, c).exists()]

    def refresh(self) -> None:
        self.bar.done(self.n_chunks - len(self.missing()))

    def claim_next(self, busy=()) -> int | None:
        """A missing chunk now claimed by this driver, or None if others hold the rest."""
        for index in self.missing():
            if index in busy or not self.claims.try_claim(index):
                continue
            if _chunk_path(self.folder, index).exists():  # finished while we looked
                self.claims.release(index)
                continue
            return index
        return None

    def finish(self, index: int, columns: dict, record: dict) -> None:
        """Write chunk `index`'s file, log who computed it, release the claim."""
        settings = np.arange(index * self.chunk, index * self.chunk + len(columns["qp_faults"]))
        _write_chunk(_chunk_path(self.folder, index), settings, columns)
        entry = {"chunk": index, "owner": self.claims.owner, **record}
        files.append_line(self.log, json.dumps(entry, sort_keys=True))
        self.claims.release(index)
        self.refresh()

    def close(self) -> None:
        self.claims.close()
        self.refresh()
        self.bar.close()


def _run_local(driver: _Driver, devices) -> None:
    while driver.missing():
        index = driver.claim_next()
        if index is None:  # the rest are claimed by live drivers: wait for them
            time.sleep(POLL_S)
            driver.refresh()
            continue
        started = time.perf_counter()
        columns = compute_chunk(driver.spec, index, devices)
        record = {"seconds": time.perf_counter() - started, "devices": len(devices),
                  "where": "local"}  # fmt: skip
        driver.finish(index, columns, record)


def _run_on_cluster(driver: _Driver, executor) -> None:
    in_flight: dict = {}  # Ray object ref -> chunk index
    while True:
        while len(in_flight) < executor.window:
            index = driver.claim_next(busy=set(in_flight.values()))
            if index is None:
                break
            in_flight[executor.submit(driver.spec, index)] = index
        if not in_flight:
            if not driver.missing():
                return
            time.sleep(POLL_S)
            driver.refresh()
            continue
        for ref, (columns, record) in executor.wait(list(in_flight), POLL_S):
            driver.finish(in_flight.pop(ref), columns, record)


def _chunk_path(folder: Path, index: int) -> Path:
    return folder / f"chunk_{index:05d}.npz"


def _write_chunk(path: Path, indices: np.ndarray, columns: dict) -> None:
    """One chunk file: the settings' indices and their metric columns."""
    files.atomic_savez(path, setting=indices, **columns)


class _Progress:
    """The progress bar in settings, driven by the count of finished chunks."""

    def __init__(self, total: int, chunk: int, enabled: bool):
        from tqdm import tqdm

        self.total, self.chunk = total, chunk
        self.bar = tqdm(total=total, unit="setting", disable=not enabled, smoothing=0.3)
        self.started, self.first = time.perf_counter(), None

    def done(self, chunks: int) -> None:
        settings = min(chunks * self.chunk, self.total)
        if self.first is None:
            self.first = settings
        if settings > self.bar.n:
            self.bar.update(settings - self.bar.n)
            rate = (settings - self.first) / (time.perf_counter() - self.started)
            self.bar.set_postfix(settings_per_s=f"{rate:.1f}")

    def close(self) -> None:
        self.bar.close()


def _assemble(spec: SweepSpec, out: Path, params, n_chunks: int) -> Path:
    parts = [np.load(_chunk_path(out / "chunks", c)) for c in range(n_chunks)]
    setting = np.concatenate([p["setting"] for p in parts])
    if not np.array_equal(setting, np.arange(spec.settings)):
        raise RuntimeError(f"{out}: chunk files do not cover every setting exactly once")
    metric_names = [k for k in parts[0].files if k != "setting"]
    metrics = {k: np.concatenate([p[k] for p in parts]) for k in metric_names}
    metrics |= violation_distances(metrics, params)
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


def violation_distances(metrics: dict, params) -> dict[str, np.ndarray]:
    """The barrier violations as distances (m): how far inside D_min of an obstacle, inside
    R1, or outside R2 the worst moment went, from the violations of h (m^2)."""
    settings = len(metrics["violation_safety"])
    get = lambda name: np.broadcast_to(np.asarray(params.get(name), np.float64), (settings,))  # noqa: E731
    d_min, r1, r2 = get("safety_distance"), get("inner_radius"), get("outer_radius")
    safety = metrics["violation_safety"]  # h = d|d| - D^2 >= -v: d >= sqrt(D^2 - v)
    inside = d_min**2 - safety
    return {
        "violation_safety_m": d_min - np.sign(inside) * np.sqrt(np.abs(inside)),
        "violation_inner_cylinder_m": r1
        - np.sqrt(np.maximum(r1**2 - metrics["violation_inner_cylinder"], 0.0)),
        "violation_outer_cylinder_m": np.sqrt(r2**2 + metrics["violation_outer_cylinder"]) - r2,
    }


def summarise(varied: dict, metrics: dict, eps: np.ndarray) -> dict:
    """Best setting per metric; Pareto fronts of effort vs safety margin and vs time.

    The fronts are taken among the settings that stayed passive (tank never below eps)
    and safe (no barrier violated by more than SAFETY_TOLERANCE metres, no joint limit by
    more than JOINT_TOLERANCE, no QP fault): minimise `effort_mean` and maximise
    `distance_min` (finite only: a scenario with obstacles), or minimise
    `completion_time` (finite only: runs that finished).
    """
    best = {}
    for name, values in metrics.items():
        finite = np.where(np.isfinite(values))[0]
        if finite.size == 0:
            continue
        pick = finite[np.argmax(values[finite]) if name in MAXIMISED else np.argmin(values[finite])]
        best[name] = {"setting": int(pick), "value": float(values[pick]),
                      **{k: float(v[pick]) for k, v in varied.items()}}  # fmt: skip
    distance = np.zeros_like(metrics["effort_mean"])
    for name in ("violation_safety_m", "violation_inner_cylinder_m", "violation_outer_cylinder_m"):
        distance = np.maximum(distance, metrics.get(name, 0.0))
    joints = metrics.get("violation_joint_limits", np.zeros_like(distance))
    ok = (metrics["tank_min"] >= eps - 1e-9) & (distance <= SAFETY_TOLERANCE)
    ok &= joints <= JOINT_TOLERANCE
    ok &= metrics["qp_faults"] == 0
    candidates = np.where(ok)[0]

    def front(second: str, sense: float) -> list[dict]:
        """Pareto front of effort_mean (minimised) vs `second` (sense -1: maximised)."""
        effort = metrics["effort_mean"][candidates]
        other = sense * metrics[second][candidates]
        keep = [
            int(i)
            for i, e, o in zip(candidates, effort, other, strict=True)
            if np.isfinite(e) and np.isfinite(o)
            and not np.any((effort <= e) & (other <= o) & ((effort < e) | (other < o)))
        ]  # fmt: skip
        keep.sort(key=lambda i: metrics["effort_mean"][i])
        return [{"setting": i, "effort_mean": float(metrics["effort_mean"][i]),
                 second: float(metrics[second][i]), **{k: float(v[i]) for k, v in varied.items()}}
                for i in keep]  # fmt: skip

    fronts = {"pareto_effort_vs_distance": front("distance_min", -1.0)}
    if "completion_time" in metrics:  # with no obstacle the distance front is empty
        fronts["pareto_effort_vs_completion_time"] = front("completion_time", 1.0)
    return {
        "settings": int(next(iter(metrics.values())).shape[0]),
        "passive_and_safe": int(candidates.size),
        "safety_tolerance_m": SAFETY_TOLERANCE,
        "best": best,
        **fronts,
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
