"""`jaxwbc sweep` and `jaxwbc tune`: their options, and the handlers that run them."""

from __future__ import annotations

import argparse


def add_parser(add_command) -> None:
    parser = add_command(
        "sweep",
        help="run thousands of Params settings over a scenario, in vmapped chunks",
        description="Run a sweep spec (TOML; default: the shuttle over alpha_a, alpha_d, "
        "beta, eta, 512 settings) in chunks of vmapped rollouts; write results.csv (one "
        "row per setting), summary.json (best per metric, Pareto front of effort vs "
        "safety margin) and plots/ to --out. --resume finishes an interrupted sweep.",
    )
    parser.add_argument("spec", nargs="?", default=None, metavar="SPEC.toml",
                        help="sweep spec (none: the built-in default sweep)")  # fmt: skip
    parser.add_argument("--out", default="sweep-out", metavar="DIR", help="output directory")
    parser.add_argument("--resume", action="store_true",
                        help="finish the sweep already started in --out")  # fmt: skip
    parser.add_argument("--no-progress", action="store_true", help="no progress bar")
    parser.add_argument(
        "--ray", metavar="ADDRESS", default=None,
        help="run one Ray task per chunk on a cluster: 'auto' (RAY_ADDRESS, as Ray's own "
        "tools), 'local' (start one on this machine) or HOST:PORT; needs jaxwbc[ray]",
    )  # fmt: skip
    parser.add_argument("--task-cpus", type=int, default=1, metavar="N",
                        help="with --ray: the CPUs (XLA devices) of each chunk task")  # fmt: skip
    parser.set_defaults(handler=run)


def add_tune_parser(add_command) -> None:
    parser = add_command(
        "tune",
        help="tune the controller's gains over operator draws (CMA-ES, or gradient)",
        description="Minimise a robust loss (the mean over operator draws plus the mean "
        "of the worst draws; effort, tracking, the oscillation index, penalties for tank "
        "depletion, CBF violations and QP faults) by the spec's method: CMA-ES (default) "
        "or a Halton sweep or random search over the spec's box, or a population "
        "descended by gradient through the whole closed loop (checkpointed every step, "
        "--resume continues). Writes tuned_params.json and report.json (held-out "
        "comparison) to --out. See jaxwbc/sweep/tune.py for the spec.",
    )
    parser.add_argument("spec", nargs="?", default=None, metavar="SPEC.toml",
                        help="tuning spec (none: the built-in default tuning)")  # fmt: skip
    parser.add_argument("--out", default="tune-out", metavar="DIR", help="output directory")
    parser.add_argument("--resume", action="store_true",
                        help="continue the tuning checkpointed in --out")  # fmt: skip
    parser.add_argument("--sweep", metavar="DIR", default=None,
                        help="a finished sweep of the same scenario, duration and plant: "
                        "its setting of least loss (this spec's) is compared")  # fmt: skip
    parser.add_argument("--baselines", action="store_true",
                        help="also run a Halton sweep, random search and CMA-ES at the "
                        "same compute, writing comparison.md (jaxwbc/sweep/search.py)")  # fmt: skip
    parser.add_argument("--no-progress", action="store_true", help="no progress bar")
    parser.set_defaults(handler=run_tune)


def run_tune(args: argparse.Namespace) -> int:
    from jaxwbc.sweep import tune, tune_run

    spec = tune.TuneSpec.load(args.spec)
    report = tune_run.tune(spec, args.out, resume=args.resume, sweep=args.sweep,
                       progress=not args.no_progress, baselines=args.baselines)  # fmt: skip
    if report.get("loss"):
        curve = report["loss"]
        print(f"loss {curve[0]:.4g} -> {curve[-1]:.4g} over {spec.steps} steps")
    if "best_sweep" in report:
        best = report["best_sweep"]
        print(f"best sweep setting {best['setting']} of {best['settings']}: loss "
              f"{best['loss']:.4g}")  # fmt: skip
    values = ", ".join(f"{k}={v:.4g}" for k, v in report["tuned"].items())
    print(f"tuned ({report['method']}): {values}")
    for name, metrics in report["held_out"].items():
        effort, tank = metrics["effort_mean"], metrics["tank_min"]
        print(f"held out, {name}: loss {metrics['loss']:.4g}, effort {effort:.4g} N, "
              f"tank min {tank:.3g} J")  # fmt: skip
    population = report.get("population", {"restarts": [], "ended_above_start": []})
    for event in population["restarts"]:
        print(f"start {event['start']} at step {event['step']} (loss {event['loss']:.4g}): "
              f"{event['action']}")  # fmt: skip
    if population["ended_above_start"]:
        print("starts that ended above their initial loss:", population["ended_above_start"])
    if "comparison" in report:
        from jaxwbc.sweep import search

        print(search.markdown(report["comparison"]), end="")
    print(f"wrote {args.out}/tuned_params.json (use: jaxwbc export --params ...)")
    return 0


def run(args: argparse.Namespace) -> int:
    from jaxwbc import files
    from jaxwbc.sweep import run as run_lib
    from jaxwbc.sweep import spec as spec_lib

    spec = spec_lib.SweepSpec.load(args.spec)
    table = run_lib.run(
        spec, args.out, resume=args.resume, progress=not args.no_progress, ray=args.ray,
        task_cpus=args.task_cpus,
    )  # fmt: skip
    summary = files.read_json(table.parent / "summary.json")
    print(
        f"wrote {table} ({spec.settings} settings); {summary['passive_and_safe']} passive and safe"
    )
    for name in ("pareto_effort_vs_distance", "pareto_effort_vs_completion_time"):
        front = summary.get(name, [])
        print(f"  {name}: {len(front)} settings")
        for point in front[:5]:
            print("    ", ", ".join(f"{k}={v:.4g}" for k, v in point.items() if k != "setting"))
    return 0
