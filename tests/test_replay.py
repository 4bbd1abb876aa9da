"""The crash-safe log and the replay: a run killed with SIGKILL leaves its log readable to
within a second of the kill, and `jaxwbc replay` of a run's log (a fault, a reset and a
restart of the controller in it) reproduces every logged command exactly."""

from __future__ import annotations

import argparse
import json
import re
import signal
import subprocess
import sys
import time

import jax.numpy as jnp
import numpy as np
import pytest

import jaxwbc
from jaxwbc import mcap_log
from jaxwbc.deploy import command as deploy_command

pytestmark = pytest.mark.slow  # real time: `pytest -m "not slow"` leaves it out


def test_kill_9_leaves_a_log_readable_to_within_a_second_of_the_kill(tmp_path):
    path = tmp_path / "killed.mcap"
    process = subprocess.Popen(
        [sys.executable, "-m", "jaxwbc.cli", "run", "--duration", "120", "--rate", "100",
         "--log", str(path), "--profile", "full"],
        stdout=subprocess.PIPE, stderr=subprocess.DEVNULL, text=True,
    )  # fmt: skip
    try:
        assert process.stdout.readline().startswith("run:")
        deadline = time.monotonic() + 120
        while time.monotonic() < deadline:  # the compile, then two seconds of steps
            time.sleep(0.5)
            try:
                topics = mcap_log.read(path)[1]
            except jaxwbc.UserError:
                continue
            steps = topics["/jaxwbc/command"]
            if steps and steps[-1][1]["step"] > 200:
                break
        time.sleep(0.8)
        process.send_signal(signal.SIGKILL)
        killed = time.time_ns()
        process.wait(timeout=10)
    finally:
        process.kill()
    metadata, topics = mcap_log.read(path)
    assert metadata["rate"] == 100.0
    steps = np.array([m["step"] for _, m in topics["/jaxwbc/command"]])
    assert steps[0] == 0 and (np.diff(steps) > 0).all()  # in order (a late cycle skips ahead)
    assert len(steps) == len(topics["/jaxwbc/timing"])  # every step's messages, none cut
    last = topics["/jaxwbc/command"][-1][0]
    assert killed - 1e9 <= last <= killed


def test_replay_reproduces_the_logged_commands_exactly(recorded_run, tmp_path, capsys):
    path, summary = recorded_run
    assert summary.resets == 1 and summary.trips  # the log holds a restart of the controller
    replay = deploy_command.replay_command  # the CLI's handler (main would reconfigure XLA)
    assert replay(argparse.Namespace(log=str(path), params=None, artifact=None)) == 0
    last = capsys.readouterr().out.strip().splitlines()[-1]
    match = re.fullmatch(r"max command difference: (\S+) rad/s over (\d+) steps", last)
    assert match, last
    assert float(match.group(1)) == 0.0
    assert int(match.group(2)) == summary.controller_steps

    other = jaxwbc.Params.default().replace(alpha_a=jnp.asarray(0.5), alpha_d=jnp.asarray(2.0))
    params = tmp_path / "other.json"
    params.write_text(json.dumps(jaxwbc.params_file.to_json(other)))
    assert replay(argparse.Namespace(log=str(path), params=str(params), artifact=None)) == 0
    last = capsys.readouterr().out.strip().splitlines()[-1]
    assert float(re.search(r"difference: (\S+)", last).group(1)) > 1e-3
