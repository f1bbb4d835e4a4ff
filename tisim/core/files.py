"""Files written safely: atomic replacement, one writer at a time, no temporaries left behind.

- :func:`atomic_write` (and the ``_bytes``/``_text``/``_json`` forms): the content goes to a
  temporary file in the same folder (``.NAME.XXXXXXXX.tmp``), is flushed and fsynced, given the
  mode the umask asks for (``0o666 & ~umask``, as ``open()`` would; ``mkstemp`` alone makes 0600),
  then renamed over the target, so a reader (or a resumed run) sees the old file or the new one,
  never a torn one.  While it is written the temporary is ``flock``-ed by its writer.
- :func:`sweep_temporaries`: removes the temporaries of writers that were killed (a temporary
  whose ``flock`` is free has no live writer); :func:`atomic_write` sweeps its target's, and
  :class:`WriterLock` the locked folder's, so every kill's leftover is removed at the next start.
- :class:`WriterLock`: ``fcntl.flock(LOCK_EX | LOCK_NB)`` on a lock file kept open for the
  ``with`` block.  The kernel releases it when the holding process dies (killed, zombie or not),
  and never lets two processes hold it.  The holder's pid, host and command are written into
  the locked file, for the refusal message only: they decide nothing.  A release unlinks the file
  while still holding it; a taker checks that the file it locked is still the one at the path
  (else it opens again), so an unlinked file is never held beside a new one.

flock is local to a host: on a shared (NFS) file system, lock on the machine that writes (the
Ray driver already holds the store's lock for its tasks).
"""

from __future__ import annotations

import contextlib
import errno
import fcntl
import json
import os
import socket
import sys
import tempfile
from collections.abc import Callable
from pathlib import Path

from ..errors import TisimError, diagnose_write, library_write_failure
from .paths import require

__all__ = ["atomic_write", "atomic_write_bytes", "atomic_write_text", "atomic_write_json", "WriterLock",
           "LockError", "check_writable", "sweep_temporaries", "file_mode", "TEMPORARY_SUFFIX"]

TEMPORARY_SUFFIX = ".tmp"


def _read_umask() -> int:
    old = os.umask(0)  # process-wide: read once, at import (start-up), never per call
    os.umask(old)
    return old


_UMASK = _read_umask()


def file_mode() -> int:
    """The mode a new file gets under the umask read at start-up (``0o666 & ~umask``)."""
    return 0o666 & ~_UMASK


class LockError(TisimError):
    """Another process holds the writer lock."""


def _temporaries(folder: Path, name: str | None) -> list[Path]:
    pattern = f".{name}.*{TEMPORARY_SUFFIX}" if name else f".*{TEMPORARY_SUFFIX}"
    try:
        return [p for p in folder.glob(pattern) if p.is_file() and not p.is_symlink()]
    except OSError:
        return []


def sweep_temporaries(path: str | Path) -> list[Path]:
    """Remove the temporaries that killed atomic writes left; returns the paths removed.

    ``path`` a folder: every ``.*.tmp`` temporary in it (not below); a file path: that target's
    (``.NAME.*.tmp`` beside it).  A temporary whose writer still runs holds its ``flock`` and is
    left alone, so this is safe beside live writers.
    """
    path = Path(path)
    folder, name = (path, None) if path.is_dir() else (path.parent, path.name)
    removed = []
    for candidate in _temporaries(folder, name):
        try:
            fd = os.open(candidate, os.O_RDONLY | os.O_NOFOLLOW)
        except OSError:
            continue
        try:
            fcntl.flock(fd, fcntl.LOCK_EX | fcntl.LOCK_NB)
        except OSError:  # a live writer holds it
            os.close(fd)
            continue
        try:
            if os.stat(candidate, follow_symlinks=False).st_ino == os.fstat(fd).st_ino:
                candidate.unlink()
                removed.append(candidate)
        except OSError:
            pass
        finally:
            os.close(fd)
    return removed


def _locked_temporary(path: Path) -> tuple[int, Path]:
    """A new temporary beside ``path``, flock-ed by this process (see :func:`sweep_temporaries`)."""
    while True:
        fd, name = tempfile.mkstemp(prefix=f".{path.name}.", suffix=TEMPORARY_SUFFIX, dir=path.parent)
        fcntl.flock(fd, fcntl.LOCK_EX)
        try:  # a sweeper may have taken it between mkstemp and flock: then make another
            if os.stat(name, follow_symlinks=False).st_ino == os.fstat(fd).st_ino:
                return fd, Path(name)
        except FileNotFoundError:
            pass
        os.close(fd)


class WriteError(OSError):
    """An OSError raised while a target was written, carrying the target's path as ``filename``."""


