"""Single-instance latency of one control step on CPU: exported artifact, live jitted
step, and the NumPy/OSQP baseline of benchmarks/rollout.py.

Each candidate replays the same recorded observation log (a closed loop of the live
step on a perfect-tracking plant, an obstacle beside the path, a varying push) in a
loop, one step at a time, as a 500 Hz controller would, and the time of every call is
recorded after a warm-up; median and p99 are reported. The artifact's time includes
packing the input vector and bringing the output vector back to the host (the state
stays on the device); the live step's (`jaxwbc.Controller`, the same packed step
compiled in-process), its packing of the numpy `Observation` and reading the command;
the baseline's, its NumPy maths and the OSQP update + solve.

The process runs as `jaxwbc run` does: the in-line flags (`runtime.IN_LINE_FLAGS`) and
synchronous dispatch; `--no-in-line` leaves both out, as the package did before the step
was one in-line loop (run both, one after the other, for their ratio).

Run: python benchmarks/latency.py [--calls 100000] [--warmup 2000] [--no-in-line]
"""

from __future__ import annotations

import argparse
import sys
import tempfile
import time
from pathlib import Path

from jaxwbc import runtime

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
from rollout import NumpyController, numpy_inputs  # noqa: E402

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


def measure(call, calls: int, warmup: int) -> np.ndarray:
    for k in range(warmup):
        call(k)
    times = np.empty(calls)
    for k in range(calls):
        start = time.perf_counter()
        call(k)
        times[k] = time.perf_counter() - start
    return times * 1e6


def main() -> None:
    parser = argparse.ArgumentParser(description=__doc__.splitlines()[0])
    parser.add_argument("--calls", type=int, default=100_000)
    parser.add_argument("--warmup", type=int, default=2_000)
    parser.add_argument("--no-in-line", action="store_true",
                        help="no in-line flags, asynchronous dispatch (as before)")  # fmt: skip
    args = parser.parse_args()

    params, robot = jaxwbc.Params.default(), jaxwbc.Robot.mir100_ur10e()
    log = record_log(params, robot)
    rows = []

    with tempfile.TemporaryDirectory() as folder:
        path = export.export_to_file(
            Path(folder) / "c.jaxwbc", params, robot, max_obstacles=MAX_OBSTACLES
        )
        loaded = export.load(path)
    inputs = [loaded.pack_input(obs, DT, k == 0) for k, obs in enumerate(log)]
    carry = {"state": loaded.zero_state()}

    def artifact_step(k):
        carry["state"], output = loaded(inputs[k % LOG_STEPS], carry["state"])
        return np.asarray(output)

    rows.append(("exported artifact, float64", measure(artifact_step, args.calls, args.warmup)))

    controller = jaxwbc.Controller(params, robot, dt=DT)
    controller.init(log[0])

    def live_step(k):
        # numpy leaves, as a sensor driver gives them (a jnp.asarray per leaf costs more
        # than the step: ~140 us each, measured)
        command = controller.step(log[k % LOG_STEPS])
        return np.asarray(command.wheel_speeds), np.asarray(command.joint_speeds)

    rows.append(
        ("live jitted step (jaxwbc.Controller)", measure(live_step, args.calls, args.warmup))
    )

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
    rows.append(("NumPy + OSQP baseline", measure(baseline_step, baseline_calls, 200)))

    reference = np.median(rows[-1][1])
    setting = "in-line flags, synchronous dispatch" if IN_LINE else "no in-line flags"
    print(f"{args.calls} calls after {args.warmup} warm-up calls (baseline: {baseline_calls}); "
          f"{setting}\n")  # fmt: skip
    print("| step | median (us) | p99 (us) | baseline median / this |")
    print("|---|---:|---:|---:|")
    for name, times in rows:
        median = np.median(times)
        print(f"| {name} | {median:.0f} | {np.percentile(times, 99):.0f} | "
              f"{reference / median:.2f} |")  # fmt: skip


if __name__ == "__main__":
    main()
