"""Files written safely: atomic replacement and one writer at a time.

- :func:`atomic_write` (and the ``_bytes``/``_text``/``_json`` forms): the content goes to a
  temporary file in the same folder, is flushed and fsynced, then renamed over the target, so a
  reader (or a resumed run) sees the old file or the new one, never a torn one.
- :class:`WriterLock`: an exclusive lock file (``O_CREAT | O_EXCL``) holding the writer's pid,
  host and command.  A second writer is refused with a message naming the holder; a lock whose
  process is gone (same host) is taken over.
"""

from __future__ import annotations

import contextlib
import json
import os
import socket
import sys
import tempfile
from collections.abc import Callable
from pathlib import Path

from ..errors import TisimError

__all__ = ["atomic_write", "atomic_write_bytes", "atomic_write_text", "atomic_write_json", "WriterLock",
           "LockError", "check_writable"]


class LockError(TisimError):
    """Another process holds the writer lock."""


def atomic_write(path: str | Path, write: Callable[[Path], None]) -> Path:
    """Replace ``path`` atomically with what ``write(temporary_path)`` writes."""
    path = Path(path)
    path.parent.mkdir(parents=True, exist_ok=True)
    fd, tmp_name = tempfile.mkstemp(prefix=f".{path.name}.", suffix=".tmp", dir=path.parent)
    os.close(fd)
    tmp = Path(tmp_name)
    try:
        write(tmp)
        with open(tmp, "rb+") as handle:
            handle.flush()
            os.fsync(handle.fileno())
        os.replace(tmp, path)
    except BaseException:
        with contextlib.suppress(OSError):
            tmp.unlink()
        raise
    with contextlib.suppress(OSError):  # the rename itself durable
        directory = os.open(path.parent, os.O_RDONLY)
        try:
            os.fsync(directory)
        finally:
            os.close(directory)
    return path


def atomic_write_bytes(path: str | Path, data: bytes) -> Path:
    return atomic_write(path, lambda tmp: tmp.write_bytes(data))


def atomic_write_text(path: str | Path, text: str) -> Path:
    return atomic_write(path, lambda tmp: tmp.write_text(text))


def atomic_write_json(path: str | Path, payload, **dumps) -> Path:
    """JSON with ``allow_nan=False``: a NaN or inf in a report is a bug to surface, not to write."""
    return atomic_write_text(path, json.dumps(payload, allow_nan=False, **dumps))


def check_writable(path: str | Path, what: str) -> Path:
    """Refuse, before any work, an output path whose folder cannot be created or written."""
    path = Path(path)
    folder = path if path.is_dir() or not path.suffix else path.parent
    try:
        folder.mkdir(parents=True, exist_ok=True)
        probe = tempfile.NamedTemporaryFile(dir=folder, prefix=".tisim-probe-", delete=True)
        probe.close()
    except OSError as error:
        raise TisimError(f"{what} {path}: cannot write there ({error.strerror or error}); choose another path") from None
    if path.exists() and path.is_dir() and path.suffix:
        raise TisimError(f"{what} {path} is a folder; give a file path")
    return path


def _alive(pid: int) -> bool:
    try:
        os.kill(pid, 0)
    except ProcessLookupError:
        return False
    except PermissionError:
        return True
    return True


class WriterLock:
    """An exclusive lock on ``path`` (a lock file) for the duration of a ``with`` block.

    ``what`` names the locked thing in messages ("dataset store data/seed.zarr").  A lock left
    by a process that no longer runs on this host is taken over; one held by a live process,
    or by another host, is refused with the holder's pid, host and command.
    """

    def __init__(self, path: str | Path, what: str) -> None:
        self.path, self.what = Path(path), what
        self._held = False

    def _holder(self) -> dict:
        try:
            return json.loads(self.path.read_text())
        except (OSError, ValueError):
            return {}

    def acquire(self) -> WriterLock:
        me = {"pid": os.getpid(), "host": socket.gethostname(), "command": " ".join(sys.argv)[:200]}
        for _ in range(3):
            try:
                fd = os.open(self.path, os.O_CREAT | os.O_EXCL | os.O_WRONLY, 0o644)
            except FileExistsError:
                holder = self._holder()
                stale = holder.get("host") == me["host"] and isinstance(holder.get("pid"), int) and not _alive(holder["pid"])
                if stale or not holder:  # a dead writer's lock, or one torn at creation
                    with contextlib.suppress(FileNotFoundError):
                        self.path.unlink()
                    continue
                raise LockError(f"{self.what} is being written by another process (pid {holder.get('pid')} on "
                                f"{holder.get('host')}: {holder.get('command')!r}); wait for it to finish, or "
                                f"remove {self.path} if that process is gone") from None
            with os.fdopen(fd, "w") as handle:
                json.dump(me, handle)
            self._held = True
            return self
        raise LockError(f"{self.what}: could not take the lock {self.path}; remove it if no writer runs")

    def release(self) -> None:
        if self._held:
            with contextlib.suppress(FileNotFoundError):
                self.path.unlink()
            self._held = False

    def __enter__(self) -> WriterLock:
        return self.acquire()

    def __exit__(self, *exc) -> None:
        self.release()