def _name_the_target(error: BaseException, path: Path, tmp: Path) -> BaseException:
    """The error of a failed write with the target named: a bare ``File too large`` names nothing, and
    torch's ``[enforce fail at inline_container.cc ...]`` names neither the file nor the cause."""
    if isinstance(error, OSError) and not error.filename:
        return WriteError(error.errno, error.strerror or str(error), str(path))
    if library_write_failure(error):
        try:
            written = tmp.stat().st_size
        except OSError:
            written = 0
        code = diagnose_write(path.parent, written)
        return WriteError(code, os.strerror(code), str(path))
    return error


def atomic_write(path: str | Path, write: Callable[[Path], None]) -> Path:
    """Replace ``path`` atomically with what ``write(temporary_path)`` writes."""
    path = Path(path)
    path.parent.mkdir(parents=True, exist_ok=True)
    sweep_temporaries(path)
    fd, tmp = _locked_temporary(path)
    try:
        try:
            write(tmp)
            with open(tmp, "rb+") as handle:
                handle.flush()
                os.fchmod(handle.fileno(), file_mode())
                os.fsync(handle.fileno())
            os.replace(tmp, path)
        except BaseException as error:
            named = _name_the_target(error, path, tmp)
            with contextlib.suppress(OSError):
                tmp.unlink()
            if named is not error:
                raise named from error
            raise
    finally:
        os.close(fd)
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


def check_writable(path: str | Path, what: str, expects: str = "output folder") -> Path:
    """Refuse, before any work, an output path that is not what ``expects`` says or cannot be written.

    ``expects``: "output folder" (the default), "output file" or "output store" (see
    :func:`tisim.core.paths.require`); the path is judged by what it is on disk, never by its spelling.
    """
    return require(path, expects, what)


class WriterLock:
    """An exclusive lock on ``path`` (a lock file) for the duration of a ``with`` block.

    ``what`` names the locked thing in messages ("dataset store data/seed.zarr").  The lock is an
    ``flock`` on the open file, so a writer that dies (however) frees it at once; a second writer
    is refused with the holder's pid, host and command (read from the file, for the message).
    Taking it sweeps the stale temporaries of the folder it locks (:func:`sweep_temporaries`).
    """

    def __init__(self, path: str | Path, what: str) -> None:
        self.path, self.what = Path(path), what
        self._fd: int | None = None

    @property
    def held(self) -> bool:
        return self._fd is not None

    def _holder(self) -> dict:
        try:
            value = json.loads(self.path.read_text())
        except (OSError, ValueError):
            return {}
        return value if isinstance(value, dict) else {}

    def acquire(self) -> WriterLock:
        if self._fd is not None:
            raise LockError(f"{self.what}: this lock is already held by this WriterLock")
        self.path.parent.mkdir(parents=True, exist_ok=True)
        while True:
            fd = self._open()
            try:
                fcntl.flock(fd, fcntl.LOCK_EX | fcntl.LOCK_NB)
            except OSError as error:
                os.close(fd)
                if error.errno not in (errno.EWOULDBLOCK, errno.EAGAIN, errno.EACCES):
                    raise LockError(f"{self.what}: cannot lock {self.path} ({error.strerror or error})") from None
                holder = self._holder()
                who = (f" (pid {holder.get('pid')} on {holder.get('host')}: {holder.get('command')!r})"
                       if holder else "")
                raise LockError(f"{self.what} is being written by another process{who}; wait for it to finish"
                                " (the lock is freed when that process ends)") from None
            try:  # the file we locked must still be the one at the path (a releasing holder unlinks it)
                if os.stat(self.path).st_ino == os.fstat(fd).st_ino:
                    break
            except FileNotFoundError:
                pass
            os.close(fd)
        me = {"pid": os.getpid(), "host": socket.gethostname(), "command": " ".join(sys.argv)[:200]}
        with contextlib.suppress(OSError):  # the record is for messages only; the flock is the lock
            os.ftruncate(fd, 0)
            os.pwrite(fd, json.dumps(me).encode(), 0)
        self._fd = fd
        sweep_temporaries(self.path.parent)
        return self

    def _open(self) -> int:
        try:
            return os.open(self.path, os.O_RDWR | os.O_CREAT | os.O_CLOEXEC, file_mode())
        except OSError as error:
            raise LockError(f"{self.what}: cannot open its lock file {self.path} ({error.strerror or error});"
                            " choose a path you can write to") from None

    def release(self) -> None:
        if self._fd is None:
            return
        fd, self._fd = self._fd, None
        with contextlib.suppress(OSError):  # unlinked while still locked: a writer that opened it re-checks
            os.unlink(self.path)
        os.close(fd)  # closing the last descriptor releases the flock

    def __enter__(self) -> WriterLock:
        return self.acquire()

    def __exit__(self, *exc) -> None:
        self.release()
