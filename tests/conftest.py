"""Strict test configuration: CPU flags before jax starts, x64 on, rank promotion raises."""

from jaxwbc import runtime

runtime.configure()

import jax  # noqa: E402
import pytest  # noqa: E402

jax.config.update("jax_enable_x64", True)
jax.config.update("jax_numpy_rank_promotion", "raise")


@pytest.fixture
def posed_model():
    """`pose(base_pose, q_arm) -> (model, data)`: the shipped MuJoCo model at that pose with
    its forward kinematics run, MuJoCo's frames and velocities being the reference."""
    import mujoco

    from jaxwbc.sim import model as model_lib

    def pose(base_pose, q_arm):
        model = model_lib.load_model()
        data = mujoco.MjData(model)
        data.qpos[:3], data.qpos[3:9] = base_pose, q_arm
        mujoco.mj_forward(model, data)
        return model, data

    return pose


# --- what the real-time tests share (test_faults, test_replay, test_loop) -------------


@pytest.fixture(scope="session")
def live():
    """The live controller with the default Params, compiled once for the session."""
    import jaxwbc
    from jaxwbc.deploy.backend import LiveBackend

    return LiveBackend(jaxwbc.Params.default())


@pytest.fixture(scope="session")
def exported_artifact(tmp_path_factory):
    """`jaxwbc export`'s artifact of the default Params (its path)."""
    import jaxwbc
    from jaxwbc import export

    folder = tmp_path_factory.mktemp("artifact")
    return export.export_to_file(folder / "c.jaxwbc", jaxwbc.Params.default())


@pytest.fixture(scope="session")
def recorded_run(exported_artifact, tmp_path_factory):
    """A real-time run of the exported artifact with a fault and a reset in it: (its log's
    path, its summary)."""
    import dataclasses

    from realtime_runs import DEFAULTS, RELAXED, run_loop

    from jaxwbc.deploy import faults as faults_lib
    from jaxwbc.deploy.backend import ArtifactBackend
    from jaxwbc.deploy.sim_robot import SimRobot

    folder = tmp_path_factory.mktemp("replay")
    config = dataclasses.replace(RELAXED, wrench_max_age=DEFAULTS.wrench_max_age)
    robot = SimRobot("shuttle", faults=(faults_lib.Fault("stale-wrench", 0.5, 0.2),), seed=5)
    backend = ArtifactBackend(exported_artifact)
    _, summary, _ = run_loop(backend, folder, robot, config, 1.6, (1.0,))
    return folder / "run.mcap", summary
