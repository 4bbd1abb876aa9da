"""Reading the files a user names and writing the files jaxwbc produces.

Reading: a missing file, an unreadable one, or text that is not valid TOML / JSON raises
`FileError` naming the path and the problem (one line), never a bare
`FileNotFoundError` or `JSONDecodeError`.

Writing: every file the package writes goes through `atomic_write` (or `atomic_savez`):
the bytes go to a partial file of the writer's own beside the target
(`.NAME.XXXXXXXX.partial`), are flushed and fsync'ed, and the partial file is renamed
over the target. A reader (or a resumed run after a crash or `kill -9`) sees the old
file or the whole new one, never half of one; the fsync orders the data before the
rename, so a power loss cannot leave a renamed but empty file either. Two processes
writing the same file (two sweep drivers on one directory) each rename a whole file of
their own: the last one wins, and neither fails.
"""

from __future__ import annotations

import contextlib
import io
import json
import os
import tempfile
import tomllib
from pathlib import Path

import numpy as np

from jaxwbc.errors import FileError

_UMASK = os.umask(0)  # read once (setting it is the only way to read it), then restored
os.umask(_UMASK)


def read_bytes(path: str | Path, what: str = "file") -> bytes:
    """The bytes of `path`; a missing or unreadable file raises `FileError`."""
    path = Path(path)
    try:
        return path.read_bytes()
    except FileNotFoundError:
        raise FileError(path, f"no such {what}") from None
    except IsADirectoryError:
        raise FileError(path, f"is a directory, expected a {what}") from None
    except OSError as error:
        raise FileError(path, f"cannot read the {what}: {error.strerror}") from None


def read_text(path: str | Path, what: str = "file") -> str:
    """The UTF-8 text of `path` (errors as `read_bytes`, and for text that is not UTF-8)."""
    data = read_bytes(path, what)
    try:
        return data.decode("utf-8")
    except UnicodeDecodeError as error:
        raise FileError(path, f"not a text file ({error.reason} at byte {error.start})") from None


def parse_toml(text: str, source: str) -> dict:
    """TOML text as a dict; malformed text raises `FileError` naming `source`."""
    try:
        return tomllib.loads(text)
    except tomllib.TOMLDecodeError as error:
        raise FileError(source, f"not valid TOML: {error}") from None


def parse_json(text: str, source: str):
    """JSON text as Python values; malformed text raises `FileError` naming `source`."""
    try:
        return json.loads(text)
    except json.JSONDecodeError as error:
        raise FileError(
            source, f"not valid JSON: {error.msg} (line {error.lineno}, column {error.colno})"
        ) from None


def read_toml(path: str | Path, what: str = "TOML file") -> dict:
    return parse_toml(read_text(path, what), str(path))


def read_json(path: str | Path, what: str = "JSON file"):
    return parse_json(read_text(path, what), str(path))


def atomic_write(path: str | Path, data: bytes | str) -> Path:
    """Write `data` to `path` atomically and durably (module docstring)."""
    path = Path(path)
    if isinstance(data, str):
        data = data.encode()
    partial = None
    try:
        # a name of its own: with one shared name, a second writer's open truncates the
        # file the first is writing, and the first one's rename takes it from the second
        descriptor, partial = tempfile.mkstemp(prefix=f".{path.name}.", suffix=".partial",
                                               dir=path.parent)  # fmt: skip
        with os.fdopen(descriptor, "wb") as f:
            f.write(data)
            f.flush()
            os.fsync(f.fileno())
        os.chmod(partial, 0o666 & ~_UMASK)  # mkstemp makes it 0600; open() would not
        os.replace(partial, path)
    except OSError as error:
        if partial is not None:
            with contextlib.suppress(OSError):
                os.unlink(partial)
        raise FileError(path, f"cannot write: {error.strerror}") from None
    return path


def atomic_savez(path: str | Path, *, compressed: bool = False, **arrays) -> Path:
    """`numpy.savez` (or `savez_compressed`) of `arrays` to `path`, through `atomic_write`."""
    buffer = io.BytesIO()
    (np.savez_compressed if compressed else np.savez)(buffer, **arrays)
    return atomic_write(path, buffer.getvalue())


def append_line(path: str | Path, line: str) -> None:
    """Append one line to a log that several processes may write: one `O_APPEND` write
    (atomic for lines this short), fsync'ed."""
    data = (line.rstrip("\n") + "\n").encode()
    fd = os.open(path, os.O_WRONLY | os.O_CREAT | os.O_APPEND, 0o644)
    try:
        os.write(fd, data)
        os.fsync(fd)
    finally:
        os.close(fd)


def create_exclusive(path: str | Path, data: bytes | str) -> bool:
    """Create `path` with `data` if it does not exist (`O_CREAT | O_EXCL`: of several
    processes trying at once exactly one succeeds), durably; False if it existed."""
    if isinstance(data, str):
        data = data.encode()
    try:
        fd = os.open(path, os.O_CREAT | os.O_EXCL | os.O_WRONLY, 0o644)
    except FileExistsError:
        return False
    try:
        os.write(fd, data)
        os.fsync(fd)
    finally:
        os.close(fd)
    return True


def open_stream(path: str | Path, what: str = "file", exclusive: bool = False):
    """A binary file opened for a log written as it grows (see `sync`); one-line errors.

    `exclusive`: refuse a path that exists (a record is never overwritten)."""
    path = Path(path)
    if not path.parent.is_dir():
        raise FileError(path, f"cannot write the {what}: no such directory")
    try:
        return open(path, "xb" if exclusive else "wb")
    except FileExistsError:
        raise FileError(path, f"the {what} exists already: choose another path") from None
    except OSError as error:
        raise FileError(path, f"cannot write the {what}: {error.strerror}") from None


def sync(stream, flush: bool = True) -> None:
    """Hand a growing file's buffered bytes to the OS (unless `flush=False`: another
    thread writes it) and make what the OS has durable (fsync)."""
    if flush:
        stream.flush()
    os.fsync(stream.fileno())
