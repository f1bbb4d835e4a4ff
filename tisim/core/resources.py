"""What this machine can hold: memory and disk, and the early refusal of sizes that do not fit.

Every command estimates what it will allocate from its configuration alone (no array is made
and no per-plant loop runs first) and calls :func:`require_memory` / :func:`require_disk`, so a
plant count of 10^9 is refused in microseconds with the estimate and the option to change.
"""

from __future__ import annotations

import os
import shutil
from pathlib import Path

from ..errors import SizeError

__all__ = ["available_memory_bytes", "require_memory", "require_disk", "format_bytes", "UNCHECKED_BELOW_BYTES"]

#: Estimates below this are not checked against the available memory: reading /proc/meminfo
#: costs about 25 us (more than a whole N = 101 kernel solve), and a machine with less than
#: this to spare fails in its next allocation whatever tisim checks.
UNCHECKED_BELOW_BYTES = 32 * 2**20


def format_bytes(size: float) -> str:
    for unit in ("B", "KiB", "MiB", "GiB", "TiB", "PiB"):
        if abs(size) < 1024 or unit == "PiB":
            return f"{size:.3g} {unit}" if unit != "B" else f"{int(size)} B"
        size /= 1024
    return f"{size:.3g} PiB"  # pragma: no cover


def available_memory_bytes() -> int:
    """Memory a new allocation can use now: MemAvailable (Linux), else 80% of physical memory."""
    try:
        with open("/proc/meminfo") as handle:
            for line in handle:
                if line.startswith("MemAvailable:"):
                    return int(line.split()[1]) * 1024
    except (OSError, ValueError, IndexError):
        pass
    try:
        return int(0.8 * os.sysconf("SC_PAGE_SIZE") * os.sysconf("SC_PHYS_PAGES"))
    except (ValueError, OSError, AttributeError):  # pragma: no cover - not a POSIX system
        return 2**62


def require_memory(estimate: float, what: str, remedy: str, *, fraction: float = 0.9) -> None:
    """Refuse ``estimate`` bytes for ``what`` when above ``fraction`` of the available memory
    (estimates below :data:`UNCHECKED_BELOW_BYTES` pass without a look)."""
    if estimate < UNCHECKED_BELOW_BYTES:
        return
    available = available_memory_bytes()
    if estimate > fraction * available:
        raise SizeError(f"{what} needs about {format_bytes(estimate)} of memory, but {format_bytes(available)} is"
                        f" available; {remedy}")


def require_disk(estimate: float, folder: str | Path, what: str, remedy: str) -> None:
    """Refuse ``estimate`` bytes to be written under ``folder`` when the disk has less free."""
    folder = Path(folder)
    while not folder.exists() and folder != folder.parent:
        folder = folder.parent
    free = shutil.disk_usage(folder).free
    if estimate > free:
        raise SizeError(f"{what} needs about {format_bytes(estimate)} on disk, but {folder} has"
                        f" {format_bytes(free)} free; {remedy}")
