"""A cycle written as one ring row reads back as the four messages built from its record:
every kind of cycle the loop has (the controller ran, a read failed and the command was
held, stopped, a reset), through the log's writer process, against `cycle_messages`
written in-thread by `McapLog`; and a cycle of another shape is refused by the row and
logged message by message."""

from __future__ import annotations

import dataclasses

import numpy as np
from test_log_process import _same

from jaxwbc import mcap_log
from jaxwbc.deploy import cycle_record, log_process
from jaxwbc.deploy.backend import StepInfo
from jaxwbc.deploy.interface import Reading, RobotCommand
from jaxwbc.export.packing import slots

CLOCK = cycle_record.Clock(t0=1234.5, wall0=1_700_000_000_000_000_000, period=0.002)
# an artifact's info layout: floats, int32 flags, a 0-d field, the guard's speeds
INFO_FIELDS = slots({"fields": [
    {"name": "fault", "offset": 0, "shape": [], "kind": "int", "dtype": "int32"},
    {"name": "mass", "offset": 1, "shape": [6], "kind": "float", "dtype": "float64"},
    {"name": "intention", "offset": 7, "shape": [6], "kind": "int", "dtype": "int32"},
    {"name": "point_speeds", "offset": 13, "shape": [2], "kind": "float", "dtype": "float64"},
]})  # fmt: skip


def _reading(rng, k: int = 3) -> Reading:
    now = CLOCK.t0 + rng.uniform(0, 10)
    return Reading(
        wrench=rng.normal(size=6), base_pose=rng.normal(size=3), q_arm=rng.normal(size=6),
        stamps={"wrench": now - 1e-3, "joints": now - 2e-3, "base": now - 5e-3},
        command_stamp=float("nan") if rng.uniform() < 0.2 else now - 3e-3,
        obstacles=rng.normal(size=(k, 3)), obstacle_velocities=rng.normal(size=(k, 3)),
        obstacle_mask=rng.uniform(size=k) < 0.5,
    )  # fmt: skip


def _command(rng) -> RobotCommand:
    return RobotCommand(rng.normal(size=2), rng.normal(size=6))


def _records(n: int):
    rng = np.random.default_rng(0)
    where = {f[0]: f for f in INFO_FIELDS}
    for k in range(n):
        kind = k % 4  # ran, read failed (held), stopped, ran with a reset
        due = CLOCK.t0 + k * CLOCK.period
        info_vector = np.concatenate([[k % 2], rng.normal(size=6), rng.integers(-1, 2, 6),
                                      rng.uniform(size=2)])  # fmt: skip
        yield cycle_record.CycleRecord(
            step=k, due=due, reading=None if kind == 1 else _reading(rng),
            command=_command(rng), controller_command=None if kind == 2 else _command(rng),
            info=StepInfo(info_vector, INFO_FIELDS, where) if kind in (0, 3) else None,
            ran=kind in (0, 3), reset=kind == 3, limited=bool(k % 5 == 0),
            mode=cycle_record.MODES[k % 3], wake=due + 1e-5 * k, read=due + 2e-5 * k,
            controlled=due + 3e-4, sent=due + 4e-4, missed=k % 7 == 0,
        )  # fmt: skip


def test_a_cycles_row_reads_back_as_the_messages_of_its_record(tmp_path):
    records = list(_records(200))
    odd = dataclasses.replace(records[4], step=200, reading=_reading(np.random.default_rng(1), 5))
    records.append(odd)  # another obstacle count: not this format's row
    with mcap_log.McapLog(tmp_path / "direct.mcap", {}) as log:
        for record in records:
            for message in cycle_record.cycle_messages(record, CLOCK):
                log.write(*message)
    format_ = cycle_record.CycleFormat(records[0].reading, INFO_FIELDS, 15, CLOCK)
    filled = []
    with log_process.LogProcess(tmp_path / "rows.mcap", {}) as log:
        kind = log.register(format_)
        assert kind is not None
        for record in records:
            row = log.claim()
            filled.append(format_.fill(row, record))
            if filled[-1]:
                log.publish(kind, 0)
            else:
                for message in cycle_record.cycle_messages(record, CLOCK):
                    log.write(*message)
    assert log.dropped == 0
    assert filled == [True] * 200 + [False]
    expected, got = (mcap_log.read(tmp_path / name)[1] for name in ("direct.mcap", "rows.mcap"))
    expected, got = ({t: m for t, m in log.items() if m} for log in (expected, got))
    assert got.keys() == expected.keys() == {"/jaxwbc/observation", "/jaxwbc/command",
                                             "/jaxwbc/info", "/jaxwbc/timing"}  # fmt: skip
    for topic in expected:
        assert len(got[topic]) == len(expected[topic]), topic
        for (t_got, m_got), (t_exp, m_exp) in zip(got[topic], expected[topic], strict=True):
            assert t_got == t_exp and _same(m_got, m_exp), (topic, m_got, m_exp)
    # what a held command and a stopped cycle say (not just that both paths agree)
    info = dict(expected["/jaxwbc/info"])
    assert "fault" not in info[CLOCK.time_ns(records[1].due)]
    assert "controller_command" not in info[CLOCK.time_ns(records[2].due)]
    assert info[CLOCK.time_ns(records[3].due)]["intention"] == list(records[3].info["intention"])


def test_a_row_refuses_an_info_of_another_layout():
    record = next(_records(1))
    format_ = cycle_record.CycleFormat(record.reading, INFO_FIELDS, 15, CLOCK)
    row = np.zeros(format_.size)
    assert format_.fill(row, record)
    other = StepInfo.of({"fault": np.int32(0), "mass": np.ones(6)})
    assert not format_.fill(row, dataclasses.replace(record, info=other))
