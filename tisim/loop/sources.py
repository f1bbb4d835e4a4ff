"""Kernel sources: where the closed loop's gain kernel k_hat comes from, and what the step needs for it.

    FdSweep(every)          the FD sweep of lambda_hat, every ``every`` steps (1: swept on the fly, nothing stored)
    Fixed("frozen"|"exact") one kernel per plant, solved once: of lambda_hat(0), or of the true lambda
    Supplied(fn, every)     a callable lambda_hat (B, N) -> kernels (B, N, N) (a neural operator), its
                            triangles written into the loop's stored kernels every ``every`` steps
    Open()                  no kernel: U = 0 (FTCS and the boundary input only)
    Perturbed(source, eps, phi)     an FdSweep's kernel, perturbed after every sweep (the margin experiment)

Each source answers what the step and the run need: the step's compile-time kernel mode
(:data:`tisim.loop.passes.BEHAVIOURS`), whether the estimate adapts and the controller acts, the
refresh period, what it stores per plant (the memory estimate), the kernels it would use for
given estimates (the reference error, the recordings), and the host's part (solving a fixed
kernel at a reset, calling a supplied function).  :func:`source_of` is the one place the
scenario's ``kernel.source`` names (:data:`SOURCE_NAMES`) become sources.  (Until this release
the key and the names were ``kernel.backend`` and ``BACKENDS``; "backend" now means only where
the numerics run: Taichi's arch, :mod:`tisim.core.backend`.)
"""

from __future__ import annotations

import warnings
from collections.abc import Callable
from dataclasses import dataclass

import numpy as np

from ..core.options import INT32_MAX, as_integer
from ..errors import InputError, deprecated, renamed_module_names

__all__ = ["SOURCE_NAMES", "KernelSource", "FdSweep", "Fixed", "Supplied", "Open", "Perturbed", "Perturbation",
           "source_of", "stored_memory_per_plant"]

#: The scenario's kernel.source names: fd (sweep), frozen (k of lambda_hat(0)), exact (k of lambda),
#: open (U = 0), neural (a Python callable lambda_hat (B, N) -> kernels (B, N, N)).
SOURCE_NAMES = ("fd", "frozen", "exact", "open", "neural")
__getattr__ = renamed_module_names(__name__, {"BACKENDS": ("SOURCE_NAMES", SOURCE_NAMES)})


def _period(every) -> int:
    return as_integer(every, "update_every", 1, INT32_MAX, "the step counter is 32-bit")


def stored_memory_per_plant(cells: int, components: int, itemsize: int = 8) -> int:
    """Bytes a stored kernel takes per plant: the host's arrays and the lane field's cells (``cells``
    values each: N^2 for a kernel on the triangle, N for one of one variable), ``components`` of each
    (1: the kernel; 2: and a perturbed loop's phi), plus eps and the flag."""
    return components * 2 * cells * itemsize + (2 * itemsize if components == 2 else 0)


class KernelSource:
    """What every source answers (the defaults: a source that stores nothing and has no host part)."""

    name = ""  #: the source's name (for a source of the scenario, its kernel.source name)
    mode = "swept"  #: the step's compile-time kernel mode (:data:`tisim.loop.passes.BEHAVIOURS`)
    every = 1  #: steps between kernel updates
    adapts = True  #: the update law runs (lambda_hat changes)
    controls = True  #: the control law runs (U from k(1, .))
    components = 0  #: stored (N, N) arrays per plant: 0, 1 (the kernel) or 2 (and phi)
    refreshes_on_host = False  #: Python writes the stored kernels every ``every`` steps (:meth:`refresh`)

    @property
    def stored(self) -> bool:
        return self.components > 0

    @property
    def scenario_name(self) -> str:
        """The scenario's name of this source (:data:`SOURCE_NAMES`): its :attr:`name`, but for a source that
        is an option of another (:class:`Perturbed`: the fd source's)."""
        return self.name

    def memory_per_plant(self, *, cells: int, itemsize: int = 8) -> int:
        """Bytes of stored kernels per plant of ``cells`` values (0 for a source that stores none)."""
        return stored_memory_per_plant(cells, self.components, itemsize) if self.components else 0

    def initial_lambda_hat(self, lambda_hat0: np.ndarray, lam: np.ndarray) -> np.ndarray:
        """The estimate a (re)started plant runs with."""
        return lambda_hat0

    def kernels(self, loop, lambda_hat: np.ndarray, plants: np.ndarray) -> np.ndarray:
        """The kernels (len(plants), *kernel_shape) this source uses when the estimates of ``plants`` are ``lambda_hat``."""
        return loop.plant.solve(lambda_hat, loop.scheme)

    def prepare(self, loop, run, plants: np.ndarray, step: int) -> None:
        """The stored kernels of the (re)started ``plants`` at ``step``, where the step would not make them."""

    def refresh(self, loop, run, step: int) -> None:
        """The host's kernel update at ``step`` (sources with :attr:`refreshes_on_host`)."""

    def check(self, batch: int, nx: int, kernel_shape: tuple = ()) -> None:
        """Refuse a source that does not fit B plants on N nodes with kernels of ``kernel_shape`` each."""

    def __repr__(self) -> str:
        return f"{type(self).__name__}(every={self.every})"


