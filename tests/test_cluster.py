"""Sweeps across processes: claims (exactly once), two drivers on one directory, and a
real local Ray cluster (two worker processes, one of them killed mid-task)."""

from __future__ import annotations

import json
import os
import signal
import subprocess
import sys
import threading
import time
from collections import Counter
from pathlib import Path

import numpy as np
import pytest

from jaxwbc import testing
from jaxwbc.sweep import claims as claims_lib
from jaxwbc.sweep import run as run_lib
from jaxwbc.sweep import spec as spec_lib

pytestmark = pytest.mark.slow  # real time or a Ray cluster: `pytest -m "not slow"` skips


def spec_text(duration: float) -> str:
    return testing.small_sweep_spec(duration=duration, settings=12, chunk=2)


def read_table(path: Path) -> np.ndarray:
    rows = path.read_text().strip().splitlines()[1:]
    return np.array([[float(v) for v in row.split(",")] for row in rows])


def computed_chunks(out: Path) -> Counter:
    lines = (out / "chunks.log").read_text().strip().splitlines()
    return Counter(json.loads(line)["chunk"] for line in lines)


def assert_same_table(a: Path, b: Path) -> None:
    x, y = read_table(a), read_table(b)
    assert x.shape == y.shape
    np.testing.assert_array_equal(x[:, 0], np.arange(x.shape[0]))  # every setting, in order
    np.testing.assert_allclose(x, y, rtol=1e-9, atol=1e-12)


@pytest.fixture(scope="module")
def local_run(tmp_path_factory):
    spec = spec_lib.SweepSpec.loads(spec_text(0.6))
    out = tmp_path_factory.mktemp("local")
    return spec, run_lib.run(spec, out, progress=False)


# --- claims ------------------------------------------------------------------------------


def test_a_claim_is_exclusive_until_released_or_stale(tmp_path):
    first = claims_lib.Claims(tmp_path, claims_lib.new_owner(), stale_after=0.5)
    second = claims_lib.Claims(tmp_path, claims_lib.new_owner(), stale_after=0.5)
    try:
        assert first.try_claim(3) and not second.try_claim(3)
        time.sleep(1.0)  # the heartbeat (every 2 s) has not run: the claim looks stale
        os.utime(first.path(3), (time.time() - 10, time.time() - 10))
        assert second.try_claim(3)  # taken over
        assert json.loads(first.path(3).read_text())["owner"] == second.owner
        first.release(3)  # no longer first's: the file stays
        assert first.path(3).exists()
        second.release(3)
        assert not first.path(3).exists()
    finally:
        first.close()
        second.close()


def test_a_claim_of_an_exited_process_on_this_host_is_taken_over_at_once(tmp_path):
    dead = subprocess.run([sys.executable, "-c", "import os; print(os.getpid())"],
                          capture_output=True, text=True, check=True)  # fmt: skip
    owner = claims_lib.new_owner().split(":")
    (tmp_path / "chunk_00000.claim").write_text(
        json.dumps({"owner": f"{owner[0]}:{dead.stdout.strip()}:x"})
    )
    claims = claims_lib.Claims(tmp_path, claims_lib.new_owner(), stale_after=3600)
    try:
        assert claims.try_claim(0)
    finally:
        claims.close()


def test_two_drivers_on_one_directory_compute_each_chunk_once(local_run, tmp_path):
    spec, expected = local_run
    spec_file = tmp_path / "spec.toml"
    spec_file.write_text(spec_text(0.6))
    command = [sys.executable, "-m", "jaxwbc.cli", "--devices", "1", "sweep", str(spec_file),
               "--out", str(tmp_path / "out"), "--resume", "--no-progress"]  # fmt: skip
    drivers = [subprocess.Popen(command, stdout=subprocess.PIPE, stderr=subprocess.PIPE,
                                text=True) for _ in range(2)]  # fmt: skip
    for driver in drivers:
        _, stderr = driver.communicate(timeout=600)
        assert driver.returncode == 0, stderr
    counts = computed_chunks(tmp_path / "out")
    n_chunks = run_lib.chunk_layout(spec)[1]
    assert sorted(counts) == list(range(n_chunks)) and set(counts.values()) == {1}
    owners = {json.loads(line)["owner"] for line in
              (tmp_path / "out" / "chunks.log").read_text().splitlines()}  # fmt: skip
    assert len(owners) == 2, "both drivers should have computed chunks"
    assert_same_table(tmp_path / "out" / "results.csv", expected)


# --- Ray -----------------------------------------------------------------------------------


@pytest.fixture(scope="module")
def ray_cluster():
    ray = pytest.importorskip("ray")
    ray.init(num_cpus=2, include_dashboard=False, log_to_driver=False)
    yield ray
    ray.shutdown()


def test_a_sweep_on_ray_equals_the_local_run(ray_cluster, local_run, tmp_path):
    spec, expected = local_run
    table = run_lib.run(spec, tmp_path, progress=False, ray="auto")
    assert_same_table(table, expected)
    counts = computed_chunks(tmp_path)
    assert set(counts.values()) == {1} and len(counts) == run_lib.chunk_layout(spec)[1]
    where = {
        json.loads(line)["where"] for line in (tmp_path / "chunks.log").read_text().splitlines()
    }
    assert all(w.startswith("ray:") for w in where)
    assert json.loads((tmp_path / "run.json").read_text())["devices"]["ray_cpus"] == 2


def test_a_worker_killed_mid_task_loses_no_setting(ray_cluster, tmp_path):
    import psutil

    # A duration the workers have not compiled yet: the first tasks spend ~10 s compiling.
    spec = spec_lib.SweepSpec.loads(spec_text(0.8))
    reference = run_lib.run(spec, tmp_path / "local", progress=False)
    result, errors = {}, []

    def drive():
        try:
            result["table"] = run_lib.run(spec, tmp_path / "ray", progress=False, ray="auto")
        except Exception as error:  # reported below
            errors.append(error)

    thread = threading.Thread(target=drive)
    thread.start()
    killed = None
    deadline = time.time() + 120
    while killed is None and time.time() < deadline and thread.is_alive():
        for process in psutil.process_iter(["pid", "cmdline"]):
            if "ray::_chunk_task" in " ".join(process.info["cmdline"] or []):
                os.kill(process.info["pid"], signal.SIGKILL)
                killed = process.info["pid"]
                break
        time.sleep(0.2)
    thread.join(timeout=600)
    assert not errors, errors
    assert killed is not None, "no running chunk task was found to kill"
    assert_same_table(result["table"], reference)
    counts = computed_chunks(tmp_path / "ray")
    assert set(counts.values()) == {1} and len(counts) == run_lib.chunk_layout(spec)[1]


def test_without_ray_the_flag_fails_in_one_line(tmp_path):
    argv = ["sweep", "--ray", "local", "--out", str(tmp_path / "o")]
    code = ("import sys; sys.modules['ray'] = None\n"
            f"from jaxwbc.cli import main; sys.exit(main({argv!r}))")  # fmt: skip
    result = subprocess.run([sys.executable, "-c", code], capture_output=True, text=True,
                            timeout=120)  # fmt: skip
    lines = result.stderr.strip().splitlines()
    assert result.returncode == 2 and len(lines) == 1, result.stderr
    assert 'pip install "jaxwbc[ray]"' in lines[0] and "Traceback" not in result.stderr
