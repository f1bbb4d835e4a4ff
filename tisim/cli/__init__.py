"""The ``tisim`` command line.  Every command is a thin layer over the Python API.

A user's mistake or an environment fault (a bad key or path, a damaged or unwritable file, a full disk, too little
memory, Ctrl-C or SIGTERM, exit 143) ends in one line, ``Error: ...`` (tisim.errors), and a non-zero exit;
``--debug`` (or ``TISIM_DEBUG=1``) shows the traceback instead, for bug reports."""

from __future__ import annotations

from . import data, experiment, run  # noqa: F401  (each registers its commands on main)
from .base import main

__all__ = ["main"]
