"""Single-instance latency of one control step on CPU: exported artifact, live jitted
step, and the NumPy/OSQP baseline of benchmarks/rollout.py.

Each candidate replays the same recorded observation log (a closed loop of the live
step on a perfect-tracking plant, an obstacle beside the path, a varying push) in a
loop, one step at a time, as a 500 Hz controller would, and the time of every call is
recorded after a warm-up, the candidates interleaved in rounds (so that the machine's
drift within the run falls on all of them); median and p99 are reported, and the
ratios round by round with their spread. The artifact's time includes packing the
input vector (numpy leaves, as a sensor driver gives them, into one reused vector) and
bringing the output vector back to the host (the state stays on the device); the live
step's (`jaxwbc.Controller`, the same packed step compiled in-process), its packing of
the numpy `Observation` and reading the command; the baseline's, its NumPy maths and
the OSQP update + solve.

The process runs as `jaxwbc run` does: on tcmalloc where the system has it
(`runtime.use_tcmalloc`), the in-line flags (`runtime.IN_LINE_FLAGS`) and synchronous
dispatch; `--no-in-line` leaves the flags and the dispatch out, and `JAXWBC_MALLOC=system`
the allocator, as the package ran before (run both, one after the other, for their ratio).

Run: python benchmarks/latency.py [--calls 100000] [--warmup 2000] [--rounds 12] [--no-in-line]
"""

from __future__ import annotations

import argparse
import sys
import tempfile
import time
from pathlib import Path

from jaxwbc import runtime

runtime.use_tcmalloc()  # as `jaxwbc run` (JAXWBC_MALLOC=system to compare)
IN_LINE = "--no-in-line" not in sys.argv
runtime.configure(in_line=IN_LINE)

import jax  # noqa: E402
import jax.numpy as jnp  # noqa: E402
import numpy as np  # noqa: E402

jax.config.update("jax_enable_x64", True)
jax.config.update("jax_cpu_enable_async_dispatch", not IN_LINE)

import jaxwbc  # noqa: E402
from jaxwbc import export  # noqa: E402
from jaxwbc.control import kinematics  # noqa: E402

sys.path.insert(0, str(Path(__file__).resolve().parent))
from rollout import NumpyController, _quiet_stdout, numpy_inputs  # noqa: E402

DT = 0.002
LOG_STEPS = 1000
MAX_OBSTACLES = 4


def record_log(params, robot):
    """Observations of a closed loop of the live step (kinematic plant)."""
    step = jax.jit(jaxwbc.step)
    base, q = jnp.zeros(3), robot.q_home
    observations, state = [], None
    for k in range(LOG_STEPS):
        t = k * DT
        force = [15.0 * min(1.0, t), 4.0 * np.sin(2 * t), 0.0, 0.0, 0.0, 2.0 * np.sin(t)]
        obs = jaxwbc.Observation.create(
            force, base, q, obstacles=[[3.8, 0.35, 1.0]], time=t, max_obstacles=MAX_OBSTACLES
        )
        state = jaxwbc.init(params, robot, obs) if state is None else state
        command, state, _ = step(params, robot, state, obs, DT)
        base = kinematics.integrate_base(robot, base, command.wheel_speeds, DT)
        q = q + DT * command.joint_speeds
        observations.append(jax.device_get(obs))
    return observations


def measure_interleaved(candidates, warmup: int, rounds: int) -> list[np.ndarray]:
    """Each candidate's call times (us), taken in `rounds` interleaved blocks (candidate
    1's block, 2's, ..., then again), so that a drift of the machine's speed within the
    run falls on every candidate alike. `candidates`: (call, calls per round) pairs."""
    for call, _ in candidates:
        for k in range(warmup):
            call(k)
    times = [[] for _ in candidates]
    for r in range(rounds):
        for (call, per_round), out in zip(candidates, times, strict=True):
            for k in range(r * per_round, (r + 1) * per_round):
                start = time.perf_counter()
                call(k)
                out.append(time.perf_counter() - start)
    return [np.asarray(t) * 1e6 for t in times]


