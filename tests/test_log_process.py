"""The run log's writer process against `McapLog` written in-thread: the same messages
read back the same, a full ring drops (and says so) rather than waits, and a killed
loop still leaves a finished file."""

from __future__ import annotations

import subprocess
import sys
import textwrap
import time

import numpy as np
import pytest

from jaxwbc import mcap_log
from jaxwbc.deploy import log_process


def _messages(n: int):
    """(topic, log time, message) as the loop writes them: nested ages, float32 and bool
    arrays, a NaN, ints, strings, None, a message larger than a ring row, events."""
    rng = np.random.default_rng(0)
    for k in range(n):
        t = 1_700_000_000_000_000_000 + 2_000_000 * k
        yield "/jaxwbc/observation", t, {
            "step": k, "time": 0.002 * k, "dt": 0.002, "reset": k == 0,
            "wrench": rng.normal(size=6), "q_arm": rng.normal(size=6).astype(np.float32),
            "obstacle_mask": np.array([True, False]),
            "ages": {"wrench": float(rng.uniform()), "command": float("nan") if k < 2 else 1e-3},
        }  # fmt: skip
        info = {"step": k, "mode": "running" if k % 7 else "latched", "ran": bool(k % 3),
                "fault": np.int32(k % 2), "tank_energy": np.float64(rng.normal())}  # fmt: skip
        if k % 3:
            info["controller_command"] = {"wheel_speeds": rng.normal(size=2), "q": None}
        yield "/jaxwbc/info", t, info
        if k % 50 == 0:
            yield "/jaxwbc/event", t, {"kind": "trip", "rule": "deadline", "detail": f"at {k}",
                                       "time": 0.002 * k}  # fmt: skip
            yield "/jaxwbc/timing", t, {"step": k, "large": rng.normal(size=3 * log_process.ROW)}


def _same(a, b) -> bool:
    if isinstance(a, dict):
        return isinstance(b, dict) and a.keys() == b.keys() and all(_same(a[k], b[k]) for k in a)
    if isinstance(a, list):
        return isinstance(b, list) and len(a) == len(b) and all(map(_same, a, b))
    if isinstance(a, float) and isinstance(b, float) and np.isnan(a) and np.isnan(b):
        return True
    return type(a) is type(b) and a == b


def test_the_writer_process_logs_exactly_what_mcap_log_writes_in_thread(tmp_path):
    metadata = {"rate": 500.0, "controller": {"kind": "artifact"}}
    with mcap_log.McapLog(tmp_path / "thread.mcap", metadata) as log:
        for message in _messages(300):
            log.write(*message)
    with log_process.LogProcess(tmp_path / "process.mcap", metadata) as log:
        for message in _messages(300):
            log.write(*message)
    assert log.dropped == 0
    expected_meta, expected = mcap_log.read(tmp_path / "thread.mcap")
    got_meta, got = mcap_log.read(tmp_path / "process.mcap")
    assert got_meta == expected_meta
    assert got.keys() == expected.keys()
    assert all(expected[topic] for topic in ("/jaxwbc/observation", "/jaxwbc/info",
                                             "/jaxwbc/event", "/jaxwbc/timing"))  # fmt: skip
    for topic in expected:
        assert len(got[topic]) == len(expected[topic]), topic
        # the writer's order within a topic is the loop's
        for (t_got, m_got), (t_exp, m_exp) in zip(got[topic], expected[topic], strict=True):
            assert t_got == t_exp and _same(m_got, m_exp), (topic, m_got, m_exp)


def test_an_existing_log_is_refused_before_the_run_in_one_line(tmp_path):
    path = tmp_path / "run.mcap"
    path.write_bytes(b"")
    with pytest.raises(mcap_log.FileError, match=r"run\.mcap") as raised:
        log_process.LogProcess(path, {})
    assert "\n" not in str(raised.value)


def test_a_full_ring_drops_rows_and_says_how_many(tmp_path):
    """The loop never waits: with a ring of 4 rows and 20000 rows written at once the
    writer (asleep between drains) falls behind; what it wrote plus what was dropped is
    everything, and the log says how many were dropped."""
    path = tmp_path / "run.mcap"
    with log_process.LogProcess(path, {}, capacity=4) as log:
        for k in range(20_000):
            log.write("/jaxwbc/command", k, {"step": k, "wheel_speeds": np.zeros(2)})
    assert log.dropped > 0
    topics = mcap_log.read(path)[1]
    steps = [m["step"] for _, m in topics["/jaxwbc/command"]]
    assert len(steps) + log.dropped == 20_000 and steps == sorted(steps)
    (event,) = [m for _, m in topics["/jaxwbc/event"]]
    assert f"{log.dropped} messages dropped" in event["detail"]


