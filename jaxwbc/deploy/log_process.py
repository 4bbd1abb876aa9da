"""The run log written by a process of its own: the loop's thread only copies numbers.

`McapLog` encodes every message as JSON and writes it in the caller's thread: ~0.3 ms of
a 2 ms period at 500 Hz, and a thread of its own would not help (encoding holds the GIL
that the loop's XLA calls hand back and take again). `LogProcess` has the same `write` /
`close` as `McapLog`, and runs one in a child process (started with `spawn`), fed
through a ring of fixed-size rows in shared memory:

- the loop's `write` flattens the message into the next free row (its numbers as
  float64, with the row's `Layout`: the message's keys, each leaf's type, shape and
  dtype, and its strings, which are part of the layout, not of the row) and publishes
  the row by advancing the ring's head; a message of a shape its topic had before is
  copied into the row by that shape's `_Template`, without flattening it again; a
  layout seen for the first time, an event (a message with free text) and a message
  too large for a row go over a pipe, in order;
- the child (at `nice` `NICENESS`, so that on a shared core the loop goes first) drains
  the rows every `POLL` s, rebuilds each message exactly (float64
  holds every float32, int and bool of a message bit for bit, so a replay compares the
  same numbers), and writes it with `McapLog`: chunking, the flush every 0.5 s of log
  time and the fsync thread are `McapLog`'s.

A caller with a message shape of its own may `register` a codec for it and then write
rows itself (`claim`, fill, `publish`): the loop writes a cycle's four messages as one
row so (`deploy.cycle_record`), a few slice copies instead of four messages to walk.

A ring that is full (the writer fell more than `capacity` rows behind) drops the new
row and counts it: the loop never waits for the log (nor for a writer that died: its
messages are counted as dropped, and `close` raises `FileError`). The row is published
after it is written (the head advanced last), which x86's store order keeps for the
reader; a weakly ordered CPU (ARM) would need a barrier there: not done. The count is
written as an event when the log closes. If the loop's process dies (`kill -9`), the
child sees its pipe close, drains the ring and finishes the file: the log then has its
summary section.
"""

from __future__ import annotations

import math
import multiprocessing
import os
import time
from multiprocessing import shared_memory
from pathlib import Path

import numpy as np

from jaxwbc.errors import FileError
from jaxwbc.mcap_log import McapLog

POLL = 0.005  # s: the writer's sleep between drains of the ring
ROW = 256  # float64 values in a ring row (a cycle's largest message has ~80)
CAPACITY = 8192  # rows: 4 s of messages at 500 Hz with four a cycle
TEMPLATES = 4  # message shapes remembered per topic (the loop writes one or two)
NICENESS = 15  # the writer's `nice`: on a shared core it yields to the loop
_HEAD, _TAIL = 0, 1  # the ring's counters (int64): rows published, rows consumed
_FREE_TEXT = {"/jaxwbc/event"}  # topics sent whole over the pipe


class Layout:
    """How a message of one shape lies in a row: its leaves in order, as (path, kind,
    shape, dtype, constant). Kinds: "f" a float, "i" an int, "b" a bool, "a" an
    array, "c" a constant (a string or None, stored in the layout)."""

    def __init__(self, leaves: tuple):
        self.leaves = leaves
        self.size = sum(math.prod(shape) for _, kind, shape, _, _ in leaves if kind != "c")

    def unpack(self, row: np.ndarray) -> dict:
        message: dict = {}
        at = 0
        for path, kind, shape, dtype, constant in self.leaves:
            if kind == "c":
                value = constant
            elif kind == "a":
                n = math.prod(shape)
                value = row[at : at + n].astype(dtype).reshape(shape)
                at += n
            else:
                value = {"f": float, "i": int, "b": bool}[kind](row[at])
                at += 1
            node = message
            for key in path[:-1]:
                node = node.setdefault(key, {})
            node[path[-1]] = value
        return message


def flatten(message: dict):
    """(the layout's key, the message's numbers as a list of arrays and scalars)."""
    leaves, values = [], []
    _walk(message, (), leaves, values)
    return tuple(leaves), values


