"""PNG figures of a `simulate` run (the paper's figures, variable vs fixed admittance).

Input is the flat dict written to timeseries.npz: "<label>/<Log field>" arrays with a
leading time axis, labels "variable" and "fixed", plus "obstacles" (k, 3).
"""

from __future__ import annotations

from pathlib import Path

import numpy as np

COLOURS = {"variable": "tab:blue", "fixed": "tab:orange"}


def _pyplot():
    import matplotlib

    matplotlib.use("Agg")
    import matplotlib.pyplot as plt

    return plt


def write_all(out: Path, arrays: dict, params, scenario) -> list[Path]:
    """Write every figure into `out`; return the paths."""
    plt = _pyplot()
    written = []
    labels = [label for label in COLOURS if f"{label}/time" in arrays]

    def save(fig, name):
        path = out / name
        fig.tight_layout()
        fig.savefig(path, dpi=120)
        plt.close(fig)
        written.append(path)

    # operator force over time and its distribution
    fig, (ax_t, ax_h) = plt.subplots(1, 2, figsize=(11, 3.8), width_ratios=(2.2, 1))
    for label in labels:
        t = arrays[f"{label}/time"]
        force = np.linalg.norm(arrays[f"{label}/hand_force"], axis=-1)
        ax_t.plot(t, force, color=COLOURS[label], label=f"{label} admittance", lw=1)
        ax_h.hist(force, bins=40, color=COLOURS[label], alpha=0.5, density=True, label=label)
    ax_t.set(xlabel="time [s]", ylabel="|F_h| [N]", title="operator force")
    ax_h.set(xlabel="|F_h| [N]", ylabel="density", title="distribution")
    ax_t.legend()
    save(fig, "force.png")

    # norm of the parameter variation with the tank energy
    fig, (ax_p, ax_e) = plt.subplots(2, 1, figsize=(9, 5), sharex=True)
    mass_f = np.asarray(params.admittance.mass_default)
    damping_f = np.asarray(params.admittance.damping_default)
    for label in labels:
        t = arrays[f"{label}/time"]
        variation = np.sqrt(
            np.sum((arrays[f"{label}/mass"] - mass_f[None]) ** 2, axis=-1)
            + np.sum((arrays[f"{label}/damping"] - damping_f[None]) ** 2, axis=-1)
        )
        ax_p.plot(t, variation, color=COLOURS[label], label=label, lw=1)
        ax_e.plot(t, arrays[f"{label}/tank_energy"], color=COLOURS[label], lw=1)
    ax_e.axhline(float(params.tank.energy_min), color="k", ls="--", lw=1, label="eps")
    ax_p.set(ylabel="||(M, D) - (M_f, D_f)||", title="admittance variation and tank")
    ax_e.set(xlabel="time [s]", ylabel="tank energy [J]")
    ax_p.legend()
    ax_e.legend()
    save(fig, "adaptation.png")

    # safety distance with D_min
    fig, ax = plt.subplots(figsize=(9, 3.5))
    mask = np.asarray(scenario.obstacle_mask)
    for label in labels:
        t = arrays[f"{label}/time"]
        distance = arrays[f"{label}/distance"][:, mask]
        if distance.size:
            ax.plot(t, distance.min(axis=1), color=COLOURS[label], label=label, lw=1)
    ax.axhline(float(params.barriers.safety_distance), color="r", ls="--", lw=1, label="D_min")
    ax.set(xlabel="time [s]", ylabel="d [m]", title="plank-obstacle distance")
    ax.legend()
    save(fig, "safety.png")

    # joint speeds with h_cyl2 (the variable admittance run)
    label = labels[0]
    fig, (ax_q, ax_c) = plt.subplots(2, 1, figsize=(9, 5), sharex=True)
    t = arrays[f"{label}/time"]
    qdot = arrays[f"{label}/qdot"][:, 2:]
    for j in range(qdot.shape[1]):
        ax_q.plot(t, qdot[:, j], lw=1, label=f"q{j + 1}")
    ax_c.plot(t, arrays[f"{label}/h_outer_cylinder"], color="k", lw=1)
    ax_c.axhline(0.0, color="r", ls="--", lw=1)
    ax_q.set(ylabel="joint speed [rad/s]", title=f"arm joints ({label} admittance)")
    ax_c.set(xlabel="time [s]", ylabel="h_cyl2 [m^2]")
    ax_q.legend(ncol=6, fontsize=7)
    save(fig, "joints.png")

    # top view: base, plank, operator path, obstacles
    fig, ax = plt.subplots(figsize=(8, 7))
    for label in labels:
        base = arrays[f"{label}/base_pose"]
        ax.plot(base[:, 0], base[:, 1], color=COLOURS[label], lw=1.5, label=f"base ({label})")
        tool, end = arrays[f"{label}/p_tool"], arrays[f"{label}/p_end"]
        for i in np.linspace(0, len(tool) - 1, 14).astype(int):
            ax.plot([tool[i, 0], end[i, 0]], [tool[i, 1], end[i, 1]], color=COLOURS[label],
                    alpha=0.35, lw=2)  # fmt: skip
    ref = arrays[f"{labels[0]}/p_ref"]
    ax.plot(ref[:, 0], ref[:, 1], "k--", lw=1, label="operator reference")
    obstacles = arrays["obstacles"]
    if len(obstacles):
        ax.scatter(obstacles[:, 0], obstacles[:, 1], color="r", marker="x", label="obstacle")
        for o in obstacles:
            ax.add_patch(plt.Circle(o[:2], float(params.barriers.safety_distance), color="r",
                                    fill=False, ls=":"))  # fmt: skip
    ax.set(xlabel="x [m]", ylabel="y [m]", title="top view (plank every ~1/14 of the run)")
    ax.set_aspect("equal")
    ax.legend(fontsize=8)
    save(fig, "topview.png")
    return written
