"""Sweep throughput, gradient-step cost and peak memory.

1. Settings x simulated seconds per wall second of the default sweep (the corridor over
   alpha_a, alpha_d, beta, eta) through `jaxwbc.sweep.run`, both plants, one XLA device
   per core; against the baseline of benchmarks/rollout.py (native MuJoCo + the same
   controller step in NumPy calling OSQP, one process per core), whose rate is
   env-steps/s x dt.
2. The cost of one tuning step (value and gradient through the closed loop, with
   rematerialisation) relative to one forward rollout of the same batch.
3. Peak resident memory of the process (ru_maxrss), after each part.

Run: python benchmarks/sweep.py [--settings 1024] [--duration 23] [--quick]
Times include the compile of the chunk function (as a user's sweep does); the compile
time is also reported separately.
"""

from __future__ import annotations

import argparse
import multiprocessing
import os
import resource
import shutil
import sys
import tempfile
import time
from pathlib import Path

from jaxwbc import runtime

runtime.configure(host_device_count=os.cpu_count() or 1)

import jax  # noqa: E402
import jax.numpy as jnp  # noqa: E402

jax.config.update("jax_enable_x64", True)

from jaxwbc.sweep import run as run_lib  # noqa: E402
from jaxwbc.sweep import spec as spec_lib  # noqa: E402
from jaxwbc.sweep import tune as tune_lib  # noqa: E402

sys.path.insert(0, str(Path(__file__).resolve().parent))


def peak_memory_gib() -> float:
    return resource.getrusage(resource.RUSAGE_SELF).ru_maxrss / 2**20


