"""`jaxwbc run` (the real-time loop against a robot) and `jaxwbc replay` (a log re-run)."""

from __future__ import annotations

import argparse
import os

from jaxwbc.deploy.speed_profile import PROFILES


def add_parsers(add_command) -> None:
    """Register `run` and `replay` with the CLI's `add_command`."""
    from jaxwbc.deploy.faults import KINDS

    run = add_command(
        "run",
        help="run the controller in real time against the simulated or the real robot",
        description="Run an exported artifact (or the live controller) at the control rate "
        "against a robot, with the watchdogs, the ramp-and-latch stop, the speed profile "
        "and an MCAP log of every step. SIGUSR1 asks for a reset of a latched stop; "
        "Ctrl-C stops (ramped) and closes the log.",
    )
    which = run.add_mutually_exclusive_group()
    which.add_argument("--artifact", metavar="PATH", default=None,
                       help="an exported controller (`jaxwbc export`)")  # fmt: skip
    which.add_argument("--params", metavar="FILE", default=None,
                       help="run the live controller with this parameter file")  # fmt: skip
    run.add_argument(
        "--robot", default="sim", metavar="ROBOT",
        help="'sim' (native MuJoCo in real time), or MODULE:FUNCTION returning a "
        "RobotInterface (e.g. your wiring of jaxwbc.deploy.hardware.HardwareRobot)",
    )  # fmt: skip
    run.add_argument("--rate", type=float, default=500.0, help="control rate, Hz")
    run.add_argument("--duration", type=float, default=None, metavar="S",
                     help="stop after S seconds (none: until Ctrl-C)")  # fmt: skip
    run.add_argument("--log", default=None, metavar="PATH",
                     help="the MCAP log, a new file (default: run-DATE-TIME.mcap)")  # fmt: skip
    run.add_argument("--profile", choices=tuple(PROFILES), default="collaborative",
                     help="speed limits (jaxwbc/deploy/speed_profile.py)")  # fmt: skip
    run.add_argument("--watchdog", metavar="FILE", default=None,
                     help="TOML with a [watchdog] table of thresholds")  # fmt: skip
    run.add_argument("--pin", default="auto", metavar="CORE",
                     help="the core the loop's thread (and XLA's) run on, the processes the "
                     "run starts kept off it; the loop spins there between cycles (it sleeps "
                     "under --realtime); auto: this process's last core where it has two or "
                     "more; none: not pinned")  # fmt: skip
    run.add_argument("--realtime", action="store_true",
                     help="SCHED_FIFO priority and locked memory for the loop, where this "
                     "user may (else a one-line warning and the normal mode)")  # fmt: skip
    sim = run.add_argument_group("simulated robot (--robot sim)")
    sim.add_argument("--scenario", default="shuttle", help="start pose, operator, obstacles")
    sim.add_argument("--seed", type=int, default=None,
                     help="operator draw (none: the nominal operator)")  # fmt: skip
    sim.add_argument("--latency", type=float, default=0.0, metavar="S", help="sensor latency")
    sim.add_argument("--jitter", type=float, default=0.0, metavar="S",
                     help="further uniform sensor delay per read")  # fmt: skip
    sim.add_argument(
        "--inject", action="append", default=[], metavar="KIND@S[+D]",
        help=f"inject a fault S seconds in, for D seconds; KIND in {', '.join(KINDS)}",
    )  # fmt: skip
    run.set_defaults(handler=run_command)

    replay = add_command(
        "replay",
        help="re-run a logged run's observations through a controller",
        description="Feed the observations of a `jaxwbc run` log to its controller (the "
        "same artifact or the logged parameters: reproduces the commands) or to other "
        "parameters (what they would have commanded); the last line is the largest "
        "command difference.",
    )
    replay.add_argument("log", metavar="LOG.mcap")
    replay.add_argument("--params", metavar="FILE", default=None,
                        help="replay the live controller with these parameters")  # fmt: skip
    replay.add_argument("--artifact", metavar="PATH", default=None,
                        help="the run's artifact (default: its logged path)")  # fmt: skip
    replay.set_defaults(handler=replay_command)


def _check_arguments(args) -> tuple:
    """Every plain argument checked before anything heavy; returns the parsed faults."""
    from jaxwbc.deploy import faults
    from jaxwbc.deploy.loop import check_timing
    from jaxwbc.deploy.sim_robot import check_delays
    from jaxwbc.errors import ConfigError

    args.pin = _pin(args.pin)
    check_timing(rate=args.rate, duration=args.duration, pin=args.pin)
    check_delays(latency=args.latency, jitter=args.jitter, prefix="--")
    injected = tuple(faults.parse(text) for text in args.inject)
    if args.robot != "sim":
        if injected:
            raise ConfigError("--inject", args.inject, "faults are injected into --robot sim only")
        if not all(args.robot.partition(":")[::2]):
            raise ConfigError("--robot", args.robot, "must be 'sim' or MODULE:FUNCTION")
    return injected


def _robot(args, injected):
    from jaxwbc.errors import ConfigError

    if args.robot == "sim":  # in its own process: its physics never takes the loop's core
        from jaxwbc.deploy.realtime import ROBOT_PRIORITY
        from jaxwbc.deploy.sim_process import SimRobotProcess

        return SimRobotProcess(args.scenario, latency=args.latency, jitter=args.jitter,
                               faults=injected, seed=args.seed,
                               priority=ROBOT_PRIORITY if args.realtime else None)  # fmt: skip
    module_name, _, function = args.robot.partition(":")
    import importlib

    try:
        factory = getattr(importlib.import_module(module_name), function)
    except (ImportError, AttributeError) as error:
        raise ConfigError("--robot", args.robot, f"cannot be imported: {error}") from None
    return factory()


