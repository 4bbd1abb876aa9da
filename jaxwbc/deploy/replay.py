"""A logged run re-run through a controller: `jaxwbc replay LOG.mcap [--params P.json]`.

Every step on which the run's controller ran (`/jaxwbc/info` `ran`) is given the
logged observation, period and reset flag, in order, so the controller's state follows
the run's, and the command it returns is compared with the run controller's own
(`/jaxwbc/info` `controller_command`: before the speed guard and any ramp, not what
`/jaxwbc/command` says was sent). With the run's own controller (the same artifact,
checked by its SHA-256, or the live step with the logged parameters) on the same
machine and jaxlib, the commands are reproduced exactly (another jaxlib or CPU compiles
anew and may round differently); with other parameters (the run's speed profile
applied to them too) they are what those would have commanded on the same recording.
"""

from __future__ import annotations

import dataclasses
from pathlib import Path

import numpy as np

from jaxwbc import mcap_log, params_file
from jaxwbc.control import controller as ctl
from jaxwbc.control.robot import Robot
from jaxwbc.deploy import backend as backend_lib
from jaxwbc.deploy import speed_profile
from jaxwbc.errors import ArtifactError, ConfigError, FileError


@dataclasses.dataclass
class ReplayResult:
    steps: np.ndarray  # (N,) loop step of each controller call
    logged: np.ndarray  # (N, 8) the run's controller commands, rad/s
    replayed: np.ndarray  # (N, 8) this replay's
    controller: dict  # what was replayed

    @property
    def max_difference(self) -> float:
        return float(np.max(np.abs(self.replayed - self.logged))) if len(self.steps) else 0.0


def _observation(message: dict) -> ctl.Observation:
    return ctl.Observation(
        wrench=np.asarray(message["wrench"], np.float64),
        base_pose=np.asarray(message["base_pose"], np.float64),
        q_arm=np.asarray(message["q_arm"], np.float64),
        obstacles=np.asarray(message["obstacles"], np.float64).reshape(-1, 3),
        obstacle_velocities=np.asarray(message["obstacle_velocities"], np.float64).reshape(-1, 3),
        obstacle_mask=np.asarray(message["obstacle_mask"], bool),
        time=np.float64(message["time"]),
    )


def make_backend(metadata: dict, params_path: str | None, artifact: str | None):
    """The controller to replay with (see the module docstring)."""
    logged = metadata.get("controller", {})
    kind = logged.get("kind")
    if kind not in ("artifact", "live"):
        raise ConfigError(
            "controller.kind", kind,
            "replay needs a `jaxwbc run` log; a simulated rollout logs every log_every-th step",
        )  # fmt: skip
    if params_path is not None:
        params = params_file.read(params_path)
        if metadata.get("profile") in speed_profile.PROFILES:
            params = speed_profile.get(metadata["profile"]).params(params, Robot.mir100_ur10e())
        return backend_lib.LiveBackend(params)
    if kind == "artifact":
        path = artifact or logged["artifact"]
        if not Path(path).exists():
            raise FileError(path, "the run's artifact is not here: pass --artifact PATH")
        params = params_file.from_json(logged["params"]) if logged["variant"] == "tunable" else None
        backend = backend_lib.ArtifactBackend(path, params)
        if backend.sha256 != logged["sha256"]:
            raise ArtifactError(
                f"{path}: not the run's artifact (SHA-256 {backend.sha256[:12]}..., the log "
                f"says {logged['sha256'][:12]}...)"
            )
        return backend
    return backend_lib.LiveBackend(params_file.from_json(logged["params"]))


def replay(log_path: str | Path, params_path: str | None = None,
           artifact: str | None = None) -> ReplayResult:  # fmt: skip
    metadata, topics = mcap_log.read(log_path)
    observations = {m["step"]: m for _, m in topics["/jaxwbc/observation"]}
    backend = make_backend(metadata, params_path, artifact)
    steps, logged, replayed = [], [], []
    for _, info in topics["/jaxwbc/info"]:
        if not info["ran"] or info["step"] not in observations:
            continue
        message = observations[info["step"]]
        command, _ = backend.step(_observation(message), message["dt"], message["reset"])
        steps.append(info["step"])
        ran = info["controller_command"]
        logged.append(ran["wheel_speeds"] + ran["joint_speeds"])
        replayed.append(command.vector())
    return ReplayResult(
        steps=np.asarray(steps, int),
        logged=np.asarray(logged, np.float64).reshape(-1, 8),
        replayed=np.asarray(replayed, np.float64).reshape(-1, 8),
        controller=backend.describe(),
    )