def main() -> None:
    parser = argparse.ArgumentParser(description=__doc__.splitlines()[0])
    parser.add_argument("--calls", type=int, default=100_000)
    parser.add_argument("--warmup", type=int, default=2_000)
    parser.add_argument("--rounds", type=int, default=12, help="interleaved rounds")
    parser.add_argument("--no-in-line", action="store_true",
                        help="no in-line flags, asynchronous dispatch (as before)")  # fmt: skip
    args = parser.parse_args()

    params, robot = jaxwbc.Params.default(), jaxwbc.Robot.mir100_ur10e()
    log = record_log(params, robot)

    with tempfile.TemporaryDirectory() as folder:
        path = export.export_to_file(
            Path(folder) / "c.jaxwbc", params, robot, max_obstacles=MAX_OBSTACLES
        )
        loaded = export.load(path)
    carry = {"state": loaded.zero_state()}
    vector = np.zeros(loaded.layouts["input"]["size"], loaded.dtype)  # reused, as in a loop

    def artifact_step(k):
        inputs = loaded.pack_input(log[k % LOG_STEPS], DT, k == 0, out=vector)
        carry["state"], output = loaded(inputs, carry["state"])
        return np.asarray(output)

    controller = jaxwbc.Controller(params, robot, dt=DT)
    controller.init(log[0])

    def live_step(k):
        # numpy leaves, as a sensor driver gives them (a jnp.asarray per leaf costs more
        # than the step: ~140 us each, measured)
        command = controller.step(log[k % LOG_STEPS])
        return np.asarray(command.wheel_speeds), np.asarray(command.joint_speeds)

    numpy_params, flags, numpy_robot = numpy_inputs(params, robot)
    baseline = NumpyController(
        numpy_params, flags, numpy_robot, MAX_OBSTACLES, kinematics.PINV_THRESHOLD
    )

    def baseline_step(k):
        obs = log[k % LOG_STEPS]
        return baseline.step(
            np.asarray(obs.wrench), np.asarray(obs.base_pose), np.asarray(obs.q_arm),
            np.asarray(obs.obstacles), np.asarray(obs.obstacle_mask), DT,
        )  # fmt: skip

    baseline_calls = min(args.calls, 20_000)  # OSQP from Python: slow enough to need fewer
    rounds = args.rounds
    names = ["exported artifact, float64", "live jitted step (jaxwbc.Controller)",
             "NumPy + OSQP baseline"]  # fmt: skip
    candidates = [(artifact_step, args.calls // rounds), (live_step, args.calls // rounds),
                  (baseline_step, baseline_calls // rounds)]  # fmt: skip
    with _quiet_stdout():  # OSQP prints even with verbose off
        times = measure_interleaved(candidates, args.warmup, rounds)
    rows = list(zip(names, times, strict=True))

    reference = np.median(rows[-1][1])
    setting = "in-line flags, synchronous dispatch" if IN_LINE else "no in-line flags"
    setting += f"; {runtime.allocator()}"
    print(f"{args.calls} calls after {args.warmup} warm-up calls (baseline: {baseline_calls}), "
          f"in {rounds} interleaved rounds; {setting}\n")  # fmt: skip
    print("| step | median (us) | p99 (us) | baseline median / this |")
    print("|---|---:|---:|---:|")
    for name, sample in rows:
        median = np.median(sample)
        print(f"| {name} | {median:.0f} | {np.percentile(sample, 99):.0f} | "
              f"{reference / median:.2f} |")  # fmt: skip
    # the ratios round by round: their spread is the run's own noise
    per_round = [np.median(np.split(t, rounds), axis=1) for t in times]
    for label, ratio in (("jaxwbc.Controller / artifact", per_round[1] / per_round[0]),
                         ("baseline / artifact", per_round[2] / per_round[0])):  # fmt: skip
        print(
            f"{label}, per round: median {np.median(ratio):.2f} "
            f"(min {ratio.min():.2f}, max {ratio.max():.2f})"
        )


if __name__ == "__main__":
    main()
