"""The `jaxwbc` command line.

Each subcommand's module registers its own parser through `add_command` (which gives
every subcommand the global options and the help format that shows defaults) and
imports its heavy modules inside its handler. `main` parses, sets the XLA flags with
`jaxwbc.runtime.configure` (they take effect when jax starts its backend, at the first
computation), turns on float64 for every command, then runs the handler.

Errors: an expected user error (`jaxwbc.UserError`: a missing or malformed file, a bad
value, a spec given to the wrong command, a damaged artifact) prints one line,
`jaxwbc: error: ...`, on stderr and exits with status 2, as argparse does for bad
arguments; `--debug` shows the traceback instead. Anything else is a bug and keeps its
traceback.
"""

from __future__ import annotations

import argparse
import sys

import jax

from jaxwbc import __version__, runtime
from jaxwbc.deploy import command as deploy_command
from jaxwbc.errors import UserError
from jaxwbc.evaluate import command as evaluate_command
from jaxwbc.export import command as export_command
from jaxwbc.sim import command as sim_command
from jaxwbc.sweep import command as sweep_command

EXIT_USER_ERROR = 2
EXIT_INTERRUPTED = 130


def _global_options(defaults: bool) -> argparse.ArgumentParser:
    """The options every subcommand accepts too (before or after its name).

    The copy on the subcommands has no defaults (SUPPRESS), so that an option given
    before the subcommand is not overwritten by the subcommand's default.
    """
    parser = argparse.ArgumentParser(add_help=False)
    default = (lambda value: value) if defaults else (lambda value: argparse.SUPPRESS)
    parser.add_argument(
        "--devices", type=int, default=default(None), metavar="N",
        help="number of XLA CPU devices to create; batches are split over them "
        "(default: one per core available to this process for `sweep` and `tune`, one "
        "otherwise)",
    )  # fmt: skip
    parser.add_argument(
        "--debug", action="store_true", default=default(False),
        help="show the traceback of an error instead of a one-line message",
    )  # fmt: skip
    return parser


def _check(args: argparse.Namespace) -> int:
    from jaxwbc import selfcheck

    return 0 if selfcheck.run(n=args.configurations, seed=args.seed) else 1


def _add_check(add_command) -> None:
    check = add_command(
        "check",
        help="check the installed kinematics against finite differences and MuJoCo",
        description="Compare the augmented Jacobian with finite differences of the tool "
        "pose, and forward kinematics and Jacobian columns with MuJoCo's C "
        "implementation on the shipped model; exit 1 if any error is above tolerance.",
    )
    check.add_argument("--configurations", type=int, default=200, metavar="N",
                       help="random configurations to check")  # fmt: skip
    check.add_argument("--seed", type=int, default=0, help="seed of the configurations")
    check.set_defaults(handler=_check)


def build_parser() -> argparse.ArgumentParser:
    parser = argparse.ArgumentParser(
        prog="jaxwbc",
        parents=[_global_options(defaults=True)],
        description="Passive whole-body control of a mobile manipulator carrying a load "
        "with a person (MiR100 + UR10e), in JAX.",
    )
    parser.add_argument("--version", action="version", version=f"jaxwbc {__version__}")
    commands = parser.add_subparsers(dest="command", metavar="COMMAND")
    parents = [_global_options(defaults=False)]

    def add_command(name: str, *, help: str, description: str) -> argparse.ArgumentParser:
        return commands.add_parser(
            name, parents=parents, formatter_class=argparse.ArgumentDefaultsHelpFormatter,
            help=help, description=description,
        )  # fmt: skip

    _add_check(add_command)
    sim_command.add_parser(add_command)
    evaluate_command.add_parser(add_command)
    sweep_command.add_parser(add_command)
    sweep_command.add_tune_parser(add_command)
    export_command.add_parser(add_command)
    deploy_command.add_parsers(add_command)
    return parser


def main(argv: list[str] | None = None) -> int:
    """The command line: `argv`, or, where None, this process's own arguments; then the
    commands that run the controller one step at a time (`run`, `replay`) first restart
    the process on tcmalloc where the system has it (`runtime.use_tcmalloc`)."""
    parser = build_parser()
    args = parser.parse_args(argv)
    if args.command is None:
        parser.print_help()
        return 0
    if argv is None and args.command in ("run", "replay"):
        runtime.use_tcmalloc()
    if args.devices is not None and args.devices < 1:
        parser.error(f"--devices={args.devices}: must be >= 1")
    devices = args.devices
    if devices is None and args.command in ("sweep", "tune"):
        devices = runtime.available_cores()  # one XLA CPU device per core: the batch uses them all
    # the commands that run the controller one step at a time run it in-line
    runtime.configure(host_device_count=devices, in_line=args.command in ("run", "replay"))
    # `export --dtype float32` turns it off again for its own export
    jax.config.update("jax_enable_x64", True)
    try:
        return args.handler(args)
    except UserError as error:
        if args.debug:
            raise
        print(f"jaxwbc: error: {_one_line(error)}", file=sys.stderr)
        return EXIT_USER_ERROR
    except KeyboardInterrupt:
        if args.debug:
            raise
        print("jaxwbc: interrupted", file=sys.stderr)
        return EXIT_INTERRUPTED


def _one_line(error: Exception) -> str:
    return " ".join(str(error).split())


if __name__ == "__main__":
    sys.exit(main())
