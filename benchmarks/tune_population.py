"""Population tuning throughput and memory: starts x optimiser steps per second.

One `jaxwbc tune` update (value and gradient through the closed loop of every start, on
the same operator draws, then each start's own clipped Adam step) on the shuttle with the
goal-directed operator, for populations of 1, 4, 16 and 64 starts; each in its own
process so that its peak resident memory (ru_maxrss) is its own. The process has one XLA
CPU device per core (`--devices`), as `jaxwbc tune` does, and times the update two ways,
interleaved round by round: the starts split over the devices (what `jaxwbc tune` runs)
and on one device (the peer: what it ran before it split them); the largest population's
process also times `--against` starts (16) on one device in the same rounds. "split vs
one": the largest relative difference of the starts' z after the steps (rounding only:
XLA vectorises a device's share differently from the whole batch). The time is the median
of the updates after the first (which compiles). The forward pass of the baselines
(`jaxwbc tune --baselines`), measured in the same process on the same batch, gives a
gradient rollout's cost in forward rollouts.

Run: python benchmarks/tune_population.py [--duration 4] [--randomisations 2] [--steps 3]
     [--populations 1 4 16 64] [--devices N]
"""

from __future__ import annotations

import argparse
import json
import resource
import subprocess
import sys
import time


def child(population: int, duration: float, randomisations: int, steps: int,
          devices: int, reference: int | None = None) -> dict:  # fmt: skip
    from jaxwbc import runtime

    runtime.configure(host_device_count=devices)
    import jax
    import jax.numpy as jnp
    import numpy as np

    jax.config.update("jax_enable_x64", True)
    from jaxwbc.sim.batch import devices_for
    from jaxwbc.sweep import tune as tune_lib

    def spec_of(starts):
        return tune_lib.TuneSpec.from_dict({
            "scenario": "shuttle", "duration": duration, "randomisations": randomisations,
            "population": starts, "steps": steps,
            "loss": {"effort_impulse": 0.05, "braking_impulse": 0.1, "overshoot_max": 10.0},
        })  # fmt: skip

    spec, one = spec_of(population), tuple(jax.devices()[:1])
    split = tuple(devices_for(population))
    compiled = {"split": tune_lib._compiled(spec, split), "one": tune_lib._compiled(spec, one)}
    starts = {"split": population, "one": population}
    if reference:  # another population on one device, in the same rounds
        compiled["reference"] = tune_lib._compiled(spec_of(reference), one)
        starts["reference"] = reference
    state = {}
    for way, c in compiled.items():
        z = jnp.asarray(tune_lib.population_starts(spec_of(starts[way]), c[1]))
        state[way] = (z, jax.vmap(c[3].init)(z))
    times = {way: [] for way in compiled}
    for step in range(steps + 1):
        keys = tune_lib._keys(spec, 0, step, randomisations)
        for way, c in compiled.items():  # interleaved: the machine's drift hits both
            began = time.perf_counter()
            z, opt_state, value = c[2](*state[way], keys)
            jax.block_until_ready(value)
            times[way].append(time.perf_counter() - began)
            state[way] = (z, opt_state)
    split_z, one_z = np.asarray(state["split"][0]), np.asarray(state["one"][0])
    differ = float(np.max(np.abs(split_z - one_z) / np.maximum(np.abs(one_z), 1e-300)))
    forward_times = []
    for step in range(steps + 1):
        keys = tune_lib._keys(spec, 0, step, randomisations)
        began = time.perf_counter()
        jax.block_until_ready(compiled["split"][4](state["split"][0], keys))
        forward_times.append(time.perf_counter() - began)
    return {"compile_and_first_s": times["split"][0], "devices": len(split),
            "step_s": float(np.median(times["split"][1:])),
            "one_device_step_s": float(np.median(times["one"][1:])),
            "relative_difference": differ, "forward_s": float(np.median(forward_times[1:])),
            "reference_step_s": float(np.median(times["reference"][1:])) if reference else None,
            "peak_gib": resource.getrusage(resource.RUSAGE_SELF).ru_maxrss / 2**20}  # fmt: skip


def main() -> int:
    parser = argparse.ArgumentParser(description=__doc__.splitlines()[0])
    parser.add_argument("--duration", type=float, default=4.0)
    parser.add_argument("--randomisations", type=int, default=2)
    parser.add_argument("--steps", type=int, default=3)
    parser.add_argument("--populations", type=int, nargs="+", default=[1, 4, 16, 64])
    parser.add_argument("--devices", type=int, default=None,
                        help="XLA CPU devices (default: one per core, as jaxwbc tune)")  # fmt: skip
    parser.add_argument("--against", type=int, default=16,
                        help="the largest population also times this many starts on one "
                        "device in the same rounds (0: not)")  # fmt: skip
    parser.add_argument("--child", type=int, help=argparse.SUPPRESS)
    parser.add_argument("--reference", type=int, default=0, help=argparse.SUPPRESS)
    args = parser.parse_args()
    if args.devices is None:
        from jaxwbc.runtime import available_cores

        args.devices = available_cores()
    if args.child:
        print(json.dumps(child(args.child, args.duration, args.randomisations, args.steps,
                               args.devices, args.reference)))  # fmt: skip
        return 0
    print(f"shuttle {args.duration} s, {args.randomisations} operator draws per step, "
          f"goal-directed operator, kinematic plant, {args.devices} XLA CPU devices")  # fmt: skip
    print(f"{'starts':>7} {'devices':>8} {'s / step':>9} {'one device':>11} {'speed-up':>9} "
          f"{'starts x steps / s':>19} {'gradient / forward':>19} {'first step s':>13} "
          f"{'peak GiB':>9} {'split vs one':>13}")  # fmt: skip
    steps, one = {}, {}
    for population in args.populations:
        result = subprocess.run(
            [sys.executable, __file__, "--child", str(population), "--duration",
             str(args.duration), "--randomisations", str(args.randomisations),
             "--steps", str(args.steps), "--devices", str(args.devices),
             "--reference", str(args.against if population == max(args.populations) else 0)],
            capture_output=True, text=True, check=True,
        )  # fmt: skip
        row = json.loads(result.stdout.strip().splitlines()[-1])
        steps[population], one[population] = row["step_s"], row["one_device_step_s"]
        speedup = row["one_device_step_s"] / row["step_s"]
        print(f"{population:>7} {row['devices']:>8} {row['step_s']:>9.2f} "
              f"{row['one_device_step_s']:>11.2f} {speedup:>8.2f}x "
              f"{population / row['step_s']:>19.2f} {row['step_s'] / row['forward_s']:>18.2f}x "
              f"{row['compile_and_first_s']:>13.1f} {row['peak_gib']:>9.2f} "
              f"{row['relative_difference']:>13.1e}")  # fmt: skip
    if row["reference_step_s"]:
        print(f"in the same process, rounds interleaved: {population} starts split take "
              f"{row['step_s'] / row['reference_step_s']:.2f}x the wall time of "
              f"{args.against} starts on one device per step")  # fmt: skip
    if 16 in steps and 64 in steps:
        print(f"per step, 64 starts split take {steps[64] / one[16]:.2f}x the wall time of 16 "
              f"on one device, {steps[64] / steps[16]:.2f}x of 16 split (in separate "
              f"processes: the machine's pace may differ between them)")  # fmt: skip
    return 0


if __name__ == "__main__":
    sys.exit(main())
