"""`run.json`: what produced an output directory, so a result can be traced and rerun.

Every command that writes an output directory (`sweep`, `tune`, `simulate`) records the
versions of jaxwbc, jax, jaxlib and mujoco, the git commit of the jaxwbc source when it
runs from a checkout, the SHA-256 of the spec, the devices, the command line, the host
and the start time. Versions are read from the installed distributions, so recording
imports nothing.
"""

from __future__ import annotations

import hashlib
import importlib.metadata
import json
import platform
import socket
import subprocess
import sys
import time
from pathlib import Path

from jaxwbc import __version__, files


def _version(distribution: str) -> str | None:
    try:
        return importlib.metadata.version(distribution)
    except importlib.metadata.PackageNotFoundError:
        return None


def git_commit() -> str | None:
    """The commit of the jaxwbc source tree, if it is a git checkout (else None)."""
    source = Path(__file__).resolve().parents[1]
    try:
        result = subprocess.run(
            ["git", "-C", str(source), "rev-parse", "HEAD"],
            capture_output=True, text=True, timeout=5, check=True,
        )  # fmt: skip
    except (OSError, subprocess.SubprocessError):
        return None
    return result.stdout.strip() or None


def record(out: str | Path, command: str, *, spec_text: str | None = None, **extra) -> Path:
    """Write `out/run.json` (atomically) and return its path."""
    info = {
        "command": command,
        "jaxwbc": __version__,
        "jax": _version("jax"),
        "jaxlib": _version("jaxlib"),
        "mujoco": _version("mujoco"),
        "python": platform.python_version(),
        "git_commit": git_commit(),
        "spec_sha256": None
        if spec_text is None
        else hashlib.sha256(spec_text.encode()).hexdigest(),
        "command_line": list(sys.argv),
        "host": socket.gethostname(),
        "started": time.strftime("%Y-%m-%dT%H:%M:%S%z"),
        **extra,
    }
    return files.atomic_write(Path(out) / "run.json", json.dumps(info, indent=1) + "\n")
