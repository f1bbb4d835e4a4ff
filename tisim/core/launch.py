"""A lean launcher for Taichi kernels whose arguments are all numpy arrays.

Taichi's ``Kernel.__call__`` spends about 10 us of Python per argument (type
dispatch, template lookup, launch-context assembly) before a launch that itself
costs a few microseconds.  For an N = 101 kernel solve (a ~5 us sweep) that is
most of the time.  :class:`Launcher` lets the first call of each argument
signature go through Taichi normally (which compiles it), captures the compiled
kernel, and afterwards fills the launch context directly.

It relies on Taichi 1.7's internal ``Kernel.compiled_kernels`` and
``prog.compile_kernel``/``launch_kernel``; tisim pins Taichi 1.7.x, and if these
names are missing the launcher falls back to the normal call and says so once (a
``RuntimeWarning``; :attr:`Launcher.fast` tells which path a launcher takes).  Only used on
the CPU backend: on CUDA, host arrays are staged by Taichi's own path, which this launcher
does not replicate, so CUDA always takes Taichi's call.
"""

import warnings
import weakref
from ctypes import addressof, c_char

import numpy as np

from . import backend
from .compiling import timed_first_call

try:  # Taichi 1.7's internals; without them every call takes Taichi's own path
    from taichi.lang import impl as _impl
    from taichi.types import primitive_types as _primitive_types
except ImportError:  # pragma: no cover - a Taichi without these modules
    _impl = _primitive_types = None

__all__ = ["Launcher", "Variants", "data_address"]


def data_address(array: np.ndarray) -> int:
    """The address of ``array``'s first byte: ``array.ctypes.data``, which costs 1 us a read (numpy builds a
    Python ``_ctypes`` object for it), read through the buffer protocol in 0.35 us; a read-only or empty
    array (which ``from_buffer`` refuses) takes ``ctypes.data``."""
    try:
        return addressof(c_char.from_buffer(array))
    except (TypeError, ValueError):  # read-only (TypeError) or of no bytes (ValueError)
        return array.ctypes.data


class Launcher:
    """Wrap a ``@ti.kernel`` whose every argument is a C-contiguous numpy array.

    Each call site passes arrays of fixed ndim and of the running precision, so the
    compiled kernel is keyed on the backend's generation alone (a new ``tisim.init``
    recompiles).  The launch context is built once and refilled on every call.

    ``keep_arguments``: an argument that is the very array object of the previous call, of the same
    shape, is not set again (the context keeps it; 2-4 us an argument).  Only for callers whose arrays are their own
    and never resized in place (the closed loop's state, passed to every chunk of a run): an array
    object is recognised by a weak reference, so its memory is not kept alive, and a new array at a
    recycled address is set anew.
    """

    def __init__(self, kernel, *, keep_arguments: bool = False) -> None:
        self._kernel = kernel
        self._entry = None  # (generation, context, compiled kernel, program, element dims)
        self._fast = True
        self._called = None  # the backend generation of this launcher's first call (its compile)
        self._keep = keep_arguments
        self._last: list = []  # keep_arguments: (weak reference, shape) of each array the context holds, or None

    def __call__(self, *arrays: np.ndarray) -> None:
        entry = self._entry
        if entry is not None and entry[0] == backend.generation():
            _, context, compiled, prog, element_dims = entry
            last = self._last if self._keep else None
            for index, array in enumerate(arrays):
                if last is not None:
                    held = last[index]
                    if held is not None and held[0]() is array and held[1] == array.shape:
                        continue
                    last[index] = (weakref.ref(array), array.shape)
                # the array's own shape, without the element dims of a vector/matrix dtype (as Taichi does)
                shape = array.shape[: array.ndim - element_dims[index]] if element_dims[index] else array.shape
                context.set_arg_external_array_with_shape((index,), data_address(array), array.nbytes, shape, 0)
            prog.launch_kernel(compiled, context)
            return
        runtime = backend.ensure_initialized()
        if self._called != backend.generation():
            # compiles (LLVM makes the machine code at the first launch), runs, checks the arguments: on
            # the compile clock (tisim.core.compiling), which a run's compile_s reads
            self._called = backend.generation()
            timed_first_call(self._kernel, *arrays)
        else:  # Taichi's own path (CUDA, or after a fallback): compiled already
            self._kernel(*arrays)
        if self._fast and runtime.arch == "cpu":
            self._entry = self._capture(arrays)
            self._last = [None] * len(arrays)  # the next call sets every argument into the new context

    @property
    def fast(self) -> bool:
        """Whether calls take the captured fast path (False after a fallback, and before the first call)."""
        return self._entry is not None and self._entry[0] == backend.generation()

    def _fall_back(self, why: str) -> None:
        self._fast = False
        warnings.warn(f"tisim's fast kernel launcher is off ({why}): calls take Taichi's own path, about 10 us"
                      " slower per call; results are the same", RuntimeWarning, stacklevel=4)

    def _capture(self, arrays):
        if _impl is None:
            self._fall_back("this Taichi has no taichi.lang.impl")
            return None
        impl, primitive_types = _impl, _primitive_types
        try:
            primal = self._kernel._primal
            key = primal.ensure_compiled(*arrays)
            t_kernel = primal.compiled_kernels[key]
            prog = impl.get_runtime().prog
            compiled = prog.compile_kernel(prog.config(), prog.get_device_caps(), t_kernel)
            context = t_kernel.make_launch_context()
            element_dims = []
            for argument in primal.arguments:
                dtype = getattr(argument.annotation, "dtype", None)
                element_dims.append(0 if dtype is None or id(dtype) in primitive_types.type_ids else dtype.ndim)
        except (AttributeError, KeyError, TypeError, ImportError) as error:  # a Taichi without these internals
            self._fall_back(f"Taichi internals changed: {type(error).__name__}: {error}")
            return None
        if len(element_dims) != len(arrays) or any(a.ndim <= e for a, e in zip(arrays, element_dims, strict=True)):
            self._fall_back("a kernel argument that is not a plain ndarray")
            return None
        return backend.generation(), context, compiled, prog, tuple(element_dims)


class Variants:
    """A kernel built twice, serialised and parallel: the CPU runs batches below ``serial_below``
    on one thread (the pool's wake-up costs more than it gives them); CUDA always runs parallel.
    ``keep_arguments``: see :class:`Launcher`."""

    def __init__(self, make, serial_below: int, *, keep_arguments: bool = False) -> None:
        self.serial = Launcher(make(True), keep_arguments=keep_arguments)
        self.parallel = Launcher(make(False), keep_arguments=keep_arguments)
        self.serial_below = serial_below

    def __call__(self, batch: int, *arrays: np.ndarray) -> None:
        serial = batch < self.serial_below and backend.ensure_initialized().arch == "cpu"
        (self.serial if serial else self.parallel)(*arrays)
