"""Sweeps: spec validation before any compile, designs, the summary against brute force,
and resuming an interrupted sweep (every setting exactly once, same numbers)."""

from __future__ import annotations

import os
import signal
import subprocess
import sys
import time
from pathlib import Path

import numpy as np
import pytest

from jaxwbc import ConfigError, files, tables, testing
from jaxwbc.sweep import run as run_lib
from jaxwbc.sweep import spec as spec_lib

TINY = testing.small_sweep_spec(duration=0.6, settings=12, chunk=4)


@pytest.mark.parametrize(
    ("text", "field"),
    [
        ('colour = "red"\n[vary.beta]\nlow = 0.1\nhigh = 0.9', "colour"),
        ("[vary.gamma]\nlow = 0.1\nhigh = 0.9", "vary.gamma"),
        ("[vary.mass_default]\nlow = 1.0\nhigh = 9.0", "vary.mass_default"),
        ("[vary.beta]\nlow = 0.5\nhigh = 0.5", "vary.beta.high"),
        ("[vary.beta]\nlow = 0.1\nhigh = 1.5", "Params.beta"),
        ("[vary.eta]\nlow = 0.0\nhigh = 1.0\nscale = 'log'", "vary.eta.scale"),
        ("[vary.beta]\nvalues = [0.2, 0.4]", "vary.beta.values"),
        ('plant = "pybullet"\n[vary.beta]\nlow = 0.1\nhigh = 0.9', "plant"),
        ("settings = 0\n[vary.beta]\nlow = 0.1\nhigh = 0.9", "settings"),
        ("[fixed]\nbeta = 2.0\n[vary.eta]\nlow = 0.1\nhigh = 0.9", "Params.beta"),
    ],
)
def test_bad_specs_are_refused_naming_the_key(text, field):
    with pytest.raises(ConfigError, match=field.replace(".", r"\.")):
        spec_lib.SweepSpec.loads(text)


def test_designs_cover_their_ranges():
    spec = spec_lib.SweepSpec.loads(spec_lib.DEFAULT_SPEC)
    points = spec.design_points()
    assert set(points) == {"alpha_a", "alpha_d", "beta", "eta"}
    for axis in spec.axes:
        values = points[axis.field]
        assert values.shape == (spec.settings,)
        assert values.min() >= axis.low and values.max() <= axis.high
        # space-filling: every tenth of the (log-)range holds about a tenth of the points
        if axis.scale == "log":
            unit = np.log(values / axis.low) / np.log(axis.high / axis.low)
        else:
            unit = (values - axis.low) / (axis.high - axis.low)
        counts = np.histogram(unit, bins=10, range=(0, 1))[0]
        share = spec.settings / 10
        assert counts.min() >= 0.88 * share and counts.max() <= 1.12 * share
    lhs = spec_lib.latin_hypercube(50, 3, seed=1)
    for j in range(3):  # one point per stratum on every axis
        np.testing.assert_array_equal(np.sort(np.floor(lhs[:, j] * 50)), np.arange(50))
    grid = spec_lib.SweepSpec.loads("design = 'grid'\n[vary.beta]\nvalues = [0.2, 0.4, 0.6]\n"
                          "[vary.eta]\nlow = 0.1\nhigh = 1.0\ncount = 4")  # fmt: skip
    assert grid.settings == 12
    assert len({tuple(p) for p in zip(*grid.design_points().values(), strict=True)}) == 12


def test_summary_pareto_front_matches_brute_force():
    rng = np.random.default_rng(0)
    n = 300
    metrics = {
        "effort_mean": rng.uniform(1, 10, n),
        "distance_min": rng.uniform(0.2, 1.0, n),
        "tank_min": np.where(rng.random(n) < 0.1, 0.4, 1.0),
        "violation_safety_m": np.where(rng.random(n) < 0.1, 2e-3, 5e-4),  # tolerance 1 mm
        "qp_faults": np.where(rng.random(n) < 0.05, 3, 0),
    }
    varied = {"alpha_a": rng.uniform(0, 20, n)}
    summary = run_lib.summarise(varied, metrics, np.full(n, 0.5))
    ok = (metrics["tank_min"] >= 0.5) & (metrics["violation_safety_m"] < 1e-3) & (
        metrics["qp_faults"] == 0)  # fmt: skip
    expected = []
    for i in np.where(ok)[0]:
        dominated = any(
            ok[j] and metrics["effort_mean"][j] <= metrics["effort_mean"][i]
            and metrics["distance_min"][j] >= metrics["distance_min"][i] and j != i
            for j in range(n)
        )  # fmt: skip
        if not dominated:
            expected.append(i)
    got = [p["setting"] for p in summary["pareto_effort_vs_distance"]]
    assert sorted(got) == sorted(expected) and len(got) >= 3
    assert summary["passive_and_safe"] == ok.sum()
    assert summary["best"]["distance_min"]["setting"] == int(np.argmax(metrics["distance_min"]))


@pytest.fixture(scope="module")
def uninterrupted(tmp_path_factory):
    spec = spec_lib.SweepSpec.loads(TINY)
    table = run_lib.run(spec, tmp_path_factory.mktemp("whole"), progress=False)
    return spec, table.read_text()