def _solve_into(loop, run, plants: np.ndarray, step: int) -> None:
    """The class's solver's kernels of the plants' current estimates into the run's stored kernels; a
    plant whose kernel overflows is stopped and flagged (kernel_failed)."""
    if not plants.size:
        return
    run.kernels[plants] = loop.plant.solve_fast(np.ascontiguousarray(run.lambda_hat[plants]), loop.scheme_id)
    bad = np.zeros(run.batch, dtype=bool)
    bad[plants] = ~np.isfinite(run.kernels[plants].reshape(len(plants), -1)).all(axis=1)
    run.stop_failed(bad, step, loop.source.name)


class FdSweep(KernelSource):
    """The FD sweep of lambda_hat every ``every`` steps: swept on the fly, fused with the transforms
    and nothing stored (``every = 1``), or swept into the stored kernel at update steps and read in
    between (``every > 1``, or ``store=True``: the same bits as on the fly)."""

    name = "fd"

    def __init__(self, every: int = 1, *, store: bool = False) -> None:
        self.every = _period(every)
        self.mode = "periodic" if store or self.every > 1 else "swept"
        self.components = 1 if self.mode == "periodic" else 0

    def prepare(self, loop, run, plants, step):
        if self.components and step % self.every:  # mid-period: the step reads before it sweeps again
            _solve_into(loop, run, plants, step)


class Fixed(KernelSource):
    """One kernel per plant, solved once (and at each reset): ``"frozen"``, the kernel of
    lambda_hat(0), no adaptation; ``"exact"``, the kernel of the true lambda (lambda_hat = lambda)."""

    mode = "read"
    adapts = False
    components = 1

    def __init__(self, which: str) -> None:
        if which not in ("frozen", "exact"):
            raise InputError(f"Fixed takes 'frozen' or 'exact', got {which!r}")
        self.name = which

    def initial_lambda_hat(self, lambda_hat0, lam):
        return lam if self.name == "exact" else lambda_hat0

    def kernels(self, loop, lambda_hat, plants):
        return loop.plant.solve((loop.lam if self.name == "exact" else loop.lambda_hat0)[plants], loop.scheme)

    def prepare(self, loop, run, plants, step):
        _solve_into(loop, run, plants, step)

    def __repr__(self) -> str:
        return f"Fixed({self.name!r})"


