"""`jaxwbc export`: write the controller artifact."""

from __future__ import annotations

import argparse


def add_parser(add_command) -> None:
    """Register `export` with the CLI's `add_command`."""
    parser = add_command(
        "export",
        help="serialise the controller step with jax.export into one artifact",
        description="Write the single-step controller as one file (JSON header + "
        "jax.export payload) that runs with jax alone; see examples/run_exported.py.",
    )
    parser.add_argument(
        "--params", metavar="FILE", default=None,
        help="JSON or TOML parameter file (e.g. a tuning's tuned_params.json); "
        "fields it omits keep the paper's defaults",
    )  # fmt: skip
    parser.add_argument("--out", default="controller.jaxwbc", metavar="PATH",
                        help="where to write the artifact")  # fmt: skip
    parser.add_argument("--dtype", choices=("float32", "float64"), default="float64",
                        help="precision of every vector of the artifact")  # fmt: skip
    parser.add_argument(
        "--platform", action="append", metavar="NAME", default=None,
        help="target platform, repeatable (none given: cpu)",
    )  # fmt: skip
    parser.add_argument(
        "--tunable", action="store_true",
        help="take Params as an input instead of baking the gains in",
    )  # fmt: skip
    parser.add_argument("--max-obstacles", type=int, default=4, metavar="K",
                        help="obstacle slots of the observation")  # fmt: skip
    parser.set_defaults(handler=run)


def run(args: argparse.Namespace) -> int:
    import jax

    jax.config.update("jax_enable_x64", args.dtype == "float64")
    from pathlib import Path

    import jax.numpy as jnp

    from jaxwbc import files, params_file
    from jaxwbc.control.controller import Params
    from jaxwbc.control.robot import Robot
    from jaxwbc.errors import FileError
    from jaxwbc.export.artifact import export_to_file, read_header

    if not Path(args.out).parent.is_dir():  # before the compile, not after it
        raise FileError(args.out, "cannot write: no such directory")
    dtype = jnp.dtype(args.dtype)
    params = params_file.read(args.params, dtype) if args.params else Params.default(dtype)
    path = export_to_file(
        args.out,
        params,
        Robot.mir100_ur10e(dtype),
        variant="tunable" if args.tunable else "baked",
        dtype=dtype,
        platforms=tuple(args.platform or ["cpu"]),
        max_obstacles=args.max_obstacles,
    )
    header, _ = read_header(files.read_bytes(path, "artifact"))
    print(
        f"wrote {path} ({path.stat().st_size} bytes): {header['variant']} {header['dtype']} "
        f"step for {header['platforms']}, {header['signature']} with "
        + ", ".join(f"{name} ({v['size']})" for name, v in header["vectors"].items())
        + f", jax {header['jax_version']}"
    )
    return 0