def sweep_rate(plant: str, settings: int, duration: float) -> tuple[float, float, float]:
    """(settings x sim-s per wall-s including compile, the same excluding it, compile s)."""
    text = spec_lib.DEFAULT_SPEC.replace('plant = "kinematic"', f'plant = "{plant}"')
    text = text.replace("settings = 1024", f"settings = {settings}")
    text = text.replace("[vary.alpha_a]", f"duration = {duration}\n[vary.alpha_a]")
    spec = spec_lib.SweepSpec.loads(text)
    chunk = min(spec.chunk, settings)
    folder = Path(tempfile.mkdtemp())
    try:
        # compile time alone: one chunk of a 1-chunk sweep of the same shapes
        one_chunk = text.replace(f"settings = {settings}", f"settings = {chunk}")
        warm = spec_lib.SweepSpec.loads(one_chunk)
        began = time.perf_counter()
        run_lib.run(warm, folder / "warm", progress=False)
        first = time.perf_counter() - began
        began = time.perf_counter()
        run_lib.run(spec, folder / "sweep", progress=False)
        total = time.perf_counter() - began
    finally:
        shutil.rmtree(folder, ignore_errors=True)
    # The warm-up compiled the chunk function; the sweep reused it (cached per process).
    simulated = settings * duration
    per_chunk = total / max(1, -(-settings // chunk))
    compile_s = max(first - per_chunk, 0.0)
    return simulated / (total + compile_s), simulated / total, compile_s


def baseline_rate(steps: int) -> float:
    """Native MuJoCo + NumPy/OSQP: settings x sim-s per wall-s on all cores."""
    from rollout import _quiet_worker, numpy_inputs, scenario_numpy

    import jaxwbc
    from jaxwbc.control import kinematics
    from jaxwbc.sim import scenario as scenario_lib

    scenario_np = scenario_numpy(scenario_lib.builtin("corridor"))
    inputs = numpy_inputs(jaxwbc.Params.default(), jaxwbc.Robot.mir100_ur10e())
    cores = os.cpu_count() or 1
    jobs = [(steps, inputs, scenario_np, kinematics.PINV_THRESHOLD)] * cores
    with multiprocessing.get_context("spawn").Pool(cores) as pool:
        pool.map(_quiet_worker, [(50, *jobs[0][1:])] * cores)  # imports and warm-up
        elapsed = pool.map(_quiet_worker, jobs)
    return cores * steps * 0.002 / max(elapsed)


def gradient_cost(batch: int, duration: float) -> tuple[float, float]:
    """(seconds of one forward loss, seconds of one value-and-gradient), same batch."""
    spec = tune_lib.TuneSpec.from_dict({"scenario": "corridor", "duration": duration,
                               "randomisations": batch, "steps": 1})  # fmt: skip
    loss_fn, base, update, optimizer = tune_lib._compiled(spec)
    z = jnp.asarray(tune_lib.to_unconstrained(spec, base))
    keys = tune_lib._keys(spec, 0, 0, batch)
    forward = jax.jit(lambda z, keys: loss_fn(z, keys)[0])
    opt_state = optimizer.init(z)
    jax.block_until_ready(forward(z, keys))
    jax.block_until_ready(update(z, opt_state, keys))

    def timed(fn, repeats=3):
        began = time.perf_counter()
        for _ in range(repeats):
            jax.block_until_ready(fn())
        return (time.perf_counter() - began) / repeats

    return timed(lambda: forward(z, keys)), timed(lambda: update(z, opt_state, keys))


def main() -> None:
    parser = argparse.ArgumentParser(description=__doc__.splitlines()[0])
    parser.add_argument("--settings", type=int, default=1024)
    parser.add_argument("--duration", type=float, default=23.0, help="simulated s per setting")
    parser.add_argument("--mjx-settings", type=int, default=512)
    parser.add_argument("--mjx-duration", type=float, default=4.0)
    parser.add_argument("--baseline-steps", type=int, default=2000)
    parser.add_argument("--gradient-batch", type=int, default=8)
    parser.add_argument("--gradient-duration", type=float, default=4.0)
    parser.add_argument("--quick", action="store_true")
    args = parser.parse_args()
    if args.quick:
        args.settings, args.duration, args.mjx_settings, args.mjx_duration = 256, 4.0, 512, 1.0
        args.baseline_steps, args.gradient_duration = 500, 1.0

    print(f"{len(jax.devices())} XLA CPU devices; peak memory so far {peak_memory_gib():.2f} GiB")
    base = baseline_rate(args.baseline_steps)
    rows = []
    for plant, settings, duration in (("kinematic", args.settings, args.duration),
                                      ("mjx", args.mjx_settings, args.mjx_duration)):  # fmt: skip
        rate, steady, compile_s = sweep_rate(plant, settings, duration)
        rows.append((plant, settings, duration, rate, steady, compile_s, peak_memory_gib()))
    forward, gradient = gradient_cost(args.gradient_batch, args.gradient_duration)

    print("\n| plant | settings x sim-s | settings x sim-s / wall-s (with compile) | "
          "without compile | compile (s) | vs baseline | peak memory (GiB) |")  # fmt: skip
    print("|---|---:|---:|---:|---:|---:|---:|")
    for plant, settings, duration, rate, steady, compile_s, memory in rows:
        print(f"| {plant} | {settings} x {duration:g} | {rate:.1f} | {steady:.1f} | "
              f"{compile_s:.0f} | {steady / base:.1f}x | {memory:.2f} |")  # fmt: skip
    cores = os.cpu_count()
    print(f"| baseline (MuJoCo C + NumPy/OSQP, {cores} processes) | | {base:.2f} | | | 1.0x | |")
    # extrapolated from the steady rate of each measured sweep, plus its compile
    default_minutes = (1024 * 23.0 / rows[0][4] + rows[0][5]) / 60
    mjx_minutes = (1024 * 23.0 / rows[1][4] + rows[1][5]) / 60
    print(f"\ndefault sweep (1024 x 23 s), extrapolated: {default_minutes:.1f} min with the "
          f"kinematic plant, {mjx_minutes:.1f} min with MJX (compile included)")  # fmt: skip
    print(f"tuning step / forward rollout (batch {args.gradient_batch} x "
          f"{args.gradient_duration:g} s, corridor, kinematic): {gradient:.2f} s / "
          f"{forward:.2f} s = {gradient / forward:.2f}x; "
          f"peak memory {peak_memory_gib():.2f} GiB")  # fmt: skip


if __name__ == "__main__":
    main()
