"""`jaxwbc evaluate`: its options, and the handler that runs it."""

from __future__ import annotations

import argparse

from jaxwbc.evaluate.spec import PRESETS
from jaxwbc.sim.plants import PLANTS


def add_parser(add_command) -> None:
    """Register `evaluate` with the CLI's `add_command`."""
    parser = add_command(
        "evaluate",
        help="paired comparison of fixed vs variable admittance over operator draws",
        description="Run each scenario of the spec (default: corridor and shuttle with the "
        "goal-directed operator, and the impulse test, kinematic plant, 100 draws) with the "
        "fixed admittance, the variable one and every --params file, on the same operator "
        "draws; write pairs.csv, report.json, report.md (ratios with paired bootstrap 95% "
        "CIs) and figures/ to --out.",
    )
    parser.add_argument("spec", nargs="?", default=None, metavar="SPEC.toml",
                        help="evaluation spec (none: the built-in default)")  # fmt: skip
    parser.add_argument("--out", default="evaluate-out", metavar="DIR", help="output directory")
    parser.add_argument("--params", action="append", default=None, metavar="FILE",
                        help="a parameter file to compare too (repeatable)")  # fmt: skip
    parser.add_argument("--plant", default=None, choices=PLANTS,
                        help="override the spec's plant (none: the spec's)")  # fmt: skip
    parser.add_argument("--preset", default=None, choices=tuple(PRESETS),
                        help="override the spec's preset (none: the spec's)")  # fmt: skip
    parser.add_argument("--draws", type=int, default=None, metavar="N",
                        help="override the spec's operator draws per scenario")  # fmt: skip
    parser.set_defaults(handler=run)


def run(args: argparse.Namespace) -> int:
    import dataclasses

    from jaxwbc.errors import ConfigError
    from jaxwbc.evaluate import run as run_lib
    from jaxwbc.evaluate.spec import EvaluationSpec

    overrides = {k: getattr(args, k) for k in ("plant", "preset", "draws")}
    spec = dataclasses.replace(
        EvaluationSpec.load(args.spec), **{k: v for k, v in overrides.items() if v is not None}
    )
    if spec.draws < 2:
        raise ConfigError("--draws", spec.draws, "an integer >= 2")
    run_lib.evaluate(spec, args.out, args.params or ())
    print(f"wrote {args.out}/pairs.csv, report.json, report.md, figures/")
    return 0
