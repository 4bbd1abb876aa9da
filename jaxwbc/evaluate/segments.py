"""Benefit against segment duration: when does the variable admittance pay off?

The analysis of issue 14 predicted that the benefit depends on how long a motion lasts
against the admittance's time constant M_f / D_f (0.2 s with the paper's values): long
cruising segments return the law to D = D_f, brisk ones keep it adapting. This runs a
single straight segment of each length (goal-directed operator: walk, stop, pause) with
the fixed and the variable admittance on the same draws, and reports the effort-impulse
ratio against the segment's nominal duration (length / preferred speed) over M_f / D_f.

All lengths share one compiled function: the scenarios differ only in array leaves
(waypoints), so they are stacked and `vmap`ped with the controllers and the draws.
"""

from __future__ import annotations

from pathlib import Path

import jax
import jax.numpy as jnp
import numpy as np

from jaxwbc.evaluate.bootstrap import paired_ratio
from jaxwbc.sim import scenario as scenario_lib
from jaxwbc.sim.batch import batched, draw_keys, padded_indices
from jaxwbc.sim.loop import rollout
from jaxwbc.sim.plants import make_plant

SEGMENT = """
name = "segment"
duration = {duration}
[operator]
model = "goal_directed"
waypoints = [[{end}, 0.0]]
pauses = 0.8
speed = 0.6
start_delay = 0.5
[randomise]
stiffness_scale = [0.5, 2.5]
damping_scale = [0.25, 1.5]
speed_scale = [0.6667, 1.3333]
reaction_delay = [0.15, 0.2]
"""
START_X = 3.45  # m: the far end's start ahead of the wheel axis (q_home)


def benefit_vs_segment(named: dict, lengths, draws: int, seed: int, plant_name: str) -> dict:
    """{"lengths", "durations", "time_constant", "ratio", "ci_low", "ci_high"}."""

    speed = 0.6
    duration = 2.0 + max(lengths) / (0.6667 * speed) + 3.0
    scenarios = [scenario_lib.loads(SEGMENT.format(duration=duration, end=START_X + L))
                 for L in lengths]  # fmt: skip
    plant = make_plant(plant_name)
    names = ["fixed", "variable"]
    stacked_params = jax.tree.map(lambda *x: jnp.stack(x), *(named[n] for n in names))
    stacked_scenarios = jax.tree.map(lambda *x: jnp.stack(x), *scenarios)
    keys = draw_keys(seed, count=draws)
    s, c, d = len(lengths), len(names), draws
    index = np.stack(np.meshgrid(np.arange(s), np.arange(c), np.arange(d), indexing="ij"), -1)
    index = index.reshape(-1, 3)
    devices = jax.devices()
    index = index[padded_indices(0, len(index), len(index), devices)]
    batch = (
        jax.tree.map(lambda x: x[index[:, 0]], stacked_scenarios),
        jax.tree.map(lambda x: x[index[:, 1]], stacked_params),
        keys[index[:, 2]],
    )

    def one(scenario, params, key):
        return rollout(scenario, params, plant, key)[0].effort_impulse

    effort = np.asarray(batched(lambda args: one(*args), devices)(batch))[: s * c * d]
    effort = effort.reshape(s, c, d)
    mass = float(named["fixed"].admittance.mass_default[0])
    damping = float(named["fixed"].admittance.damping_default[0])
    ratios = [paired_ratio(effort[i, 1], effort[i, 0], seed=seed) for i in range(s)]
    return {
        "lengths": list(map(float, lengths)),
        "durations": [float(L) / speed for L in lengths],
        "time_constant": mass / damping,
        "ratio": [r.point for r in ratios],
        "ci_low": [r.ci_low for r in ratios],
        "ci_high": [r.ci_high for r in ratios],
        "draws": draws,
    }


def plot(result: dict, path: Path) -> Path:
    import matplotlib

    matplotlib.use("Agg")
    import matplotlib.pyplot as plt

    x = np.asarray(result["durations"]) / result["time_constant"]
    y = np.asarray(result["ratio"])
    low, high = np.asarray(result["ci_low"]), np.asarray(result["ci_high"])
    fig, ax = plt.subplots(figsize=(6, 3.5), constrained_layout=True)
    ax.errorbar(x, y, yerr=[y - low, high - y], fmt="o-", capsize=3)
    ax.axhline(1.0, color="k", lw=0.8, ls="--")
    ax.set_xscale("log")
    ax.set_xlabel("segment duration / (M_f / D_f)")
    ax.set_ylabel("effort impulse, variable / fixed")
    ax.set_title(f"one straight segment, {result['draws']} draws, 95% CI")
    fig.savefig(path, dpi=100)
    plt.close(fig)
    return path
