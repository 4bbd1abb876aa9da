"""Claims on sweep chunks: every chunk is computed once, by one owner, whoever runs.

Before a driver computes (or submits) chunk c it claims it: it creates
`chunks/chunk_NNNNN.claim` with `O_CREAT | O_EXCL`, which exactly one process can do,
and writes its owner id in it. While the chunk is in flight the owner's heartbeat
thread touches the claim's mtime every `HEARTBEAT_S`; the claim is released (deleted)
once the chunk's result file is on disk. A claim whose heartbeat is older than
`stale_after`, or whose owner was a process of this host that no longer exists, belongs
to a dead owner (a killed driver, a lost machine): another driver takes it over by
renaming it aside (only one rename of a path can succeed) and claiming afresh. So two
drivers on one directory, or a restarted one, never compute a chunk twice while both
live, and a dead owner's chunks are not lost.

This needs a filesystem with atomic exclusive create and rename (any local one, NFSv4);
with Ray the drivers share the directory and the workers need none.
"""

from __future__ import annotations

import json
import os
import socket
import threading
import time
import uuid
from pathlib import Path

from jaxwbc import files
from jaxwbc.errors import UserError

HEARTBEAT_S = 2.0
STALE_AFTER_S = 30.0


def _dead_local_owner(owner: str | None) -> bool:
    """True when `owner` was a process of this host that has exited (a restarted driver
    need not wait `stale_after` for its own killed predecessor)."""
    try:
        host, pid, _ = (owner or "").split(":")
        if host != socket.gethostname():
            return False
        os.kill(int(pid), 0)
    except ProcessLookupError:
        return True
    except (ValueError, PermissionError):
        return False
    return False


def new_owner() -> str:
    """An owner id unique across hosts and processes: host:pid:random."""
    return f"{socket.gethostname()}:{os.getpid()}:{uuid.uuid4().hex[:8]}"


class Claims:
    """The claims of one owner in one chunk folder, with their heartbeat."""

    def __init__(self, folder: Path, owner: str, stale_after: float = STALE_AFTER_S):
        self.folder = Path(folder)
        self.owner = owner
        self.stale_after = stale_after
        self._held: set[int] = set()
        self._lock = threading.Lock()
        self._stop = threading.Event()
        self._thread = threading.Thread(target=self._beat, name="jaxwbc-claims", daemon=True)
        self._thread.start()

    def path(self, chunk: int) -> Path:
        return self.folder / f"chunk_{chunk:05d}.claim"

    def try_claim(self, chunk: int) -> bool:
        """Claim `chunk` if nobody live holds it (taking over a stale claim)."""
        path = self.path(chunk)
        if self._create(path):
            return True
        if not self._is_stale(path):
            return False
        aside = path.with_name(f"{path.name}.stale-{uuid.uuid4().hex[:8]}")
        try:
            os.rename(path, aside)  # only one of several takers gets here with the file
        except FileNotFoundError:
            return False
        aside.unlink(missing_ok=True)
        return self._create(path)

    def release(self, chunk: int) -> None:
        with self._lock:
            self._held.discard(chunk)
        path = self.path(chunk)
        if self._owner_of(path) == self.owner:
            path.unlink(missing_ok=True)

    def held(self) -> set[int]:
        with self._lock:
            return set(self._held)

    def close(self) -> None:
        """Stop the heartbeat and release every claim still held."""
        self._stop.set()
        self._thread.join()
        for chunk in self.held():
            self.release(chunk)

    def _create(self, path: Path) -> bool:
        if not files.create_exclusive(
            path, json.dumps({"owner": self.owner, "claimed": time.time()})
        ):
            return False
        with self._lock:
            self._held.add(int(path.stem.split("_")[1]))
        return True

    def _owner_of(self, path: Path) -> str | None:
        try:
            return files.parse_json(files.read_text(path), str(path)).get("owner")
        except (UserError, AttributeError):  # gone, or half-written by a dying owner
            return None

    def _is_stale(self, path: Path) -> bool:
        try:
            age = time.time() - path.stat().st_mtime
        except FileNotFoundError:
            return True
        return age > self.stale_after or _dead_local_owner(self._owner_of(path))

    def _beat(self) -> None:
        while not self._stop.wait(HEARTBEAT_S):
            for chunk in self.held():
                try:
                    os.utime(self.path(chunk))
                except FileNotFoundError:  # taken over after we stalled: no longer ours
                    with self._lock:
                        self._held.discard(chunk)