def _walk(node: dict, path: tuple, leaves: list, values: list) -> None:
    for key, value in node.items():
        where = (*path, key)
        if isinstance(value, dict):
            _walk(value, where, leaves, values)
            continue
        kind, shape, dtype, constant, flat = _leaf(where, value)
        leaves.append((where, kind, shape, dtype, constant))
        if kind != "c":
            values.append(flat)


def _leaf(where: tuple, value):
    """(kind, shape, dtype, constant, its numbers) of one leaf of a message."""
    if isinstance(value, bool | np.bool_):
        return "b", (), None, None, float(value)
    if isinstance(value, int | np.integer):
        if abs(value) > 2**53:  # float64 holds it exactly below this
            raise ValueError(f"{'.'.join(where)}: {value} too large for the log's ring")
        return "i", (), None, None, float(value)
    if isinstance(value, float | np.floating):
        return "f", (), None, None, float(value)
    if isinstance(value, np.ndarray):
        return "a", value.shape, value.dtype.str, None, value.reshape(-1)
    if value is None or isinstance(value, str):
        return "c", (), None, value, None
    array = np.asarray(value)  # lists and tuples of numbers
    return "a", array.shape, array.dtype.str, None, array.reshape(-1)


class _Template:
    """A layout's message shape, to fill a row from a message without `flatten`: the
    loop writes the same few shapes every cycle, and walking a message to find its
    layout cost ~130 us of the loop's thread a cycle (four messages, ~70 leaves).
    `fill` checks, per dict, that the keys are the layout's in its order, and per leaf
    that its type (and an array's shape and dtype, a constant's value) is the one the
    layout was made from; it writes exactly the numbers `flatten` gives, and returns
    False, having published nothing, for a message of any other shape."""

    def __init__(self, layout: int, message: dict):
        self.layout = layout
        self.tree = self._build(message)

    @classmethod
    def _build(cls, node: dict) -> tuple:
        entries = []
        for key, value in node.items():
            if isinstance(value, dict):
                entries.append((key, dict, cls._build(value)))
            else:
                kind, shape, dtype, constant, flat = _leaf((key,), value)
                size = 0 if kind == "c" else (1 if kind != "a" else flat.size)
                dtype = None if dtype is None else np.dtype(dtype)  # compared by identity first
                entries.append((key, type(value), (kind, shape, dtype, constant, size)))
        return tuple(node), tuple(entries)

    def fill(self, message: dict, row: np.ndarray) -> bool:
        return self._fill(self.tree, message, row, 0) >= 0

    @classmethod
    def _fill(cls, tree: tuple, node: dict, row: np.ndarray, at: int) -> int:
        """The next free index of `row` after `node`'s numbers; -1 if `node` has
        another shape."""
        keys, entries = tree
        if tuple(node) != keys:
            return -1
        for key, kind_type, entry in entries:
            value = node[key]
            if type(value) is not kind_type:
                return -1
            if kind_type is dict:
                at = cls._fill(entry, value, row, at)
                if at < 0:
                    return -1
                continue
            kind, shape, dtype, constant, size = entry
            if kind == "a":
                if kind_type is not np.ndarray:  # a list or a tuple of numbers
                    value = np.asarray(value)
                if value.shape != shape or value.dtype != dtype:
                    return -1
                if len(shape) == 1:
                    row[at : at + size] = value
                elif shape:
                    row[at : at + size] = value.reshape(-1)
                else:  # a 0-d array (the step's scalar outputs): one number
                    row[at] = value
            elif kind == "c":
                if value != constant:
                    return -1
                continue
            elif kind == "i":
                if abs(value) > 2**53:
                    return -1
                row[at] = value
            else:
                row[at] = value
            at += size
        return at


