"""Every control step streamed to an MCAP file, JSON-encoded, and read back.

Topics (message encoding `json`, each with a JSON Schema, so Foxglove shows the fields):

    /jaxwbc/observation  step, time, dt, reset, the `Observation` fields, sensor ages
    /jaxwbc/command      step, wheel_speeds, joint_speeds: what was sent to the drives
    /jaxwbc/info         step, mode, ran, reset, the controller's own command and `Info`
    /jaxwbc/timing       step, lateness, read, control, send, work (s), missed
    /jaxwbc/event        kind (start, trip, reset, reset-refused, fault, stop, error, end),
                         rule, detail, time

`log_time` (and `publish_time`) is the step's time stamp in ns since the Unix epoch:
the wall clock at the run's start plus the loop's monotonic time. The run's
description (controller, parameters, rate, profile, watchdog thresholds, versions) is
an MCAP metadata record named `jaxwbc`, each value a JSON string.

Non-finite numbers (a NaN reading, an age before the first acknowledgement) are written
as JSON `null` and read back as NaN.

Crash safety: messages go into chunks, and the chunk is closed and the file flushed to
the operating system at least every `flush_period` (0.5 s) of log time, so a killed
process (`kill -9`) leaves every chunk but the open one: at most `flush_period` lost
(a power cut may lose what the OS had not written; an fsync every `fsync_period`, 5 s,
in a thread of its own, bounds that too).
Such a file has no summary section; `read` (the `mcap` package's stream reader) reads it
to its last whole chunk. Chunks are uncompressed: no codec to install.
"""

from __future__ import annotations

import json
import math
import struct
import threading
from pathlib import Path

import numpy as np

from jaxwbc import files
from jaxwbc.errors import FileError

TOPICS = (
    "/jaxwbc/observation", "/jaxwbc/command", "/jaxwbc/info", "/jaxwbc/timing", "/jaxwbc/event",
)  # fmt: skip
METADATA_NAME = "jaxwbc"
_SCHEMAS = {
    "/jaxwbc/observation": ["step", "time", "dt", "reset", "wrench", "base_pose", "q_arm",
                            "obstacles", "obstacle_velocities", "obstacle_mask", "ages"],
    "/jaxwbc/command": ["step", "wheel_speeds", "joint_speeds"],
    "/jaxwbc/info": ["step", "mode", "ran", "reset", "speed_limited", "controller_command"],
    "/jaxwbc/timing": ["step", "lateness", "read", "control", "send", "work", "missed"],
    "/jaxwbc/event": ["kind", "rule", "detail"],
}  # fmt: skip


def _json_ready(value):
    """`value` with arrays as lists and every non-finite float as None (JSON has no NaN;
    Foxglove's parser refuses the `NaN` token). Readers turn None back into NaN."""
    if isinstance(value, dict):
        return {k: _json_ready(v) for k, v in value.items()}
    if isinstance(value, np.ndarray | np.generic):
        if value.dtype.kind == "f" and not np.isfinite(value).all():
            return np.where(np.isfinite(value), value, None).tolist()
        return value.tolist()
    if isinstance(value, float) and not math.isfinite(value):
        return None
    if isinstance(value, list | tuple):
        return [_json_ready(v) for v in value]
    return value


def _as_list(value):
    """The JSON encoder's fallback for numpy values (arrays and scalars)."""
    if isinstance(value, np.ndarray | np.generic):
        return value.tolist()
    raise TypeError(f"not JSON serialisable: {type(value).__name__}")


def encode(message: dict) -> bytes:
    """JSON of a message; floats keep every bit (Python's repr), so replays are exact.

    The usual message, all finite, goes straight through the C encoder with numpy
    values converted as it meets them; one with a NaN or an infinity (which JSON cannot
    hold, so the encoder refuses it) is rebuilt with `_json_ready` first. Measured: the
    cycle's four messages took 0.66 ms through `_json_ready`.
    """
    try:
        return json.dumps(message, default=_as_list, allow_nan=False).encode()
    except ValueError:
        return json.dumps(_json_ready(message), allow_nan=False).encode()


