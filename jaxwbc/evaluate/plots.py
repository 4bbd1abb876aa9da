"""Figures of an evaluation: force distributions over time, impulse-test traces."""

from __future__ import annotations

from pathlib import Path

import numpy as np


def write_all(folder: Path, traces: dict, names: list[str]) -> list[Path]:
    import matplotlib

    matplotlib.use("Agg")
    import matplotlib.pyplot as plt

    folder.mkdir(parents=True, exist_ok=True)
    written = []
    for scenario_name, (scenario, force, speed) in traces.items():
        t = np.arange(force.shape[-1]) * scenario.dt * scenario.log_every
        if scenario.operator_model == "impulse":
            fig, ax = plt.subplots(figsize=(7, 3.5), constrained_layout=True)
            for c, name in enumerate(names):
                ax.plot(t[1:], speed[c, 0], label=name)
            ax.set_xlabel("time (s)")
            ax.set_ylabel("far-end speed (m/s)")
            ax.set_title(f"{scenario_name}: 15 N for 0.5 s, then release")
            ax.legend()
        else:
            fig, ax = plt.subplots(figsize=(8, 3.5), constrained_layout=True)
            for c, name in enumerate(names):
                median = np.median(force[c], axis=0)
                low, high = np.percentile(force[c], [10, 90], axis=0)
                ax.plot(t, median, label=f"{name} (median)")
                ax.fill_between(t, low, high, alpha=0.25)
            ax.set_xlabel("time (s)")
            ax.set_ylabel("|F_h| (N), 10-90% of draws")
            ax.set_title(f"{scenario_name}: operator force over the draws")
            ax.legend()
        path = folder / f"{scenario_name}.png"
        fig.savefig(path, dpi=100)
        plt.close(fig)
        written.append(path)
    return written
