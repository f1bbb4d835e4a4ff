"""tisim's user-facing errors, and the one classifier of environment faults.

Every error that a user's input or environment can cause (a bad scenario key, a damaged
store or checkpoint, an unwritable path, a size that does not fit, a full disk) is a
:class:`TisimError` or an exception :func:`describe` classifies; the command line prints it as
one line, ``Error: ...``, and exits non-zero.  Its message names the key or file and says what
to do.

:func:`describe` is the one classifier: an ``OSError`` by its errno (ENOSPC, EDQUOT, EFBIG,
EACCES/EPERM, EROFS, EMFILE, EIO, ...), a ``MemoryError``, torch's write failures
(``[enforce fail at inline_container.cc ...]``, a full disk or file size limit during
``torch.save``), Taichi's runtime errors, each with the file it concerns and the remedy of the
*activity* that failed (``simulate``, ``generate``, ``train``, ``load model``, ...: each has its
own memory remedy, and only resumable ones promise that finished work is kept).  Code that
catches broad exceptions to say "damaged" asks :func:`environment_fault` first, so that a file
unreadable for permissions is reported as a permission problem, never as damage.
"""

from __future__ import annotations

import contextlib
import errno
import os
import re
import resource
import shutil
import signal
import threading
import traceback
import warnings
from collections.abc import Iterator

__all__ = ["TisimError", "InputError", "SizeError", "NonFiniteError", "TrainingError", "UseAfterClose", "EnvironmentFault",
           "describe", "environment_fault", "during", "ACTIVITIES", "library_write_failure", "one_line", "interrupted",
           "Terminated", "sigterm_as_interrupt", "deprecated", "renamed_module_names"]


def deprecated(old: str, new: str, *, stacklevel: int = 3, category: type[Warning] = DeprecationWarning) -> None:
    """The one message for a name kept for one release after its rename: ``old`` still works and says
    ``new``.  Python names warn with ``DeprecationWarning``; names a user types (scenario keys) with
    ``FutureWarning``, which Python shows by default."""
    warnings.warn(f"{old} is deprecated and will be removed in the next release; use {new}", category,
                  stacklevel=stacklevel)


def renamed_module_names(module: str, renames: dict[str, tuple[str, object]]):
    """A module ``__getattr__`` (PEP 562) for names renamed in ``module``: ``renames`` maps each old
    name to (its new name, the value); using an old name warns once per use (:func:`deprecated`)."""

    def __getattr__(name: str):
        if name not in renames:
            raise AttributeError(f"module {module!r} has no attribute {name!r}")
        new, value = renames[name]
        deprecated(f"{module}.{name}", f"{module}.{new}")
        return value

    return __getattr__


class TisimError(ValueError):
    """A user-facing error with a one-line message (a ``ValueError``, so older callers still catch it)."""


class SizeError(TisimError):
    """A request that would not fit in memory or on disk, refused before anything is allocated."""


class InputError(TisimError):
    """An argument of the wrong shape, type or range (the message names it and what was expected)."""


class NonFiniteError(TisimError):
    """A computation whose result would be NaN or inf (an overflow), refused instead of returned."""


class TrainingError(TisimError):
    """A training run that cannot go on (a damaged checkpoint, a non-finite loss, bad settings)."""


class UseAfterClose(TisimError):
    """An object used after its ``close()``."""


class EnvironmentFault(TisimError):
    """A fault of the machine, not of the input (a full disk, a file size limit, permissions, memory)."""


#: per activity: (memory remedy, whether a rerun continues from the finished work)
ACTIVITIES: dict[str, tuple[str, bool]] = {
    "simulate": ("lower --plants, raise output.log_every or lower output.field_plants", False),
    "generate": ("lower dataset.memory_budget_mb (or dataset.batch_plants) so fewer plants run per batch", True),
    "train": ("train a smaller --config (light or tiny), or on a smaller dataset", True),
    "load model": ("the model does not fit this machine's memory: load it on a machine with more memory, or"
                   " train a smaller --config", False),
    "experiment seed": ("use --quick, or free memory (close other programs)", True),
    "experiment sweep": ("lower --plants", False),
    "experiment margin": ("lower --plants", False),
    "kernel": ("lower --nx", False),
    "env": ("lower num_envs", False),
}

_GENERIC_MEMORY = "free memory (close other programs) or make the run smaller"


def during(activity: str):
    """A context manager that tags an exception raised inside with ``activity`` (for its remedy)."""

    @contextlib.contextmanager
    def tagged() -> Iterator[None]:
        try:
            yield
        except BaseException as error:
            if getattr(error, "tisim_activity", None) is None:
                with contextlib.suppress(AttributeError, TypeError):
                    error.tisim_activity = activity
            raise

    return tagged()


