"""Sweep throughput on Ray against the local run, and Ray's overhead per chunk.

Settings x simulated seconds per wall second of one sweep (the straight carry over
alpha_a and eta, kinematic plant: `jaxwbc.testing.small_sweep_spec`), measured warm
(each configuration first runs the same sweep once, so every process has compiled its
chunk function; the measured run is a second sweep into a fresh directory):

- local, 1 XLA device and 2 XLA devices (`jaxwbc.sweep.run` in one process);
- Ray, a local cluster with 1 and with 2 single-core workers (`ray="auto"`,
  `task_cpus=1`).

Overhead per chunk = (Ray with 1 worker - local with 1 device) / chunks: what a task
costs beyond computing its chunk (scheduling, moving the spec in and the columns out).

Run: python benchmarks/sweep_ray.py [--settings 128] [--chunk 16] [--duration 4]
Each configuration runs in its own process (XLA flags and Ray are per process).
"""

from __future__ import annotations

import argparse
import json
import subprocess
import sys
import tempfile
import time
from pathlib import Path


def child(mode: str, count: int, text: str) -> dict:
    from jaxwbc import runtime

    runtime.configure(host_device_count=count if mode == "local" else 1)
    import jax

    jax.config.update("jax_enable_x64", True)
    from jaxwbc.sweep import run as run_lib
    from jaxwbc.sweep import spec as spec_lib

    ray = None
    if mode == "ray":
        import ray as ray_module

        ray_module.init(num_cpus=count, include_dashboard=False, log_to_driver=False)
        ray = "auto"
    spec = spec_lib.SweepSpec.loads(text)
    folder = Path(tempfile.mkdtemp())
    run_lib.run(spec, folder / "warm", progress=False, ray=ray)  # every process compiles
    began = time.perf_counter()
    run_lib.run(spec, folder / "measured", progress=False, ray=ray)
    elapsed = time.perf_counter() - began
    return {"seconds": elapsed, "chunks": run_lib.chunk_layout(spec)[1]}


def main() -> int:
    parser = argparse.ArgumentParser(description=__doc__.splitlines()[0])
    parser.add_argument("--settings", type=int, default=128)
    parser.add_argument("--chunk", type=int, default=16)
    parser.add_argument("--duration", type=float, default=4.0)
    parser.add_argument("--child", nargs=2, metavar=("MODE", "COUNT"), help=argparse.SUPPRESS)
    args = parser.parse_args()
    from jaxwbc.testing import small_sweep_spec

    text = small_sweep_spec(duration=args.duration, settings=args.settings, chunk=args.chunk,
                            fixed=False)  # fmt: skip
    if args.child:
        print(json.dumps(child(args.child[0], int(args.child[1]), text)))
        return 0
    rows = {}
    for mode, count in (("local", 1), ("local", 2), ("ray", 1), ("ray", 2)):
        result = subprocess.run(
            [sys.executable, __file__, "--settings", str(args.settings), "--chunk",
             str(args.chunk), "--duration", str(args.duration), "--child", mode, str(count)],
            capture_output=True, text=True, check=True,
        )  # fmt: skip
        rows[(mode, count)] = json.loads(result.stdout.strip().splitlines()[-1])
    work = args.settings * args.duration
    print(f"{args.settings} settings x {args.duration} s, chunks of {args.chunk} "
          f"({rows[('local', 1)]['chunks']} chunks), warm")  # fmt: skip
    print(f"{'configuration':<28} {'wall s':>8} {'settings x sim-s / s':>22} {'vs local 1':>11}")
    base = rows[("local", 1)]["seconds"]
    for (mode, count), row in rows.items():
        label = f"{mode}, {count} {'device' if mode == 'local' else 'worker'}{'s' * (count > 1)}"
        rate = work / row["seconds"]
        print(f"{label:<28} {row['seconds']:>8.2f} {rate:>22.1f} {base / row['seconds']:>10.2f}x")
    overhead = (rows[("ray", 1)]["seconds"] - base) / rows[("ray", 1)]["chunks"]
    print(f"Ray overhead per chunk (1 worker vs 1 local device): {overhead * 1e3:.0f} ms")
    return 0


if __name__ == "__main__":
    sys.exit(main())