def test_an_interrupted_sweep_resumes_to_the_same_table(uninterrupted, tmp_path, monkeypatch):
    spec, expected = uninterrupted
    written = []
    original = run_lib._write_chunk

    def dying_write(path, indices, columns):
        if len(written) == 1:  # die while writing the second chunk: a partial file stays
            path.with_name(path.name + ".partial").write_bytes(b"half a chunk")
            raise KeyboardInterrupt
        written.append(path)
        original(path, indices, columns)

    monkeypatch.setattr(run_lib, "_write_chunk", dying_write)
    with pytest.raises(KeyboardInterrupt):
        run_lib.run(spec, tmp_path, progress=False)
    assert len(list((tmp_path / "chunks").glob("chunk_*[0-9].npz"))) == 1
    monkeypatch.setattr(run_lib, "_write_chunk", original)
    with pytest.raises(ConfigError, match="--resume"):
        run_lib.run(spec, tmp_path, progress=False)  # a started directory needs --resume
    table = run_lib.run(spec, tmp_path, resume=True, progress=False)
    assert table.read_text() == expected
    rows = expected.strip().splitlines()[1:]
    assert [int(r.split(",")[0]) for r in rows] == list(range(spec.settings))
    other = spec_lib.SweepSpec.loads(TINY.replace("seed = 3", "seed = 4"))
    with pytest.raises(ConfigError, match="spec differs"):
        run_lib.run(other, tmp_path, resume=True, progress=False)


def test_kill_9_then_resume_from_the_command_line(uninterrupted, tmp_path):
    _, expected = uninterrupted
    spec_file = tmp_path / "tiny.toml"
    spec_file.write_text(TINY)
    out = tmp_path / "out"
    # Two forced host devices: the chunks are split over them (shard_map) in a subprocess.
    command = [sys.executable, "-m", "jaxwbc.cli", "--devices", "2", "sweep",
               str(spec_file), "--out", str(out), "--no-progress"]  # fmt: skip
    process = subprocess.Popen(command, stdout=subprocess.DEVNULL, stderr=subprocess.DEVNULL)
    deadline = time.time() + 240
    while time.time() < deadline and not (out / "chunks" / "chunk_00000.npz").exists():
        time.sleep(0.02)
    os.kill(process.pid, signal.SIGKILL)
    process.wait()
    result = subprocess.run([*command, "--resume"], capture_output=True, text=True, timeout=300,
                            check=False)  # fmt: skip
    assert result.returncode == 0, result.stderr
    # The CLI splits each chunk over one device per core: the same arithmetic per
    # setting, but XLA may fuse a 2-wide and a 4-wide batch differently (ulps).
    got = np.genfromtxt(out / "results.csv", delimiter=",", names=True)
    want = np.genfromtxt(expected.splitlines(), delimiter=",", names=True)
    assert got.dtype.names == want.dtype.names
    np.testing.assert_array_equal(got["setting"], np.arange(12))
    for name in want.dtype.names:
        np.testing.assert_allclose(got[name], want[name], rtol=1e-9, atol=1e-12, err_msg=name)


def test_writers_of_one_file_each_rename_a_whole_file_of_their_own(tmp_path):
    """Two sweep drivers on one directory both write results.csv: concurrent
    `atomic_write`s of one path all succeed, the file is always one writer's whole
    content, and no partial file is left (with one shared partial name, a writer's
    rename fails or takes another's half-written bytes)."""
    import threading

    from jaxwbc import files

    path = tmp_path / "results.csv"
    contents = [bytes([65 + i]) * 300_000 for i in range(4)]
    errors, seen = [], set()

    def write(content):
        for _ in range(25):
            try:
                files.atomic_write(path, content)
                seen.add(path.read_bytes())
            except Exception as error:  # every failure is the finding
                errors.append(error)

    writers = [threading.Thread(target=write, args=(c,)) for c in contents]
    for writer in writers:
        writer.start()
    for writer in writers:
        writer.join()
    assert errors == []
    assert seen <= set(contents) and path.read_bytes() in contents
    assert [p.name for p in tmp_path.iterdir()] == ["results.csv"]
    assert oct(path.stat().st_mode & 0o777) == oct(0o666 & ~files._UMASK)


def test_a_2d_grid_sweep_writes_a_heat_map(tmp_path):
    spec = spec_lib.SweepSpec.loads(
        'scenario = "straight"\nduration = 0.2\ndesign = "grid"\nchunk = 4\n'
        "[vary.alpha_a]\nvalues = [0.0, 10.0]\n[vary.beta]\nvalues = [0.2, 0.8]\n"
    )
    table = run_lib.run(spec, tmp_path, progress=False)
    assert len(table.read_text().strip().splitlines()) == 1 + 4
    assert (tmp_path / "plots" / "heatmap.png").stat().st_size > 0


def test_shipped_specs_load_and_the_shuttle_one_is_the_default():
    folder = Path(__file__).resolve().parents[1] / "sweeps"
    specs = {  # the tuning specs are tests/test_tune.py's
        path.stem: spec_lib.SweepSpec.load(path)
        for path in folder.glob("*.toml")
        if tables.kind_of(files.read_toml(path)) != "tune"
    }
    assert {"paper_gains", "shuttle_gains", "workspace_grid", "tune_shuttle_sweep"} <= set(specs)
    assert specs["shuttle_gains"].to_json() == spec_lib.SweepSpec.load(None).to_json()
    assert specs["workspace_grid"].settings == 32


def test_violations_become_distances_beyond_each_barrier():
    from jaxwbc import Params

    params = Params.default()
    r1, r2, d_min = 0.35, 1.1, 0.3
    breach = 0.002  # m past each barrier at the worst moment
    metrics = {
        "violation_safety": np.array([d_min**2 - (d_min - breach) ** 2, 0.0]),
        "violation_inner_cylinder": np.array([r1**2 - (r1 - breach) ** 2, 0.0]),
        "violation_outer_cylinder": np.array([(r2 + breach) ** 2 - r2**2, 0.0]),
    }
    distances = run_lib.violation_distances(metrics, params)
    for name in ("violation_safety_m", "violation_inner_cylinder_m", "violation_outer_cylinder_m"):
        np.testing.assert_allclose(distances[name], [breach, 0.0], atol=1e-12)