def test_a_killed_loop_process_still_leaves_a_finished_log(tmp_path):
    """kill -9 of the process that owns the log: its writer drains the ring and finishes
    the file (footer and summary), every message written before the kill in it."""
    path = tmp_path / "killed.mcap"
    script = textwrap.dedent(f"""
        import time
        import numpy as np
        from jaxwbc.deploy.log_process import LogProcess
        log = LogProcess({str(path)!r}, {{"rate": 500.0}})
        for k in range(3000):
            log.write("/jaxwbc/command", k, {{"step": k, "wheel_speeds": np.full(2, k / 7)}})
        print("written", flush=True)
        time.sleep(600)
    """)
    process = subprocess.Popen([sys.executable, "-c", script], stdout=subprocess.PIPE, text=True)
    try:
        assert process.stdout.readline().strip() == "written"
    finally:
        process.kill()
        process.wait(timeout=10)
    from mcap.reader import make_reader

    deadline = time.monotonic() + 60
    while True:  # the writer finishes on its own, after the kill
        with open(path, "rb") as stream:
            try:
                summary = make_reader(stream).get_summary()
            except Exception:  # not finished yet
                summary = None
        if summary is not None or time.monotonic() > deadline:
            break
        time.sleep(0.2)
    assert summary is not None, "the writer did not finish the file"
    commands = mcap_log.read(path)[1]["/jaxwbc/command"]
    assert [m["step"] for _, m in commands] == list(range(3000))
    assert commands[-1][1]["wheel_speeds"] == [2999 / 7] * 2


def test_a_dead_writer_never_blocks_the_loop_and_close_says_it_failed(tmp_path):
    """The writer killed mid-run: events (which go over the pipe, whose buffer a dead
    reader never empties) and rows are counted as dropped, never waited for."""
    log = log_process.LogProcess(tmp_path / "run.mcap", {})
    log._process.kill()
    log._process.join()
    began = time.perf_counter()
    for k in range(20_000):  # ~1 MB of events: far past a pipe's buffer
        log.write("/jaxwbc/event", k, {"kind": "fault", "rule": "", "detail": "x" * 40})
        log.write("/jaxwbc/command", k, {"step": k, "wheel_speeds": np.zeros(2)})
    assert time.perf_counter() - began < 30
    assert log.dropped >= 20_000
    with pytest.raises(mcap_log.FileError, match="writer failed"):
        log.close()


def test_a_known_shape_fills_the_row_flatten_would_and_any_other_shape_is_refused():
    """`_Template.fill` (the loop's fast path) against `flatten` (the reference): the same
    numbers for every message of the shape it was made from; for a message with another
    key, key order, type, dtype, shape or constant it writes nothing usable and says so."""
    messages = [m for topic, _, m in _messages(60) if topic != "/jaxwbc/event"]
    filled = 0
    for message in messages:
        leaves, values = log_process.flatten(message)
        reference = np.concatenate([np.atleast_1d(np.asarray(v, np.float64)) for v in values])
        if reference.size > log_process.ROW:
            continue
        template = log_process._Template(0, message)
        for other in messages:  # a template fills exactly the messages of its own layout
            row = np.full(log_process.ROW, np.nan)
            same = log_process.flatten(other)[0] == leaves
            if template.fill(other, row):
                assert same  # only a message of the template's own layout is filled
                expected = np.concatenate([np.atleast_1d(np.asarray(v, np.float64))
                                           for v in log_process.flatten(other)[1]])  # fmt: skip
                np.testing.assert_array_equal(row[: expected.size], expected)
                filled += 1
            elif same:  # the same layout refused: a leaf of another Python type
                pairs = zip(_leaves(other), _leaves(message), strict=True)
                assert any(type(a) is not type(b) for a, b in pairs)
    assert filled > len(messages)  # templates were shared between messages
    base = {"step": 3, "mode": "running", "wrench": np.arange(6.0), "ages": {"wrench": 0.1}}
    template = log_process._Template(0, base)
    assert template.fill(dict(base), np.zeros(log_process.ROW))
    for other in (
        base | {"extra": 1.0},
        {k: base[k] for k in ("mode", "step", "wrench", "ages")},  # another key order
        base | {"step": 3.0},
        base | {"wrench": np.arange(6.0, dtype=np.float32)},
        base | {"wrench": np.arange(7.0)},
        base | {"mode": "latched"},
        base | {"ages": {"wrench": 0.1, "joints": 0.2}},
        base | {"step": 2**60},
    ):
        assert not template.fill(other, np.zeros(log_process.ROW)), other


def _leaves(message: dict) -> list:
    return [v for value in message.values()
            for v in (_leaves(value) if isinstance(value, dict) else [value])]  # fmt: skip
