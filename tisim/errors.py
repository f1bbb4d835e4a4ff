"""The one base class of tisim's user-facing errors.

Every error that a user's input or environment can cause (a bad scenario key, a damaged
store or checkpoint, an unwritable path, a size that does not fit) is a :class:`TisimError`
(or one of the standard exceptions the CLI maps, such as ``OSError`` or ``MemoryError``);
the command line prints it as one line, ``Error: ...``, and exits non-zero.  Its message
names the key or file and says what to do.
"""

from __future__ import annotations

__all__ = ["TisimError", "SizeError"]


class TisimError(ValueError):
    """A user-facing error with a one-line message (a ``ValueError``, so older callers still catch it)."""


class SizeError(TisimError):
    """A request that would not fit in memory or on disk, refused before anything is allocated."""