def _activity_of(error: BaseException, command: str | None) -> str | None:
    tagged = getattr(error, "tisim_activity", None)
    if tagged:
        return tagged
    for frame in traceback.extract_tb(error.__traceback__):  # a model read inside any command
        if "/tisim/neural/" in frame.filename.replace(os.sep, "/") and frame.name.startswith(("load", "_read")):
            return "load model"
    return command


#: a library's own report of a failed write, without an errno: torch's zip writer, Rerun's file sink
_LIBRARY_WRITE = re.compile(r"inline_container\.cc|PytorchStreamWriter|file write failed|unexpected pos"
                            r"|File-writer thread shut down prematurely|Failed to flush", re.IGNORECASE)


def library_write_failure(error: BaseException) -> bool:
    """Whether ``error`` is a library's report of a failed write that carries no errno: torch's zip writer
    (``[enforce fail at inline_container.cc ...]``) or Rerun's file sink (``File-writer thread shut down
    prematurely``)."""
    return isinstance(error, RuntimeError) and bool(_LIBRARY_WRITE.search(str(error)))


def diagnose_write(folder: str | os.PathLike, written: int = 0) -> int:
    """The errno most likely behind a write that failed without one: EFBIG (ulimit -f), ENOSPC or EIO."""
    try:
        limit = resource.getrlimit(resource.RLIMIT_FSIZE)[0]
        if limit != resource.RLIM_INFINITY and written >= limit:
            return errno.EFBIG
    except (ImportError, OSError, ValueError):
        pass
    try:
        if shutil.disk_usage(folder).free < max(written, 1 << 20):
            return errno.ENOSPC
    except OSError:
        pass
    return errno.EIO


def _named(error: OSError) -> str:
    names = [n for n in (error.filename, getattr(error, "filename2", None)) if n]
    return f"{os.fsdecode(names[0])}: " if names else ""


def _kept(activity: str | None) -> str:
    resumable = ACTIVITIES.get(activity or "", (None, False))[1]
    return (" and run the same command again (finished work is kept)" if resumable
            else " and run the command again (this run's results were not written)")


def _os_error(error: OSError, activity: str | None) -> str:
    where = _named(error)
    code = error.errno
    if code in (errno.ENOSPC, errno.EDQUOT):
        what = "no space left on the device" if code == errno.ENOSPC else "disk quota exceeded"
        return f"{where}{what}; free some space{_kept(activity)}"
    if code == errno.EFBIG:
        return (f"{where}file too large (the file size limit, ulimit -f, or the file system's); raise the limit"
                f" (ulimit -f unlimited) or write to another file system{_kept(activity)}")
    if code in (errno.EACCES, errno.EPERM):
        return (f"{where}permission denied; fix its permissions (ls -l, chmod) or choose a path you can"
                " read and write")
    if code == errno.EROFS:
        return f"{where}the file system is read-only; choose a path on a writable file system"
    if code in (errno.EMFILE, errno.ENFILE):
        return f"{where}too many open files; raise the limit (ulimit -n) and run again"
    if code == errno.EIO:
        return f"{where}input/output error (a failing disk or network file system); check the device and run again"
    if code == errno.ENOMEM:
        return _memory(activity)
    return f"{where}{error.strerror or error}"


def _memory(activity: str | None, detail: str = "") -> str:
    remedy = ACTIVITIES.get(activity or "", (_GENERIC_MEMORY, False))[0]
    what = f"out of memory{' while loading the model' if activity == 'load model' else ''}"
    return f"{what}{detail}; {remedy}"


#: a library's report that the process hit one of its own limits (no errno): address space, threads
_ADDRESS_SPACE = re.compile(r"Virtual memory allocation \((\d+) B\) failed|mmap failed|cannot allocate memory", re.I)
_THREADS = re.compile(r"Failed to spawn thread|can't start new thread|Resource temporarily unavailable|"
                      r"pthread_create|thread creation failed", re.I)


def _process_limit(error: BaseException) -> str | None:
    """The line for a limit of this process (ulimit -v, a thread limit), whichever library hit it."""
    if not isinstance(error, (RuntimeError, OSError)) or (isinstance(error, OSError) and error.errno is not None):
        return None
    text = str(error)
    match = _ADDRESS_SPACE.search(text)
    if match:
        size = f" of {int(match.group(1)) / 2**30:.3g} GiB" if match.group(1) else ""
        try:
            soft = resource.getrlimit(resource.RLIMIT_AS)[0]
            limit = "" if soft == resource.RLIM_INFINITY else f" (ulimit -v is {soft // 1024:,} KiB)"
        except (OSError, ValueError):
            limit = ""
        return (f"the process could not reserve address space{size}{limit}: Taichi reserves about 1-2 GiB of"
                " virtual memory at start; raise the limit (ulimit -v unlimited) or run where it is higher")
    if _THREADS.search(text):
        return ("the process could not start a thread (a limit on threads or processes: ulimit -u, a container's"
                " pids limit); raise the limit, or run fewer tisim processes at once")
    return None