class LogProcess:
    """`McapLog(path, metadata)` in a child process (module docstring). With `exclusive`
    (the default) the path must not exist. Use as a context manager, or `close()`."""

    def __init__(self, path: str | Path, metadata: dict, *, exclusive: bool = True,
                 capacity: int = CAPACITY, start_timeout: float = 60.0):  # fmt: skip
        self.path = Path(path)
        self.capacity = capacity
        self.dropped = 0
        self._closed = False
        counters, header, rows = 16, 2 * 8 * capacity, ROW * 8 * capacity
        self._memory = shared_memory.SharedMemory(create=True, size=counters + header + rows)
        buffer = self._memory.buf
        self._counters = np.ndarray((2,), np.int64, buffer)
        self._header = np.ndarray((capacity, 2), np.int64, buffer, offset=counters)
        self._rows = np.ndarray((capacity, ROW), np.float64, buffer, offset=counters + header)
        self._counters[:] = 0
        self._layouts: dict[tuple, int] = {}
        self._templates: dict[str, list[_Template]] = {}  # per topic, the latest first
        self._sizes: list[int] = []  # values of each layout's row
        context = multiprocessing.get_context("spawn")
        self._pipe, child_end = context.Pipe()
        self._process = context.Process(
            target=_serve, name="jaxwbc-log",
            args=(str(self.path), metadata, exclusive, self._memory.name, capacity, child_end),
            daemon=False,  # finishes the file even when this process ends first
        )  # fmt: skip
        self._process.start()
        child_end.close()
        # the file is opened (or refused) before the run starts
        if not self._pipe.poll(start_timeout):
            self._abandon()
            raise FileError(self.path, "the log's writer process did not start")
        status = self._pipe.recv()
        if status != "ready":
            self._abandon()
            raise FileError(self.path, status)

    def write(self, topic: str, log_time_ns: int, message: dict) -> None:
        if topic in _FREE_TEXT:
            self._send(("message", topic, log_time_ns, message))
            return
        head = int(self._counters[_HEAD])
        full = head - int(self._counters[_TAIL]) >= self.capacity
        slot = head % self.capacity
        row = self._rows[slot]
        templates = self._templates.setdefault(topic, [])
        for template in () if full else templates:  # this topic's shapes, the latest first
            if template.fill(message, row):
                self._publish(head, slot, template.layout, log_time_ns)
                return
        leaves, values = flatten(message)
        key = (topic, leaves)
        layout = self._layouts.get(key)
        if layout is None:
            layout = self._layouts[key] = len(self._sizes)
            self._sizes.append(Layout(leaves).size)
            self._send(("layout", layout, topic, leaves))
        if self._sizes[layout] > ROW:  # too large for a row: sent whole
            self._send(("message", topic, log_time_ns, message))
            return
        if full:
            self.dropped += 1
            return
        templates.insert(0, _Template(layout, message))
        del templates[TEMPLATES:]
        at = 0
        for value in values:
            if isinstance(value, float):
                row[at] = value
                at += 1
            else:
                row[at : at + len(value)] = value
                at += len(value)
        self._publish(head, slot, layout, log_time_ns)

    def register(self, codec) -> int | None:
        """A kind of row of one's own: `codec.messages(row, log_time_ns)` (run in the
        writer, which gets a pickled copy) gives the (topic, log time ns, message) it
        stands for. The kind to `publish` rows as, or None where `codec.size` is more than
        a row holds."""
        if codec.size > ROW:
            return None
        kind = len(self._sizes)
        self._sizes.append(codec.size)
        self._send(("codec", kind, codec))
        return kind

    def claim(self) -> np.ndarray | None:
        """The next free row, to fill and `publish`; None (and the row counted as
        dropped) where the ring is full."""
        head = int(self._counters[_HEAD])
        if head - int(self._counters[_TAIL]) >= self.capacity:
            self.dropped += 1
            return None
        return self._rows[head % self.capacity]

    def publish(self, kind: int, log_time_ns: int) -> None:
        """Publish the row `claim` gave, filled, as a row of `kind`."""
        head = int(self._counters[_HEAD])
        self._publish(head, head % self.capacity, kind, log_time_ns)

    def _publish(self, head: int, slot: int, layout: int, log_time_ns: int) -> None:
        self._header[slot] = (layout, log_time_ns)
        self._counters[_HEAD] = head + 1  # published: the row is complete

    def _send(self, item) -> None:
        """Over the pipe, unless the writer is gone: a dead writer's pipe fills, and a
        full pipe would block the loop (it is counted as dropped instead; `close` says
        the writer failed)."""
        if self._process.is_alive():
            self._pipe.send(item)
        else:
            self.dropped += 1

    def close(self) -> None:
        """Drain, finish the file (`McapLog.close`), wait for the writer."""
        if self._closed:
            return
        self._closed = True
        try:
            self._send(("close", int(self._counters[_HEAD]), self.dropped))
            self._process.join()
        finally:
            self._release()
        if self._process.exitcode != 0:
            raise FileError(self.path, f"the log's writer failed (exit {self._process.exitcode})")

    def _abandon(self) -> None:
        self._closed = True
        self._process.join(5.0)
        if self._process.is_alive():
            self._process.kill()
        self._release()

    def _release(self) -> None:
        self._pipe.close()
        del self._counters, self._header, self._rows
        self._memory.close()
        self._memory.unlink()

    def __enter__(self) -> LogProcess:
        return self

    def __exit__(self, *exc) -> None:
        self.close()