class Supplied(KernelSource):
    """A callable ``fn(lambda_hat (B, N)) -> kernels (B, N, N)`` (a neural operator's
    ``kernel_function()``), asked every ``every`` steps for the running plants (stopped ones get
    the kernel of their lambda_hat(0)); with an ``into(lambda_hat, out)`` method it writes straight
    into the loop's stored kernels.  A plant whose kernel is not finite is stopped and flagged
    (kernel_failed), the others go on.  ``lambda_hat_range`` (low, high), each (N,): the estimates
    the model was trained on; a plant whose estimate leaves it at a refresh is flagged (out_of_range)."""

    name = "neural"
    mode = "read"
    components = 1
    refreshes_on_host = True

    def __init__(self, fn: Callable[[np.ndarray], np.ndarray], every: int = 1, *, lambda_hat_range=None) -> None:
        if not callable(fn):
            raise InputError("source 'neural' needs kernel_function (lambda_hat (B, N) -> kernels (B, N, N))")
        self.fn, self.every = fn, _period(every)
        self.kernel_shape: tuple = ()  # set by check(): (N, N) or (N,)
        self.lambda_hat_range = None
        if lambda_hat_range is not None:
            low, high = (np.asarray(v, dtype=np.float64) for v in lambda_hat_range)
            if not (np.isfinite(low).all() and np.isfinite(high).all() and (low <= high).all()):
                raise InputError("lambda_hat_range must be finite (low, high) with low <= high")
            self.lambda_hat_range = (low, high)

    def check(self, batch, nx, kernel_shape=()):
        self.kernel_shape = tuple(kernel_shape) or (nx, nx)
        if self.lambda_hat_range is not None:
            self.lambda_hat_range = tuple(np.broadcast_to(v, (nx,)) for v in self.lambda_hat_range)

    def call(self, lambda_hat: np.ndarray, out: np.ndarray | None = None) -> np.ndarray:
        """The function's kernels for ``lambda_hat`` (B, N), shape-checked; written into ``out`` when given."""
        writer = getattr(self.fn, "into", None)
        if out is not None and writer is not None:
            writer(lambda_hat, out)
            return out
        kernels = np.asarray(self.fn(lambda_hat))
        if kernels.dtype.kind not in "fiu":  # complex, bool, object, text: no kernel (a cast would drop a part)
            raise InputError(f"kernel_function returned dtype {kernels.dtype}; it must return real kernels (float)")
        expected = (lambda_hat.shape[0], *self.kernel_shape)
        if kernels.shape != expected:
            raise InputError(f"kernel_function returned shape {kernels.shape}, expected {expected}")
        if out is not None:
            out[:] = kernels
            return out
        return kernels

    def kernels(self, loop, lambda_hat, plants):
        full = np.repeat(loop.lambda_hat0[:1], loop.batch, axis=0)  # the function takes the whole batch
        full[plants] = lambda_hat
        return self.call(full)[plants]

    def prepare(self, loop, run, plants, step):
        """(Re)started plants mid-period get the function's kernel of their initial estimate at once; the
        other plants keep the kernels of the last refresh (a refresh at a period's start makes them all)."""
        if step % self.every and len(plants):
            self.refresh(loop, run, step, plants)

    def refresh(self, loop, run, step, plants=None):
        """Every plant's kernel at ``step`` (or only those of ``plants``: the function still sees the whole
        batch, and only their rows are kept)."""
        chosen = np.ones(run.batch, dtype=bool) if plants is None else np.isin(np.arange(run.batch), plants)
        stopped = run.stopped[:, None]
        lambda_hat = np.where(stopped, loop.lambda_hat0, run.lambda_hat) if stopped.any() else run.lambda_hat
        if self.lambda_hat_range is not None:  # the model is asked about an estimate it never saw
            low, high = self.lambda_hat_range
            outside = ((run.lambda_hat < low) | (run.lambda_hat > high)).any(axis=1)
            new = outside & ~stopped[:, 0] & (run.out_of_range_step < 0) & chosen
            run.out_of_range_step[new] = step
        if plants is None:
            kernels = self.call(lambda_hat, out=run.kernels)
        else:
            run.kernels[chosen] = self.call(lambda_hat)[chosen]
            kernels = run.kernels
        failed = ~np.isfinite(kernels.reshape(run.batch, -1)).all(axis=1) & ~stopped[:, 0] & chosen
        run.stop_failed(failed, step, self.name)

    def __repr__(self) -> str:
        return f"Supplied({getattr(self.fn, '__name__', type(self.fn).__name__)}, every={self.every})"


class Open(KernelSource):
    """No kernel: U = 0 plus the boundary input (the step runs FTCS only)."""

    name = "open"
    mode = "absent"
    adapts = False
    controls = False

    def kernels(self, loop, lambda_hat, plants):
        return np.zeros((len(plants), *loop.plant.kernel_shape(loop.grid.nx)))

    def __repr__(self) -> str:
        return "Open()"


@dataclass(frozen=True)
class Perturbation:
    """A kernel error applied inside the loop after every FD sweep: k_hat = k_fd + eps ||k_fd||_inf phi.

    ``eps`` (B,): the size relative to ||k_fd||_inf; ``relative`` (B,) bool: phi = k_fd / ||k_fd||_inf
    (k_hat = (1 + eps) k_fd), else ``fields`` (B, N, N) holds phi (its triangle is used).
    """

    eps: np.ndarray
    relative: np.ndarray
    fields: np.ndarray | None = None