def _taichi(error: BaseException) -> bool:
    module = type(error).__module__ or ""
    return module.startswith("taichi") or (isinstance(error, RuntimeError) and str(error).startswith("[taichi"))


def describe(error: BaseException, command: str | None = None) -> str | None:
    """One line for an environment fault (with the file and the remedy of its activity); None otherwise.

    ``command``: the activity when the error carries none (the CLI passes its command's name).
    """
    activity = _activity_of(error, command)
    if isinstance(error, MemoryError):
        text = str(error)
        match = re.search(r"allocate ([\d.]+ [KMGTP]?i?B)", text)
        return _memory(activity, f" (needed {match.group(1)} more)" if match else "")
    if isinstance(error, OSError) and error.errno is not None:
        return _os_error(error, activity)
    limit = _process_limit(error)
    if limit is not None:
        return limit
    if library_write_failure(error):
        return (f"a file could not be written ({str(error).splitlines()[0][:120]}); it is most often a full"
                f" disk or a file size limit (ulimit -f): free some space or raise the limit{_kept(activity)}")
    if _taichi(error):
        first = (str(error).strip().splitlines() or [type(error).__name__])[0][:200]
        if re.search(r"out of memory|OUT_OF_MEMORY|allocat", first, re.IGNORECASE):
            return _memory(activity, f" on the Taichi device ({first})")
        return (f"the Taichi backend failed ({type(error).__name__}: {first}); try --arch cpu, or run again with"
                " --debug and report the traceback")
    return None


_FAULTS = {errno.EACCES, errno.EPERM, errno.ENOSPC, errno.EDQUOT, errno.EFBIG, errno.EROFS, errno.EMFILE,
           errno.ENFILE, errno.EIO, errno.ENOMEM}


def _is_fault(error: BaseException | None) -> bool:
    if isinstance(error, MemoryError) or library_write_failure(error) or (
            error is not None and _process_limit(error) is not None):
        return True
    return isinstance(error, OSError) and error.errno in _FAULTS


class Terminated(KeyboardInterrupt):
    """SIGTERM, raised in the main thread like Ctrl-C's KeyboardInterrupt (so atomic writes clean up alike)."""


def _raise_terminated(signum, frame) -> None:
    raise Terminated()


@contextlib.contextmanager
def sigterm_as_interrupt() -> Iterator[None]:
    """Inside the block (in the main thread), SIGTERM raises :class:`Terminated`, as Ctrl-C raises
    KeyboardInterrupt: finished work is kept and temporaries removed; the handler before is restored."""
    if threading.current_thread() is not threading.main_thread():
        yield
        return
    previous = signal.signal(signal.SIGTERM, _raise_terminated)
    try:
        yield
    finally:
        signal.signal(signal.SIGTERM, previous)


def one_line(error: BaseException, command: str | None = None) -> str:
    """The command line's message for ``error``: a classified fault, a user error, or a bug to report."""
    message = describe(error, command)
    if message is None:
        message = str(error) or type(error).__name__
        if not isinstance(error, (TisimError, ValueError)):  # a bug: say how to report it
            message = (f"internal error ({type(error).__name__}: {message}); run again with --debug and report the"
                       " traceback")
    return " ".join(_shortened(word) for word in message.split())[:_MESSAGE_CHARS]


#: an error line's longest word and whole length: a value pasted whole (a 5 MB path) is cut, its length said
_WORD_CHARS, _MESSAGE_CHARS = 200, 2000


def _shortened(word: str) -> str:
    return word if len(word) <= _WORD_CHARS else f"{word[:60]}...({len(word):,} characters)"


def interrupted(command: str | None, terminated: bool = False) -> str:
    """The message of a run stopped by Ctrl-C or SIGTERM: only resumable commands say work is kept."""
    how = "terminated (SIGTERM)" if terminated else "interrupted"
    if ACTIVITIES.get(command or "", (None, False))[1]:
        return f"{how}; run the same command again to continue (finished work is kept)"
    return f"{how}; this run's results were not written; run the command again"


def environment_fault(error: BaseException, path: str | os.PathLike | None = None) -> EnvironmentFault | None:
    """An :class:`EnvironmentFault` when ``error`` is one (a permission problem, a full disk, memory), else None.

    For ``except Exception`` blocks that would call a file damaged::

        except Exception as error:
            raise environment_fault(error, path) or DatasetError(f"{path} is damaged ...") from None
    """
    cause = error.__cause__ or error.__context__
    if not _is_fault(error) and _is_fault(cause):  # a library's wrapper around the real fault
        error = cause
    if not _is_fault(error):
        return None
    if isinstance(error, OSError) and path is not None and not error.filename:
        error = OSError(error.errno, error.strerror, os.fspath(path))
    text = describe(error)
    if text is None:
        return None
    if path is not None and os.fspath(path) not in text:
        text = f"{os.fspath(path)}: {text}"
    return EnvironmentFault(text)
