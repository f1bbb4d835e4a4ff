"""The files a command owns in its output folder: only those it wrote there, proven by a ledger.

A command writes into ``--out`` only files it created, or files it can prove are its own earlier
output: each file tisim writes through :class:`OutputFolder` is entered, with its size and sha256,
in the folder's ledger ``.tisim-outputs.json``.  Before any work, :meth:`OutputFolder.claim` refuses
in one line a name the command would write that already exists and is not in the ledger with the
same digest (the user's own ``summary.json``, or a report edited since).  A command run again on
its own earlier output (a rerun, a resume) is free to replace it.

Every write is atomic (:func:`tisim.core.files.atomic_write`), the ledger's too; a ledger that is
missing, unreadable or damaged proves nothing (its files are then the user's).
"""

from __future__ import annotations

import hashlib
import json
import os
from collections.abc import Callable, Iterable
from pathlib import Path

from ..errors import InputError
from .files import atomic_write, atomic_write_text

__all__ = ["LEDGER", "OutputFolder", "digest_file"]

LEDGER = ".tisim-outputs.json"
_FORMAT = "tisim-outputs/1"


def digest_file(path: Path) -> str:
    """The sha256 of ``path``'s bytes (read in 1 MiB blocks)."""
    digest = hashlib.sha256()
    with path.open("rb") as handle:
        for block in iter(lambda: handle.read(1 << 20), b""):
            digest.update(block)
    return digest.hexdigest()


class OutputFolder:
    """An output folder and the files tisim wrote there (``option`` names it in messages: ``--out``)."""

    def __init__(self, folder: str | os.PathLike, option: str = "--out") -> None:
        self.folder, self.option = Path(folder), option

    @property
    def ledger_path(self) -> Path:
        return self.folder / LEDGER

    def _ledger(self) -> dict[str, dict]:
        try:
            data = json.loads(self.ledger_path.read_text())
        except (OSError, ValueError):
            return {}
        if not isinstance(data, dict) or data.get("format") != _FORMAT or not isinstance(data.get("files"), dict):
            return {}
        return {name: entry for name, entry in data["files"].items() if isinstance(entry, dict)}

    def owns(self, name: str) -> bool:
        """Whether ``name`` (relative to the folder) is a file tisim wrote here and nobody changed since."""
        path = self.folder / name
        entry = self._ledger().get(name)
        try:
            return (entry is not None and path.is_file() and path.stat().st_size == entry.get("bytes")
                    and digest_file(path) == entry.get("sha256"))
        except OSError:
            return False

    def claim(self, names: Iterable[str]) -> None:
        """Refuse, before any work, to replace any of ``names`` that exists and is not tisim's own output."""
        for name in names:
            path = self.folder / name
            if (path.exists() or path.is_symlink()) and not self.owns(name):
                raise InputError(f"{self.option} {self.folder} already holds {name}, which tisim did not write there"
                                 f" (or which changed since); move it away or choose another {self.option}")

    def write(self, name: str, write: Callable[[Path], None]) -> Path:
        """Write ``name`` atomically with ``write(temporary_path)`` and enter it in the ledger."""
        path = atomic_write(self.folder / name, write)
        self._enter({name: path})
        return path

    def write_text(self, name: str, text: str) -> Path:
        return self.write(name, lambda temporary: temporary.write_text(text))

    def adopt(self, paths: Iterable[Path]) -> None:
        """Enter files already written (atomically, by another writer) into the ledger."""
        self._enter({str(Path(path).relative_to(self.folder)): Path(path) for path in paths})

    def _enter(self, written: dict[str, Path]) -> None:
        files = self._ledger()
        for name, path in written.items():
            files[name] = {"bytes": path.stat().st_size, "sha256": digest_file(path)}
        atomic_write_text(self.ledger_path, json.dumps({"format": _FORMAT, "files": files}, indent=1, sort_keys=True))