def _serve(path, metadata, exclusive, memory_name, capacity, pipe) -> None:
    """The child: open the log, then drain ring and pipe until told to close or the
    loop's process is gone."""

    # the log may fall seconds behind (the ring's capacity), the loop not one period:
    # where they share a core, the scheduler gives it to the loop
    os.nice(NICENESS)
    try:
        log = McapLog(path, metadata, exclusive=exclusive)
    except Exception as error:  # the parent raises it, in one line
        pipe.send(error.problem if isinstance(error, FileError)
                  else f"cannot write the log: {error}")  # fmt: skip
        return
    memory = shared_memory.SharedMemory(name=memory_name)
    counters = np.ndarray((2,), np.int64, memory.buf)
    header = np.ndarray((capacity, 2), np.int64, memory.buf, offset=16)
    rows = np.ndarray((capacity, ROW), np.float64, memory.buf, offset=16 + 16 * capacity)
    layouts: dict = {}  # kind: its codec (a `_Topic`, or one `register`ed)
    pipe.send("ready")
    end, dropped, stamp, orphaned = None, 0, time.time_ns(), False
    try:
        while True:
            while end is None and pipe.poll():
                try:
                    item = pipe.recv()
                except EOFError:  # the loop's process is gone: finish what it left
                    end, orphaned = int(counters[_HEAD]), True
                    break
                end, dropped = _take(item, layouts, log, end, dropped)
            tail, head = int(counters[_TAIL]), int(counters[_HEAD])
            for index in range(tail, head if end is None else end):
                slot = index % capacity
                layout, stamp = int(header[slot, 0]), int(header[slot, 1])
                while layout not in layouts:  # its layout is on the pipe, sent first
                    end, dropped = _take(pipe.recv(), layouts, log, end, dropped)
                for topic, time_ns, message in layouts[layout].messages(rows[slot], stamp):
                    log.write(topic, time_ns, message)
                counters[_TAIL] = index + 1
            if end is not None and int(counters[_TAIL]) >= end:
                break
            time.sleep(POLL)
        if dropped:
            log.write("/jaxwbc/event", stamp, {
                "kind": "error", "rule": "", "time": float("nan"),
                "detail": f"the log fell behind: {dropped} messages dropped",
            })  # fmt: skip
    finally:
        del counters, header, rows
        memory.close()
        if orphaned:  # its owner cannot unlink it any more
            memory.unlink()
        log.close()


def _take(item, layouts, log, end, dropped):
    kind = item[0]
    if kind == "layout":
        _, layout, topic, leaves = item
        layouts[layout] = _Topic(topic, Layout(leaves))
    elif kind == "codec":
        layouts[item[1]] = item[2]
    elif kind == "message":
        _, topic, stamp, message = item
        log.write(topic, stamp, message)
    elif kind == "close":
        end, dropped = item[1], item[2]
    return end, dropped


class _Topic:
    """The codec of a `write`'s layout: one message of its topic a row."""

    def __init__(self, topic: str, layout: Layout):
        self.topic, self.layout = topic, layout

    def messages(self, row: np.ndarray, stamp: int) -> list:
        return [(self.topic, stamp, self.layout.unpack(row))]