class Perturbed(KernelSource):
    """``source``'s FD kernel (an :class:`FdSweep`), perturbed after every sweep:
    k_hat = k_fd + eps ||k_fd||_inf phi, phi the plant's field ``phi`` (B, *kernel_shape), or
    k_fd / ||k_fd||_inf where ``relative`` (B,) is true.  The step sweeps into the stored kernel,
    perturbs it and reads it, so eps = 0 gives the fd loop's bits.  Its own :attr:`name` is
    ``"perturbed"``; its :attr:`scenario_name` is its sweep's (``"fd"``: a perturbation is an option of
    the fd source)."""

    name = "perturbed"
    mode = "perturbed"
    components = 2

    def __init__(self, source: KernelSource, eps, phi=None, relative=None, *, shape=None) -> None:
        if shape is not None:
            deprecated("Perturbed(shape=...)", "Perturbed(source, eps, phi=...) (the field is phi)")
            if phi is not None:
                raise InputError("give phi or shape (its deprecated name), not both")
            phi = shape
        if not isinstance(source, FdSweep):
            raise InputError(f"a kernel perturbation needs the fd source, not {source.name!r}")
        self.source, self.every = source, source.every
        self.eps = np.asarray(eps, dtype=np.float64)
        self.relative = np.asarray(phi is None if relative is None else relative, dtype=bool)
        self.phi = None if phi is None else np.asarray(phi, dtype=np.float64)
        if not np.isfinite(self.eps).all():
            raise InputError("perturbation.eps must be finite")

    @property
    def scenario_name(self) -> str:
        return self.source.scenario_name

    @property
    def shape(self) -> np.ndarray | None:
        """Deprecated name of :attr:`phi` (the perturbation field, not a shape)."""
        deprecated("Perturbed.shape", "Perturbed.phi")
        return self.phi

    def check(self, batch, nx, kernel_shape=()):
        kernel_shape = tuple(kernel_shape) or (nx, nx)
        self.eps = np.broadcast_to(self.eps, (batch,)).copy()
        self.relative = np.broadcast_to(self.relative, (batch,)).copy()
        if self.phi is not None:
            if self.phi.shape != (batch, *kernel_shape) or not np.isfinite(self.phi).all():
                raise InputError(f"perturbation.fields must be finite with shape {(batch, *kernel_shape)},"
                                 f" got {self.phi.shape}")
        elif not self.relative.all():
            raise InputError("perturbation.fields is needed where relative is false")

    @property
    def perturbation(self) -> Perturbation:
        return Perturbation(eps=self.eps, relative=self.relative, fields=self.phi)

    def kernels(self, loop, lambda_hat, plants):
        mask = loop.plant.cell_mask(loop.grid.nx)  # the cells the step reads (the triangle, or every node)
        k = loop.plant.solve(lambda_hat, loop.scheme) * mask
        axes = tuple(range(1, k.ndim))
        index = (slice(None),) + (None,) * (k.ndim - 1)
        sup = np.abs(k).max(axis=axes, keepdims=True)
        eps, relative = self.eps[plants][index], self.relative[plants][index]
        phi = k / np.where(sup > 0, sup, 1.0) if self.phi is None else \
            np.where(relative, k / np.where(sup > 0, sup, 1.0), self.phi[plants] * mask)
        return (k + eps * sup * phi) * mask

    def prepare(self, loop, run, plants, step):
        if step % self.every:  # mid-period: the unperturbed kernel until the next sweep
            _solve_into(loop, run, plants, step)

    def __repr__(self) -> str:
        return f"Perturbed({self.source!r}, eps=..., relative={int(self.relative.sum())} plants)"


def source_of(name: str, *, update_every: int = 1, kernel_function=None, lambda_hat_range=None,
              store_kernels: bool = False, estimate: bool = False) -> KernelSource:
    """The kernel source of a scenario's ``kernel.source`` name (the one place these names are read).
    ``estimate``: a source for the memory estimate only (neural without its function yet)."""
    if name not in SOURCE_NAMES:
        raise InputError(f"unknown kernel source {name!r}; expected one of {list(SOURCE_NAMES)}")
    if name == "fd":
        return FdSweep(update_every, store=store_kernels)
    if name in ("frozen", "exact"):
        return Fixed(name)
    if name == "open":
        return Open()
    if kernel_function is None and estimate:
        kernel_function = _unavailable
    if kernel_function is None:
        raise InputError("source 'neural' needs kernel_function (lambda_hat (B, N) -> kernels (B, N, N))")
    return Supplied(kernel_function, update_every, lambda_hat_range=lambda_hat_range)


def _unavailable(lambda_hat):
    raise InputError("this kernel source was built for a memory estimate only (no kernel_function)")


def warn_failed(name: str, plants: np.ndarray, step: int) -> None:
    """The warning for plants stopped because their kernel is not finite."""
    warnings.warn(f"the {name} kernel is not finite for plant(s) {plants.tolist()[:20]} at step {step};"
                  " those plants are stopped and flagged (kernel_failed), the others go on", RuntimeWarning,
                  stacklevel=4)
