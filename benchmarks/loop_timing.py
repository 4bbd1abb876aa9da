"""Timing of `jaxwbc run`'s real-time loop on this machine: the exported artifact against
the simulated robot (native MuJoCo in its own thread), as `jaxwbc run --robot sim` runs.

For each rate (500 Hz and 1 kHz by default) it runs `--steps` cycles and reports the
period jitter (the wake-up's lateness after each cycle's due time: median, p99, max),
the step + I/O time of a cycle (read, watchdog, controller, speed guard, send: median,
p99), the deadline misses per 10,000 periods (a cycle whose step + I/O ended past its
period, plus whole periods skipped), and the simulated robot's physics stalls of more
than one timestep. The log is written as in `jaxwbc run` (by its writer thread). The
watchdogs run with thresholds too wide to trip, so that the controller runs in every
cycle (a trip would latch it and make the later cycles cheaper).

Run: python benchmarks/loop_timing.py [--steps 10000] [--rates 500 1000] [--pin CORE]
"""

from __future__ import annotations

import argparse
import tempfile
import time
from pathlib import Path

import jax
import numpy as np

jax.config.update("jax_enable_x64", True)

import jaxwbc  # noqa: E402
from jaxwbc import export  # noqa: E402
from jaxwbc.deploy import mcap_log  # noqa: E402
from jaxwbc.deploy.backend import ArtifactBackend  # noqa: E402
from jaxwbc.deploy.loop import RealTimeLoop  # noqa: E402
from jaxwbc.deploy.sim_robot import SimRobot  # noqa: E402
from jaxwbc.deploy.watchdog import WatchdogConfig  # noqa: E402


def measure(artifact: Path, rate: float, steps: int, pin: int | None, folder: Path) -> dict:
    robot = SimRobot("shuttle")
    config = WatchdogConfig(
        wrench_max_age=10.0, joints_max_age=10.0, base_max_age=10.0, command_ack_max_age=10.0,
        comm_timeout=10.0, deadline_misses=10**9, controller_faults=10**9,
    )  # fmt: skip
    log = mcap_log.McapLog(folder / f"loop_{rate:g}.mcap", {"benchmark": True})
    loop = RealTimeLoop(robot, ArtifactBackend(artifact), rate=rate, watchdog=config, log=log,
                        pin=pin)  # fmt: skip
    summary = loop.run(steps / rate)
    lateness = np.asarray(summary.lateness) * 1e6
    work = np.asarray(summary.work) * 1e6
    return {
        "rate": rate, "cycles": summary.steps,
        "jitter_us": (np.median(lateness), np.percentile(lateness, 99), lateness.max()),
        "work_us": (np.median(work), np.percentile(work, 99)),
        "misses_per_10k": 1e4 * summary.missed / max(1, summary.steps + summary.skipped),
        "trips": sorted({rule for _, rule, _ in summary.trips}),
        "controller_steps": summary.controller_steps,
        "sim_late": robot.late_steps, "sim_steps": robot.physics_steps,
    }  # fmt: skip


def main() -> None:
    parser = argparse.ArgumentParser(description=__doc__.splitlines()[0])
    parser.add_argument("--steps", type=int, default=10_000)
    parser.add_argument("--rates", type=float, nargs="+", default=[500.0, 1000.0])
    parser.add_argument("--pin", type=int, default=None, help="pin the loop's thread")
    args = parser.parse_args()
    with tempfile.TemporaryDirectory() as folder:
        folder = Path(folder)
        artifact = export.export_to_file(folder / "c.jaxwbc", jaxwbc.Params.default())
        print(f"loop timing, {args.steps} cycles per rate, artifact + simulated robot"
              f"{'' if args.pin is None else f', loop pinned to core {args.pin}'}")  # fmt: skip
        print("| rate | jitter median / p99 / max (us) | step + I/O median / p99 (us) "
              "| misses per 10k | sim physics stalls | controller steps |")  # fmt: skip
        print("|---:|---:|---:|---:|---:|---:|")
        for rate in args.rates:
            r = measure(artifact, rate, args.steps, args.pin, folder)
            j, w = r["jitter_us"], r["work_us"]
            print(f"| {rate:g} Hz | {j[0]:.0f} / {j[1]:.0f} / {j[2]:.0f} | {w[0]:.0f} / "
                  f"{w[1]:.0f} | {r['misses_per_10k']:.1f} | {r['sim_late']} of "
                  f"{r['sim_steps']} | {r['controller_steps']} of {r['cycles']} |",
                  flush=True)  # fmt: skip
            time.sleep(0.5)


if __name__ == "__main__":
    main()
