"""Paths judged by what they are on disk, never by their spelling.

:func:`classify` asks the file system (``os.stat``, then ``os.lstat``) what a path is: missing,
a folder, a regular file, a device (``/dev/null``), another special file (a FIFO, a socket), a
symbolic link loop, a dangling symbolic link, a path through a file (``ENOTDIR``), a path that
cannot be searched for permissions, a name too long.  :func:`require` checks that against what
an option expects (an output folder, an output store, an output file, an input file, an input
folder) and raises one true :class:`~tisim.errors.InputError` naming the option, the path, what it
is and what to do.  A dot in a name means nothing here: ``models/m.v2``, ``runs/2026.12/seed.zarr``
and ``mktemp -d`` folders are folders when they are folders.

Every path option of the command line (as a click type in :mod:`tisim.cli`) and of the Python
API goes through :func:`require`.
"""

from __future__ import annotations

import enum
import errno
import os
import stat
import tempfile
from pathlib import Path

from ..errors import InputError

__all__ = ["Kind", "classify", "require", "EXPECTS"]


class Kind(enum.Enum):
    MISSING = "missing"
    FOLDER = "a folder"
    FILE = "a file"
    DEVICE = "a device"
    SPECIAL = "a special file (FIFO or socket)"
    LOOP = "a symbolic link loop"
    DANGLING = "a symbolic link to a missing target"
    THROUGH_FILE = "a path through a file (a part of it that should be a folder is a file)"
    DENIED = "not searchable (permission denied on a folder on the way)"
    TOO_LONG = "a name too long for the file system"


def classify(path: str | os.PathLike) -> Kind:
    """What ``path`` is, by ``os.stat`` (links followed) and ``os.lstat``."""
    try:
        info = os.stat(path)
    except OSError as error:
        if error.errno == errno.ENOENT:
            try:
                if stat.S_ISLNK(os.lstat(path).st_mode):
                    return Kind.DANGLING
            except OSError:
                pass
            return Kind.MISSING
        return {errno.ELOOP: Kind.LOOP, errno.ENOTDIR: Kind.THROUGH_FILE, errno.EACCES: Kind.DENIED,
                errno.EPERM: Kind.DENIED, errno.ENAMETOOLONG: Kind.TOO_LONG}.get(error.errno, Kind.DENIED)
    mode = info.st_mode
    if stat.S_ISDIR(mode):
        return Kind.FOLDER
    if stat.S_ISREG(mode):
        return Kind.FILE
    if stat.S_ISCHR(mode) or stat.S_ISBLK(mode):
        return Kind.DEVICE
    return Kind.SPECIAL


#: what each expectation accepts, and the noun of its remedy
EXPECTS = {
    "output folder": ({Kind.FOLDER, Kind.MISSING}, "a folder"),
    "output store": ({Kind.FOLDER, Kind.MISSING}, "a store folder"),
    "output file": ({Kind.FILE, Kind.MISSING}, "a file path"),
    "input file": ({Kind.FILE}, "an existing file"),
    "input folder": ({Kind.FOLDER}, "an existing folder"),
}


def _described(path: Path, kind: Kind) -> str:
    if kind is Kind.DANGLING:
        try:
            return f"is {kind.value} ({os.readlink(path)})"
        except OSError:
            return f"is {kind.value}"
    if kind is Kind.MISSING:
        return "does not exist (no such file or folder)"
    return f"is {kind.value}"


def _writable_folder(folder: Path) -> str | None:
    """Why files cannot be created in the existing folder ``folder`` (None: they can)."""
    try:
        probe = tempfile.NamedTemporaryFile(dir=folder, prefix=".tisim-probe-", delete=True)
        probe.close()
    except OSError as error:
        return error.strerror or str(error)
    return None


def require(path: str | os.PathLike, expects: str, option: str, *, error: type[Exception] = InputError) -> Path:
    """``path`` as a :class:`~pathlib.Path` when it is what ``expects`` says; else an InputError.

    ``expects``: one of :data:`EXPECTS`.  An output must be creatable or replaceable: its nearest
    existing folder must take new files.  An input must be readable (a folder also listable).
    Nothing is created.  ``error``: the class raised (an InputError by default; a subclass of it or a
    module's own TisimError where its callers expect that).
    """
    if expects not in EXPECTS:
        raise ValueError(f"unknown expectation {expects!r}; expected one of {sorted(EXPECTS)}")
    if isinstance(path, bytes) or not isinstance(path, (str, os.PathLike)) or str(path) == "":
        raise error(f"{option} must be a path, got {path!r}")
    path = Path(path)
    accepted, noun = EXPECTS[expects]
    kind = classify(path)
    if kind not in accepted:
        contrast = {Kind.FOLDER: ", not a file", Kind.FILE: ", not a folder"}.get(kind, "")
        raise error(f"{option} {path} {_described(path, kind)}{contrast}; give {noun}")
    if expects.startswith("input"):
        need = os.R_OK | (os.X_OK if kind is Kind.FOLDER else 0)
        if not os.access(path, need):
            raise error(f"{option} {path}: permission denied (cannot read it); fix its permissions"
                             f" (chmod) or give {noun} you can read")
        return path
    if kind is Kind.FOLDER:
        folder = path
    else:  # missing, or a file to replace: its nearest existing ancestor must be a folder we can write
        folder = path.parent
        while True:
            above = classify(folder)
            if above is Kind.FOLDER:
                break
            if above is not Kind.MISSING or folder == folder.parent:
                raise error(f"{option} {path}: {folder} {_described(folder, above)}, so nothing can be"
                                 f" created below it; give {noun} elsewhere")
            folder = folder.parent
    why = _writable_folder(folder)
    if why:
        raise error(f"{option} {path}: cannot write in {folder} ({why}); choose a path you can write to")
    return path