class McapLog:
    """An MCAP writer for one run (see the module docstring). Use as a context manager.

    Messages are encoded and written in the caller's thread (a chunk's close ~1 ms every
    0.5 s); only the fsync, which may take far longer on a busy disk and releases the
    GIL, runs in a thread of its own. `jaxwbc run` writes through
    `jaxwbc.deploy.log_process.LogProcess`, which runs this writer in a process of its
    own (encoding in a thread of the loop's process was measured to cost the loop ten
    times more: every GIL hand-back of the loop's XLA calls waited for it). With
    `exclusive` (the default) the path must not exist: a run's log is never overwritten.
    """

    def __init__(self, path: str | Path, metadata: dict, *, flush_period: float = 0.5,
                 fsync_period: float = 5.0, exclusive: bool = True):  # fmt: skip
        from mcap.writer import CompressionType, Writer

        self.path = Path(path)
        self._file = files.open_stream(self.path, "log", exclusive=exclusive)
        self._writer = Writer(self._file, compression=CompressionType.NONE)
        self._writer.start(profile="", library="jaxwbc")
        self._channels = {}
        for topic in TOPICS:
            schema = {"type": "object", "title": topic,
                      "properties": {name: {} for name in _SCHEMAS[topic]}}  # fmt: skip
            schema_id = self._writer.register_schema(
                name=topic.rsplit("/", 1)[-1], encoding="jsonschema",
                data=json.dumps(schema).encode(),
            )  # fmt: skip
            self._channels[topic] = self._writer.register_channel(
                topic=topic, message_encoding="json", schema_id=schema_id
            )
        self._writer.add_metadata(
            METADATA_NAME,
            {k: json.dumps(_json_ready(v), allow_nan=False) for k, v in metadata.items()},
        )
        self._sequence = 0
        self.flush_period = flush_period
        self._last_flush = None
        self._writer.flush()
        self._fsync_due = threading.Event()
        self._closing = False
        self._syncer = threading.Thread(
            target=self._sync_every, args=(fsync_period,), name="jaxwbc-log-fsync", daemon=True
        )
        self._syncer.start()

    def write(self, topic: str, log_time_ns: int, message: dict) -> None:
        self._sequence += 1
        self._writer.add_message(
            channel_id=self._channels[topic], log_time=log_time_ns, data=encode(message),
            publish_time=log_time_ns, sequence=self._sequence,
        )  # fmt: skip
        if self._last_flush is None:
            self._last_flush = log_time_ns
        if log_time_ns - self._last_flush >= self.flush_period * 1e9:
            self._writer.flush()  # the chunk closed and handed to the OS
            self._last_flush = log_time_ns

    def _sync_every(self, period: float) -> None:
        while not self._closing:
            self._fsync_due.wait(period)
            if not self._closing:
                try:
                    files.sync(self._file, flush=False)
                except OSError:
                    pass  # the next one, or close(), tries again

    def close(self) -> None:
        """Finish the file (summary, footer), fsync, close."""
        self._closing = True
        self._fsync_due.set()
        self._syncer.join()
        try:
            self._writer.finish()
            files.sync(self._file)
        finally:
            self._file.close()

    def __enter__(self) -> McapLog:
        return self

    def __exit__(self, *exc) -> None:
        self.close()


def read(path: str | Path) -> tuple[dict, dict[str, list[tuple[int, dict]]]]:
    """(metadata, {topic: [(log_time ns, message)]}) of a log, finished or cut short."""
    from mcap.exceptions import McapError
    from mcap.records import Channel, Message, Metadata
    from mcap.stream_reader import StreamReader

    metadata: dict | None = None
    topics: dict[str, list] = {topic: [] for topic in TOPICS}
    channels: dict[int, str] = {}
    try:
        stream = open(path, "rb")
    except OSError as error:
        raise FileError(path, f"cannot read the log: {error.strerror}") from None
    with stream:
        try:
            for record in StreamReader(stream, skip_magic=False).records:
                if isinstance(record, Channel):
                    channels[record.id] = record.topic
                elif isinstance(record, Message) and record.channel_id in channels:
                    topic = channels[record.channel_id]
                    message = files.parse_json(record.data, f"{path} {topic}")
                    topics.setdefault(topic, []).append((record.log_time, message))
                elif isinstance(record, Metadata) and record.name == METADATA_NAME:
                    metadata = {
                        k: files.parse_json(v, f"{path} metadata")
                        for k, v in record.metadata.items()
                    }
        except (McapError, EOFError, ValueError, struct.error):
            pass  # a file cut short (a killed run): everything up to its last whole record
    if metadata is None:
        raise FileError(path, "not a jaxwbc run log (no 'jaxwbc' metadata record)")
    return metadata, topics


def write_simulation(path: str | Path, arrays: dict, metadata: dict, dt: float) -> Path:
    """A `jaxwbc simulate` rollout's log samples as a run log (same topics and fields).

    `arrays` are one controller's `jaxwbc.sim.loop.Log` fields by name, each with a
    leading time axis; log_time is the simulated time. /jaxwbc/info has `mode`
    "simulated" and the logged `Info` fields; there is no /jaxwbc/timing.
    """
    obstacles = np.asarray(arrays["obstacles"])
    mask = np.asarray(arrays["obstacle_mask"])
    with McapLog(path, metadata, exclusive=False) as log:  # simulate's outputs are remade
        times = np.asarray(arrays["time"])
        for k, t in enumerate(times):
            stamp = round(float(t) * 1e9)
            qdot = np.asarray(arrays["qdot"][k])
            log.write("/jaxwbc/observation", stamp, {
                "step": k, "time": float(t), "dt": dt, "reset": k == 0,
                "wrench": arrays["wrench"][k], "base_pose": arrays["base_pose"][k],
                "q_arm": arrays["q_arm"][k], "obstacles": obstacles,
                "obstacle_velocities": np.zeros_like(obstacles), "obstacle_mask": mask,
            })  # fmt: skip
            log.write("/jaxwbc/command", stamp,
                      {"step": k, "wheel_speeds": qdot[:2], "joint_speeds": qdot[2:]})  # fmt: skip
            log.write("/jaxwbc/info", stamp, {
                "step": k, "mode": "simulated", "ran": True, "reset": k == 0,
                **{name: arrays[name][k] for name in (
                    "tank_energy", "mass", "damping", "distance", "fault", "hand_force",
                    "p_end", "p_ref",
                )},
            })  # fmt: skip
    return Path(path)
