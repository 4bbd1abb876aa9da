"""Timing of `jaxwbc run`'s real-time loop on this machine: the exported artifact against
the simulated robot (native MuJoCo in its own process), as `jaxwbc run --robot sim` runs,
with its XLA flags and synchronous dispatch.

Two robots: `sim` (the simulated robot, `SimRobotProcess`) and `still` (one fixed
reading, answered at once: the loop and the controller alone). For each rate (500 Hz and
1 kHz by default) it runs `--steps` cycles and reports the
period jitter (the wake-up's lateness after each cycle's due time: median, p99, max),
the step + I/O time of a cycle (read, watchdog, controller, speed guard, send: median,
p99), and the deadline misses per 10,000 periods (a cycle whose step + I/O ended past
its period, plus whole periods skipped). The log is written as in `jaxwbc run` (by its
writer process, `LogProcess`). The
watchdogs run with thresholds too wide to trip, so that the controller runs in every
cycle (a trip would latch it and make the later cycles cheaper).

Run: python benchmarks/loop_timing.py [--steps 10000] [--rates 500 1000] [--pin CORE]
     [--realtime]
"""

from __future__ import annotations

import argparse
import dataclasses
import tempfile
import time
from pathlib import Path

from jaxwbc import runtime

runtime.use_tcmalloc()  # as `jaxwbc run` (JAXWBC_MALLOC=system to compare)
runtime.configure(in_line=True)  # as `jaxwbc run`

import jax  # noqa: E402
import numpy as np  # noqa: E402

jax.config.update("jax_enable_x64", True)
jax.config.update("jax_cpu_enable_async_dispatch", False)

import jaxwbc  # noqa: E402
from jaxwbc import export  # noqa: E402
from jaxwbc.deploy.backend import ArtifactBackend  # noqa: E402
from jaxwbc.deploy.log_process import LogProcess  # noqa: E402
from jaxwbc.deploy.loop import RealTimeLoop  # noqa: E402
from jaxwbc.deploy.realtime import ROBOT_PRIORITY  # noqa: E402
from jaxwbc.deploy.sim_process import SimRobotProcess  # noqa: E402
from jaxwbc.deploy.watchdog import WatchdogConfig  # noqa: E402


class StillRobot:
    """A robot that answers at once with one fixed reading, freshly stamped: the loop and
    the controller alone, without a simulation sharing the process (GIL, XLA's pool)."""

    def __init__(self, reading):
        self.reading, self.command_stamp = reading, float("nan")

    def start(self):
        pass

    def read(self):
        now = time.perf_counter()
        return dataclasses.replace(self.reading, stamps=dict.fromkeys(self.reading.stamps, now),
                                   command_stamp=self.command_stamp)  # fmt: skip

    def send(self, command, stamp):
        self.command_stamp = stamp

    def stop(self):
        pass

    def close(self):
        pass

    def events(self):
        return []


def measure(artifact: Path, rate: float, steps: int, pin: int | None, folder: Path,
            robot_kind: str, realtime: bool = False) -> dict:  # fmt: skip
    # as `jaxwbc run --realtime --robot sim`: the physics thread one priority below the loop
    robot = SimRobotProcess("shuttle", priority=ROBOT_PRIORITY if realtime else None)
    if robot_kind == "still":
        robot.start()
        first = robot.read()
        robot.close()
        robot = StillRobot(first)
    config = WatchdogConfig(
        wrench_max_age=10.0, joints_max_age=10.0, base_max_age=10.0, command_ack_max_age=10.0,
        comm_timeout=10.0, deadline_misses=10**9, controller_faults=10**9,
    )  # fmt: skip
    log = LogProcess(folder / f"loop_{robot_kind}_{rate:g}.mcap", {"benchmark": True})
    loop = RealTimeLoop(robot, ArtifactBackend(artifact), rate=rate, watchdog=config, log=log,
                        pin=pin, realtime=realtime)  # fmt: skip
    summary = loop.run(steps / rate)
    lateness = np.asarray(summary.lateness) * 1e6
    work = np.asarray(summary.work) * 1e6
    return {
        "rate": rate, "cycles": summary.steps,
        "jitter_us": (np.median(lateness), np.percentile(lateness, 99), lateness.max()),
        "work_us": (np.median(work), np.percentile(work, 99), np.percentile(work, 99.9),
                    work.max()),
        "misses_per_10k": 1e4 * summary.missed / max(1, summary.steps + summary.skipped),
        "trips": sorted({rule for _, rule, _ in summary.trips}),
        "controller_steps": summary.controller_steps,
    }  # fmt: skip


def main() -> None:
    parser = argparse.ArgumentParser(description=__doc__.splitlines()[0])
    parser.add_argument("--steps", type=int, default=10_000)
    parser.add_argument("--rates", type=float, nargs="+", default=[500.0, 1000.0])
    parser.add_argument("--pin", type=int, default=None, help="pin the loop's thread")
    parser.add_argument("--realtime", action="store_true", help="as `jaxwbc run --realtime`")
    args = parser.parse_args()
    with tempfile.TemporaryDirectory() as folder:
        folder = Path(folder)
        artifact = export.export_to_file(folder / "c.jaxwbc", jaxwbc.Params.default())
        print(f"loop timing, {args.steps} cycles per rate, artifact + simulated robot"
              f"{'' if args.pin is None else f', loop pinned to core {args.pin}'}; "
              f"{runtime.allocator()}")  # fmt: skip
        print("| robot | rate | jitter median / p99 / max (us) | step + I/O p50 / p99 / p99.9 "
              "/ max (us) | misses per 10k | controller steps |")  # fmt: skip
        print("|---|---:|---:|---:|---:|---:|")
        for robot_kind, rate in ((kind, rate) for kind in ("sim", "still") for rate in args.rates):
            r = measure(artifact, rate, args.steps, args.pin, folder, robot_kind, args.realtime)
            j, w = r["jitter_us"], r["work_us"]
            print(f"| {robot_kind} | {rate:g} Hz | {j[0]:.0f} / {j[1]:.0f} / {j[2]:.0f} | "
                  f"{w[0]:.0f} / {w[1]:.0f} / {w[2]:.0f} / {w[3]:.0f} | "
                  f"{r['misses_per_10k']:.1f} | "
                  f"{r['controller_steps']} of {r['cycles']} |",
                  flush=True)  # fmt: skip
            time.sleep(0.5)


if __name__ == "__main__":
    main()
