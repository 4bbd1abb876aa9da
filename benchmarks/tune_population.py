"""Population tuning throughput and memory: starts x optimiser steps per second.

One `jaxwbc tune` update (value and gradient through the closed loop of every start, on
the same operator draws, then each start's own clipped Adam step) on the shuttle with the
goal-directed operator, for populations of 1, 4, 16 and 64 starts; each in its own
process so that its peak resident memory (ru_maxrss) is its own. The time is the median
of the updates after the first (which compiles). The peer, measured in the same process
on the same batch: the forward pass of the baselines (`jaxwbc tune --baselines`), which
gives a gradient rollout's cost in forward rollouts.

Run: python benchmarks/tune_population.py [--duration 4] [--randomisations 2] [--steps 3]
     [--populations 1 4 16 64]
"""

from __future__ import annotations

import argparse
import json
import resource
import subprocess
import sys
import time


def child(population: int, duration: float, randomisations: int, steps: int) -> dict:
    from jaxwbc import runtime

    runtime.configure()
    import jax
    import jax.numpy as jnp
    import numpy as np

    jax.config.update("jax_enable_x64", True)
    from jaxwbc.sweep import tune as tune_lib

    spec = tune_lib.from_dict({
        "scenario": "shuttle", "duration": duration, "randomisations": randomisations,
        "population": population, "steps": steps,
        "loss": {"effort_impulse": 0.05, "braking_impulse": 0.1, "overshoot_max": 10.0},
    })  # fmt: skip
    _, base, update, optimizer, forward = tune_lib._compiled(spec)
    z = jnp.asarray(tune_lib.population_starts(spec, base))
    state = jax.vmap(optimizer.init)(z)
    times = []
    for step in range(steps + 1):
        keys = tune_lib._keys(spec, 0, step, randomisations)
        began = time.perf_counter()
        z, state, value = update(z, state, keys)
        jax.block_until_ready(value)
        times.append(time.perf_counter() - began)
    steady = float(np.median(times[1:]))
    forward_times = []
    for step in range(steps + 1):
        keys = tune_lib._keys(spec, 0, step, randomisations)
        began = time.perf_counter()
        jax.block_until_ready(forward(z, keys))
        forward_times.append(time.perf_counter() - began)
    return {"compile_and_first_s": times[0], "step_s": steady,
            "forward_s": float(np.median(forward_times[1:])),
            "peak_gib": resource.getrusage(resource.RUSAGE_SELF).ru_maxrss / 2**20}  # fmt: skip


def main() -> int:
    parser = argparse.ArgumentParser(description=__doc__.splitlines()[0])
    parser.add_argument("--duration", type=float, default=4.0)
    parser.add_argument("--randomisations", type=int, default=2)
    parser.add_argument("--steps", type=int, default=3)
    parser.add_argument("--populations", type=int, nargs="+", default=[1, 4, 16, 64])
    parser.add_argument("--child", type=int, help=argparse.SUPPRESS)
    args = parser.parse_args()
    if args.child:
        print(json.dumps(child(args.child, args.duration, args.randomisations, args.steps)))
        return 0
    print(f"shuttle {args.duration} s, {args.randomisations} operator draws per step, "
          f"goal-directed operator, kinematic plant")  # fmt: skip
    print(f"{'starts':>7} {'s / step':>9} {'starts x steps / s':>19} {'vs 1 start':>11} "
          f"{'gradient / forward':>19} {'first step s':>13} {'peak GiB':>9}")  # fmt: skip
    base, steps = None, {}
    for population in args.populations:
        result = subprocess.run(
            [sys.executable, __file__, "--child", str(population), "--duration",
             str(args.duration), "--randomisations", str(args.randomisations),
             "--steps", str(args.steps)],
            capture_output=True, text=True, check=True,
        )  # fmt: skip
        row = json.loads(result.stdout.strip().splitlines()[-1])
        rate = population / row["step_s"]
        base = base or rate
        steps[population] = row["step_s"]
        print(f"{population:>7} {row['step_s']:>9.2f} {rate:>19.2f} {rate / base:>10.2f}x "
              f"{row['step_s'] / row['forward_s']:>18.2f}x "
              f"{row['compile_and_first_s']:>13.1f} {row['peak_gib']:>9.2f}")  # fmt: skip
    if 16 in steps and 64 in steps:
        print(f"64 starts take {steps[64] / steps[16]:.2f}x the wall time of 16 per step")
    return 0


if __name__ == "__main__":
    sys.exit(main())
