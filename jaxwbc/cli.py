"""The `jaxwbc` command line.

Arguments are parsed before jax is imported, so that `jaxwbc.runtime.configure` can set
the XLA flags (CPU fusion emitters off, forced host device count) while they still take
effect; that is why jax and the subcommands' modules are imported inside the handlers.
"""

from __future__ import annotations

import argparse
import os
import sys

from jaxwbc import __version__, runtime
from jaxwbc.sim import command as sim_command
from jaxwbc.sweep import command as sweep_command


def _check(args: argparse.Namespace) -> int:
    import jax

    jax.config.update("jax_enable_x64", True)
    from jaxwbc import selfcheck

    return 0 if selfcheck.run(n=args.configurations, seed=args.seed) else 1


def _export(args: argparse.Namespace) -> int:
    from jaxwbc import export

    return export.command(args)


def _add_export(commands) -> None:
    parser = commands.add_parser(
        "export",
        help="serialise the controller step with jax.export into one artifact",
        description="Write the single-step controller as one file (JSON header + "
        "jax.export payload) that runs with jax alone; see examples/run_exported.py.",
    )
    parser.add_argument("--params", metavar="FILE", help="JSON or TOML file of Params overrides")
    parser.add_argument("--out", default="controller.jaxwbc", metavar="PATH")
    parser.add_argument("--dtype", choices=("float32", "float64"), default="float64")
    parser.add_argument(
        "--platform", action="append", metavar="NAME",
        help="target platform, repeatable (default: cpu)",
    )  # fmt: skip
    parser.add_argument(
        "--tunable", action="store_true",
        help="take Params as an input instead of baking the gains in",
    )  # fmt: skip
    parser.add_argument("--max-obstacles", type=int, default=4, metavar="K")
    parser.set_defaults(handler=_export)


def build_parser() -> argparse.ArgumentParser:
    parser = argparse.ArgumentParser(
        prog="jaxwbc",
        description="Passive whole-body control of a mobile manipulator carrying a load "
        "with a person (MiR100 + UR10e), in JAX.",
    )
    parser.add_argument("--version", action="version", version=f"jaxwbc {__version__}")
    parser.add_argument(
        "--devices",
        type=int,
        default=None,
        metavar="N",
        help="number of XLA CPU devices to create (default: one per core for `sweep`, "
        "one otherwise); batches are split over them",
    )
    commands = parser.add_subparsers(dest="command", metavar="COMMAND")
    check = commands.add_parser(
        "check",
        help="check the installed kinematics against finite differences and MuJoCo",
        description="Compare the augmented Jacobian with finite differences of the tool "
        "pose, and forward kinematics and Jacobian columns with MuJoCo's C "
        "implementation on the shipped model; exit 1 if any error is above tolerance.",
    )
    check.add_argument("--configurations", type=int, default=200, metavar="N")
    check.add_argument("--seed", type=int, default=0)
    check.set_defaults(handler=_check)
    _add_export(commands)
    sweep_command.add_parser(commands)
    sweep_command.add_tune_parser(commands)
    sim_command.add_parser(commands)
    return parser


def main(argv: list[str] | None = None) -> int:
    parser = build_parser()
    args = parser.parse_args(argv)
    if args.command is None:
        parser.print_help()
        return 0
    if args.devices is not None and args.devices < 1:
        parser.error(f"--devices={args.devices}: must be >= 1")
    devices = args.devices
    if devices is None and args.command == "sweep":
        devices = os.cpu_count() or 1  # one XLA CPU device per core: the batch uses them all
    runtime.configure(host_device_count=devices)
    return args.handler(args)


if __name__ == "__main__":
    sys.exit(main())
