"""The one place that starts Taichi and fixes the floating-point precision.

Nothing in tisim calls ``ti.init`` at import.  :func:`init` is the entry point;
every public function that needs Taichi calls :func:`ensure_initialized`, which
runs ``init()`` with the defaults on first use (the CPU backend unless a CUDA
driver is present).  Calling :func:`init` again with other settings resets
Taichi; objects holding Taichi fields from before must be rebuilt.
"""

from __future__ import annotations

import contextlib
import ctypes.util
import os
import sys
from dataclasses import dataclass

import numpy as np
import taichi as ti

from ..errors import InputError
from .compiling import cache_settings, speed_up_front_end
from .options import as_flag, environment_choice

__all__ = ["init", "ensure_initialized", "runtime", "generation", "before_init", "Runtime"]

_ARCHES = ("auto", "cpu", "cuda")
_PRECISIONS = {"f64": np.float64, "f32": np.float32}


@dataclass(frozen=True)
class Runtime:
    """What :func:`init` chose: the Taichi arch actually running and the float type."""

    arch: str  # "cpu" or "cuda" (the arch Taichi really started on)
    precision: str  # "f64" or "f32"

    @property
    def dtype(self) -> type:
        """The numpy dtype every array handed to a Taichi kernel is converted to."""
        return _PRECISIONS[self.precision]


# Taichi's front end memoised (tisim.core.compiling) before the loop's modules decorate their ti.funcs
speed_up_front_end()

_runtime: Runtime | None = None
_generation = 0  # bumped by every init(): compiled kernels from before are invalid
_BEFORE_INIT: list = []  # called before a new ti.init drops the fields (a resident run's state stored back)


def before_init(hook) -> None:
    """Call ``hook()`` before every later :func:`init` restarts Taichi (while the old fields still exist)."""
    if hook not in _BEFORE_INIT:
        _BEFORE_INIT.append(hook)


def _cuda_driver_present() -> bool:
    # Probing with ti.init(arch=ti.gpu) segfaults on GPU-less machines (it tries
    # OpenGL); the CUDA driver library is a safe, cheap test.
    return ctypes.util.find_library("cuda") is not None or os.path.exists("/dev/nvidia0")


def init(arch: str = "auto", precision: str = "f64", *, debug: bool = False) -> Runtime:
    """Start Taichi on ``arch`` ("auto", "cpu" or "cuda") with ``precision`` ("f64" or "f32").

    ``auto`` takes CUDA where a CUDA driver is present and the CPU elsewhere.
    ``cuda`` on a machine without a GPU falls back to the CPU with Taichi's
    warning.  ``debug=True`` turns on Taichi's bounds checks (about 35x slower).
    Returns the :class:`Runtime` actually started.
    """
    global _runtime, _generation
    if not isinstance(arch, str) or arch not in _ARCHES:
        raise InputError(f"arch must be one of {_ARCHES}, got {arch!r}")
    if not isinstance(precision, str) or precision not in _PRECISIONS:
        raise InputError(f"precision must be one of {tuple(_PRECISIONS)}, got {precision!r}")
    debug = as_flag(debug, "debug")
    if arch == "auto":
        arch = "cuda" if _cuda_driver_present() else "cpu"
    ti_arch = ti.cuda if arch == "cuda" else ti.cpu
    speed_up_front_end()
    # the offline cache in tisim's own folder, capped at 1 GiB (tisim.core.compiling); TI_OFFLINE_CACHE_FILE_PATH,
    # read by Taichi itself, names another
    cache = cache_settings()
    if _runtime is not None:
        for hook in _BEFORE_INIT:
            hook()
    default_fp = ti.f64 if precision == "f64" else ti.f32
    # ti.init prints "[Taichi] Starting on arch=..." unconditionally: keep it off stdout
    with contextlib.redirect_stdout(sys.stderr):
        ti.init(
            arch=ti_arch,
            default_fp=default_fp,
            default_ip=ti.i32,
            debug=debug,
            log_level=ti.WARN,
            offline_cache=True,  # a warm run loads the compiled kernels instead of compiling them again
            **cache,
            fast_math=False,  # IEEE semantics: a plant gives the same bits alone, in a batch, serial or parallel
        )
    actual = ti.lang.impl.current_cfg().arch
    _generation += 1
    _runtime = Runtime(arch="cuda" if actual == ti.cuda else "cpu", precision=precision)
    return _runtime


def ensure_initialized() -> Runtime:
    """Return the running :class:`Runtime`, starting Taichi with the defaults if needed.

    The defaults can be set from the environment: ``TISIM_ARCH`` and
    ``TISIM_PRECISION``.
    """
    if _runtime is None:
        return init(arch=environment_choice("TISIM_ARCH", "auto", _ARCHES),
                    precision=environment_choice("TISIM_PRECISION", "f64", tuple(_PRECISIONS)))
    return _runtime


def runtime() -> Runtime | None:
    """The running :class:`Runtime`, or None before :func:`init`."""
    return _runtime


def generation() -> int:
    """How many times :func:`init` has run; caches of compiled kernels key on it."""
    return _generation
