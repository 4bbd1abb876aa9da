"""Real-time scheduling and locked memory for `jaxwbc run --realtime`, where permitted.

The loop's thread takes SCHED_FIFO priority `LOOP_PRIORITY`, as ros2_control's
controller manager does; the simulated robot's physics thread (`--robot sim`) takes
`ROBOT_PRIORITY`, one step below, standing in for a real robot's own controller, which
the machine's other work never delays either. On a core they share, the loop goes
first. The process's memory is locked as it is touched (`mlockall(MCL_CURRENT |
MCL_FUTURE | MCL_ONFAULT)`: no page fault waits for the disk, and memory reserved but
never used is not locked). Where the user may not (no CAP_SYS_NICE or rtprio limit, a
memlock limit), each says why in one line and the normal mode stays.

A loop pinned to a core (`--pin`) shares it with XLA's threads alone, the ones its step
waits for: the processes it started (the simulated robot, the log's writer) move to
the other cores (`keep_core`). Pinning the loop alone did not stop the scheduler from
putting the simulated robot's physics on the loop's core while the loop slept, and the
loop then woke late (wake-up p99 0.4-1.5 ms beside it, against 1 us beside a robot
that computes nothing: `benchmarks/loop_timing.py`, docs/robot.md).
"""

from __future__ import annotations

import ctypes
import ctypes.util
import os
import threading
from collections.abc import Callable

LOOP_PRIORITY = 80  # SCHED_FIFO, as ros2_control's controller manager (above the
#   kernel's interrupt threads only in name: a PREEMPT_RT kernel's are at 50)
ROBOT_PRIORITY = LOOP_PRIORITY - 1
_MCL_CURRENT, _MCL_FUTURE, _MCL_ONFAULT = 1, 2, 4  # <sys/mman.h>


def take_fifo(priority: int) -> str:
    """SCHED_FIFO `priority` for the calling thread: "on", or why not (one line)."""
    try:
        os.sched_setscheduler(threading.get_native_id(), os.SCHED_FIFO, os.sched_param(priority))
    except OSError as error:
        return (f"SCHED_FIFO {priority} refused ({error.strerror}): needs CAP_SYS_NICE or "
                "an rtprio limit (ulimit -r)")  # fmt: skip
    return "on"


def enter(state: dict, priority: int = LOOP_PRIORITY):
    """SCHED_FIFO for the calling thread and locked memory, each where permitted; `state`
    gets {"scheduler": "on" | why not, "memory": "on" | why not}. Returns the undo."""
    undo = []
    thread = threading.get_native_id()
    before = os.sched_getscheduler(thread), os.sched_getparam(thread)
    state["scheduler"] = take_fifo(priority)
    if state["scheduler"] == "on":
        undo.append(lambda: os.sched_setscheduler(thread, before[0], before[1]))
    libc = ctypes.CDLL(ctypes.util.find_library("c"), use_errno=True)
    if libc.mlockall(_MCL_CURRENT | _MCL_FUTURE | _MCL_ONFAULT) == 0:
        state["memory"] = "on"
        undo.append(libc.munlockall)
    else:
        state["memory"] = (f"mlockall refused ({os.strerror(ctypes.get_errno())}): needs "
                           "CAP_IPC_LOCK or a memlock limit (ulimit -l)")  # fmt: skip

    def leave():
        for action in reversed(undo):
            try:
                action()
            except OSError:
                pass

    return leave


def _threads(pid: int | str = "self") -> list[int]:
    try:
        return [int(tid) for tid in os.listdir(f"/proc/{pid}/task")]
    except OSError:  # it has ended
        return []


def _descendants(pid: int) -> list[int]:
    """The processes `pid` started, and theirs (from /proc: no psutil)."""
    parents: dict[int, list[int]] = {}
    for entry in os.listdir("/proc"):
        if not entry.isdigit():
            continue
        try:
            with open(f"/proc/{entry}/stat") as stat:
                # the command may hold spaces and parentheses: the ppid follows the last ")"
                parent = int(stat.read().rsplit(")", 1)[1].split()[1])
        except (OSError, IndexError, ValueError):
            continue
        parents.setdefault(parent, []).append(int(entry))
    found, queue = [], [pid]
    while queue:
        children = parents.get(queue.pop(), [])
        found += children
        queue += children
    return found


XLA_THREADS = ("tf_", "llvm-worker")
"""How XLA names its threads (its thread pools, `tf_XLAEigen`, `tf_foreach`; its compile
workers): the threads a step's call hands work to and waits for."""


def xla_threads() -> list[int]:
    """This process's XLA threads (their ids)."""
    found = []
    for tid in _threads():
        try:
            with open(f"/proc/self/task/{tid}/comm") as comm:
                if comm.read().startswith(XLA_THREADS):
                    found.append(tid)
        except OSError:  # ended meanwhile
            pass
    return found


def keep_core(core: int, cores: set[int]) -> tuple[str, Callable[[], None]]:
    """Give `core` to the loop and what its step waits for, and the rest of `cores` (those
    the run may use, taken before the loop pinned itself) to everything else: this
    process's XLA threads move onto `core`, every thread of the processes it started
    (the simulated robot, the log's writer) off it. (One line saying what moved, the
    undo for the XLA threads.)

    Measured (1 kHz, the simulated robot, `benchmarks/loop_timing.py --pin 1`): with the
    XLA threads free, the step's call now and then waited ~1.5 ms for one of them queued
    on the other core behind the robot's physics (500-900 missed periods per 10k);
    moved off the loop's core, always (1500-2200); on it, none (0-8)."""
    others = set(cores) - {core}
    if not others:
        return f"core {core} shared: this process may run on no other core", lambda: None
    before = {}
    for tid in xla_threads():
        try:
            before[tid] = os.sched_getaffinity(tid)
            os.sched_setaffinity(tid, {core})
        except OSError:  # ended meanwhile
            before.pop(tid, None)
    moved, children = 0, _descendants(os.getpid())
    for pid in children:
        for tid in _threads(pid):
            try:
                os.sched_setaffinity(tid, others)
                moved += 1
            except OSError:  # ended meanwhile, or not ours to move
                pass

    def undo():
        for tid, given in before.items():
            try:
                os.sched_setaffinity(tid, given)
            except OSError:
                pass

    line = (f"core {core} to the loop and XLA's {len(before)} threads, the "
            f"{len(children)} processes this one started ({moved} threads) on cores "
            f"{sorted(others)}")  # fmt: skip
    return line, undo