def _pin(value: str) -> int | None:
    """--pin's core: a number, "none", or "auto" (the last of this process's cores, where it
    may run on two or more: the loop then has a core of its own, measured to hold 1 kHz
    beside the simulated robot on two cores where an unpinned loop held 500 Hz only)."""
    from jaxwbc.errors import ConfigError

    if value == "none":
        return None
    if value == "auto":
        cores = sorted(os.sched_getaffinity(0))
        return cores[-1] if len(cores) >= 2 else None
    try:
        return int(value)
    except ValueError:
        raise ConfigError("--pin", value, "a core number, auto or none") from None


def run_command(args: argparse.Namespace) -> int:
    import signal
    import time
    from pathlib import Path

    import jax

    # one call a cycle, waited for at once: dispatching it to another thread only adds a
    # hand-over to the cycle
    jax.config.update("jax_cpu_enable_async_dispatch", False)
    from jaxwbc import __version__, files, params_file, runtime
    from jaxwbc.control.controller import Params
    from jaxwbc.control.robot import Robot
    from jaxwbc.deploy import backend as backend_lib
    from jaxwbc.deploy import speed_profile
    from jaxwbc.deploy.log_process import LogProcess
    from jaxwbc.deploy.loop import RealTimeLoop
    from jaxwbc.deploy.watchdog import WatchdogConfig
    from jaxwbc.errors import ConfigError, FileError

    injected = _check_arguments(args)
    profile = speed_profile.get(args.profile)
    watchdog = WatchdogConfig()
    if args.watchdog:
        table = files.read_toml(args.watchdog, "watchdog file")
        for key in table:
            if key != "watchdog":
                raise ConfigError(f"{args.watchdog}: [{key}]", table[key],
                                  "unknown table; the thresholds go in [watchdog]")  # fmt: skip
        watchdog = WatchdogConfig.from_dict(table.get("watchdog", {}), "watchdog")
    if args.log is None:
        args.log = time.strftime("run-%Y%m%d-%H%M%S.mcap")
    if Path(args.log).exists():  # checked now, not after the robot is up
        raise FileError(args.log, "the log exists already: choose another path")
    if args.artifact:
        backend = backend_lib.ArtifactBackend(args.artifact)
        if backend.tunable:  # the profile's box as the parameters it takes
            backend.set_params(profile.params(backend.params, backend.geometry))
    else:
        params = params_file.read(args.params) if args.params else Params.default()
        geometry = Robot.mir100_ur10e()
        backend = backend_lib.LiveBackend(profile.params(params, geometry), geometry)
    robot = _robot(args, injected)
    loop = RealTimeLoop(robot, backend, rate=args.rate, watchdog=watchdog, profile=profile,
                        pin=args.pin, realtime=args.realtime)  # fmt: skip
    malloc = runtime.allocator()  # once: where not loaded it asks ldconfig
    metadata = {
        "controller": backend.describe(), "rate": args.rate, "profile": args.profile,
        "watchdog": loop.watchdog.config.__dict__, "robot": args.robot,
        "scenario": args.scenario if args.robot == "sim" else None, "inject": args.inject,
        "versions": {"jaxwbc": __version__, "jax": jax.__version__},
        "malloc": malloc,
    }  # fmt: skip
    loop.log = LogProcess(args.log, metadata)  # encoded and written off the loop's core

    def stop(signum, _frame):  # a first Ctrl-C ramps to zero; a second one interrupts
        loop.request_stop()
        signal.signal(signum, signal.default_int_handler)

    signal.signal(signal.SIGUSR1, lambda *_: loop.request_reset())
    signal.signal(signal.SIGINT, stop)
    signal.signal(signal.SIGTERM, stop)
    print(f"run: {args.robot} robot at {args.rate:g} Hz, {args.profile} profile, log {args.log}"
          " (Ctrl-C stops; kill -USR1 resets a latched stop)", flush=True)  # fmt: skip
    print(f"run: {malloc}", flush=True)

    def started():
        if loop.startup_warning:
            print(f"run: warning: {loop.startup_warning}", flush=True)

    loop.on_start = started
    summary = loop.run(args.duration)
    work = sorted(summary.work)
    p99 = work[int(0.99 * (len(work) - 1))] if work else float("nan")
    print(f"{summary.steps} steps, {summary.controller_steps} controller steps, "
          f"{summary.missed} deadline misses, step + I/O p99 {1e6 * p99:.0f} us, "
          f"{summary.resets} resets, {summary.speed_limited} speed-limited")  # fmt: skip
    for time_s, rule, detail in summary.trips:
        print(f"  trip at {time_s:.3f} s: {rule}: {detail}")
    print(f"wrote {args.log}")
    return 0


def replay_command(args: argparse.Namespace) -> int:
    from jaxwbc.deploy.replay import replay

    result = replay(args.log, args.params, args.artifact)
    what = f"the parameters of {args.params}" if args.params else "the run's own controller"
    print(f"replayed {len(result.steps)} controller steps of {args.log} with {what} "
          f"({result.controller['kind']})")  # fmt: skip
    print(f"max command difference: {result.max_difference:.3g} rad/s over "
          f"{len(result.steps)} steps")  # fmt: skip
    return 0
