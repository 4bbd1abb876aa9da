"""From simulation to the robot: the real-time loop and what stands around it.

- `interface`: the `RobotInterface` Protocol (`start`, `read`, `send`, `stop`, `close`),
  the time-stamped `Reading` and the `CommunicationError` a robot raises.
- `sim_robot`: the shipped model stepped by native MuJoCo at wall-clock rate in its own
  thread, with the simulated operator, sensor latency and jitter, and `faults`.
- `watchdog`: the named safety rules, the ramp to zero and the latch.
- `speed_profile`: the speed limits of a run (`collaborative` by default).
- `backend`: the controller a loop runs (an exported artifact, or the live `jaxwbc.step`).
- `loop`: `RealTimeLoop`, `jaxwbc run`'s perf_counter-scheduled loop.
- `log_process`: the run's log (`jaxwbc.mcap_log`, shared with `jaxwbc simulate --mcap`)
  written by a process of its own, fed through a shared-memory ring.
- `replay`: a logged run re-run through a controller (`jaxwbc replay`).
- `ur`, `mir`: the hardware adapters (UR10e through ur_rtde, the MiR base through a
  velocity callback), imported only when used; `hardware` joins them into one robot.

Here "robot" is always the machine the loop talks to (a `RobotInterface`); the
`jaxwbc.Robot` that describes it (lengths, wheels, the load) is its `geometry`: a
backend's, the guard's and the adapters' attribute and argument of that name. An
artifact's geometry is the one it was exported for, read from its header.
"""
