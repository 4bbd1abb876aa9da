"""`jaxwbc simulate`: one scenario, the paper's defaults vs the fixed admittance."""

from __future__ import annotations

import argparse

from jaxwbc.sim.plants import DEFAULT_PLANT, PLANTS

LABELS = ("variable", "fixed")


def add_parser(add_command) -> None:
    """Register `simulate` with the CLI's `add_command`."""
    parser = add_command(
        "simulate",
        help="closed-loop simulation of a scenario: default vs fixed admittance",
        description="Run a scenario (a TOML file, or a built-in name: corridor, obstacle, "
        "outreach, straight, shuttle, impulse, stress; default corridor) with the paper's "
        "default parameters and with the fixed admittance (M_f = 4 kg, D_f = 20 N s/m) "
        "side by side; print the metrics and write timeseries.npz, metrics.json and PNG "
        "figures to --out.",
    )
    parser.add_argument("scenario", nargs="?", default="corridor", metavar="SCENARIO",
                        help="a scenario TOML file or a built-in name")  # fmt: skip
    parser.add_argument("--plant", choices=PLANTS, default=DEFAULT_PLANT,
                        help="kinematic: perfect velocity tracking; mjx: MJX physics")  # fmt: skip
    parser.add_argument("--out", default="simulate-out", metavar="DIR",
                        help="output directory")  # fmt: skip
    parser.add_argument(
        "--seed", type=int, default=None,
        help="randomise the operator with this seed (none: the nominal operator)",
    )  # fmt: skip
    parser.add_argument("--no-plots", action="store_true", help="skip the PNG figures")
    parser.add_argument(
        "--mcap", action="store_true",
        help="also write variable.mcap and fixed.mcap: the log samples in the format of "
        "`jaxwbc run` logs (one reader for simulated and real runs)",
    )  # fmt: skip
    parser.set_defaults(handler=run)


def _pieces(n_log: int, target: int = 20) -> int:
    """The largest divisor of n_log that is at most `target` (one compile per piece size)."""
    return max(d for d in range(1, min(target, n_log) + 1) if n_log % d == 0)


def run(args: argparse.Namespace) -> int:
    import json
    import time
    from pathlib import Path

    import jax
    import jax.numpy as jnp
    import numpy as np
    from tqdm import tqdm

    import jaxwbc
    from jaxwbc import files
    from jaxwbc.control.oscillation import DETECTION_THRESHOLD
    from jaxwbc.sim import loop
    from jaxwbc.sim import scenario as scenario_lib
    from jaxwbc.sim.metrics import AUDIT_TOLERANCE
    from jaxwbc.sim.plants import make_plant

    scenario = scenario_lib.load(args.scenario)
    plant = make_plant(args.plant)
    robot = plant.robot
    params = jaxwbc.Params.default()
    fixed = params.fixed_admittance()
    batch = jax.tree.map(lambda a, b: jnp.stack([a, b]), params, fixed)
    key = None if args.seed is None else jax.random.key(args.seed)

    pieces = _pieces(scenario.n_log)
    per_piece = scenario.n_log // pieces
    start = jax.jit(jax.vmap(lambda p: loop.start(scenario, p, plant, key, robot)))
    advance = jax.jit(
        jax.vmap(
            lambda p, c: loop.advance(scenario, p, plant, c, per_piece, robot),
        )
    )
    finish = jax.jit(jax.vmap(lambda c: loop.finish(scenario, c)))

    print(
        f"simulate {scenario.name}: {scenario.duration:.1f} s at {1 / scenario.dt:.0f} Hz, "
        f"{args.plant} plant, default vs fixed admittance (first piece compiles)"
    )
    began = time.perf_counter()
    carry = start(batch)
    logs = []
    with tqdm(total=scenario.n_steps, unit="step", unit_scale=True) as bar:
        for _ in range(pieces):
            carry, log = advance(batch, carry)
            jax.block_until_ready(log)
            logs.append(log)
            bar.update(per_piece * scenario.log_every)
    metrics = finish(carry)
    log = jax.tree.map(lambda *parts: np.concatenate(parts, axis=1), *logs)
    elapsed = time.perf_counter() - began

    table = {
        label: {name: np.asarray(value[i]).tolist() for name, value in metrics._asdict().items()}
        for i, label in enumerate(LABELS)
    }
    _print_table(table)
    effort = table["variable"]["effort_mean"] / table["fixed"]["effort_mean"]
    print(f"effort ratio variable / fixed (mean |F_h|): {effort:.4f}   ({elapsed:.1f} s)")
    for label in LABELS:
        row = table[label]
        verdict = "passive" if row["passivity_margin"] >= -AUDIT_TOLERANCE else "NOT passive"
        print(f"energy audit, {label}: took {row['energy_taken']:.3f} J from the hand, gave "
              f"{row['energy_given']:.3f} J, margin {row['passivity_margin']:.3f} J ({verdict}); "
              f"oscillation index above {DETECTION_THRESHOLD:g} N for at most "
              f"{row['oscillation_time']:.2f} s")  # fmt: skip

    out = Path(args.out)
    out.mkdir(parents=True, exist_ok=True)
    from jaxwbc import provenance

    provenance.record(out, "simulate", scenario=args.scenario, plant=args.plant, seed=args.seed)
    arrays = {
        f"{label}/{name}": np.asarray(value[i])
        for name, value in log._asdict().items()
        for i, label in enumerate(LABELS)
    }
    arrays["obstacles"] = np.asarray(scenario.obstacles)[np.asarray(scenario.obstacle_mask)]
    files.atomic_savez(out / "timeseries.npz", compressed=True, **arrays)
    summary = {
        "scenario": scenario.name,
        "plant": args.plant,
        "duration_s": scenario.duration,
        "dt_s": scenario.dt,
        "seed": args.seed,
        "effort_ratio_variable_over_fixed": effort,
        "metrics": table,
    }
    files.atomic_write(out / "metrics.json", json.dumps(summary, indent=2, default=_json_number))
    if args.mcap:
        from jaxwbc.mcap_log import write_simulation

        for i, label in enumerate(LABELS):
            one = {name: np.asarray(value[i]) for name, value in log._asdict().items()}
            one["obstacles"] = np.asarray(scenario.obstacles)
            one["obstacle_mask"] = np.asarray(scenario.obstacle_mask)
            meta = {"controller": {"kind": "simulated", "label": label}, "plant": args.plant,
                    "scenario": args.scenario, "seed": args.seed}  # fmt: skip
            print("wrote", write_simulation(out / f"{label}.mcap", one, meta, scenario.dt))
    if not args.no_plots:
        from jaxwbc.sim import plots

        written = plots.write_all(out, arrays, params, scenario)
        print("wrote", ", ".join(str(p) for p in written))
    print(f"wrote {out / 'timeseries.npz'}, {out / 'metrics.json'}")
    return 0


def _json_number(value):
    return float(value)


def _format(value) -> str:
    if isinstance(value, list):
        return "[" + " ".join(f"{v:.3g}" for v in value) + "]"
    return f"{value:.4g}"


def _print_table(table: dict) -> None:
    names = list(next(iter(table.values())))
    width = max(len(n) for n in names)
    print(f"{'metric':<{width}}  {'variable':>28}  {'fixed':>28}")
    for name in names:
        cells = [_format(table[label][name]) for label in LABELS]
        print(f"{name:<{width}}  {cells[0]:>28}  {cells[1]:>28}")
