"""The one base class of tisim's user-facing errors.

Every error that a user's input or environment can cause (a bad scenario key, a damaged
store or checkpoint, an unwritable path, a size that does not fit) is a :class:`TisimError`
(or one of the standard exceptions the CLI maps, such as ``OSError`` or ``MemoryError``);
the command line prints it as one line, ``Error: ...``, and exits non-zero.  Its message
names the key or file and says what to do.
"""

from __future__ import annotations

__all__ = ["TisimError", "InputError", "SizeError", "NonFiniteError"]


class TisimError(ValueError):
    """A user-facing error with a one-line message (a ``ValueError``, so older callers still catch it)."""


class SizeError(TisimError):
    """A request that would not fit in memory or on disk, refused before anything is allocated."""


class InputError(TisimError):
    """An argument of the wrong shape, type or range (the message names it and what was expected)."""


class NonFiniteError(TisimError):
    """A computation whose result would be NaN or inf (an overflow), refused instead of returned."""
