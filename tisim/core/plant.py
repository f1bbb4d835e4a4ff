"""Batched explicit (FTCS) stepping of the reaction-diffusion plant.

    u_t = u_xx + lambda(x) u,   u(0, t) = 0,   u(1, t) = U(t)
    u_j^{n+1} = u_j^n + (dt/dx^2)(u_{j-1}^n - 2 u_j^n + u_{j+1}^n) + dt lambda_j u_j^n   (0 < j < N-1)

then ``u_0^{n+1} = 0`` and ``u_{N-1}^{n+1} = U^{n+1}``.  At t = 0 the state may
be anything (the seed starts from u = 20 at every node, x = 0 included).

Parallelism: one thread per plant, each thread advancing its plant through all
the steps of a launch; the interior update runs in place with two carried
values, so a plant needs no scratch memory.
"""

import math

import numpy as np
import taichi as ti

from ..errors import InputError, NonFiniteError
from . import checks
from .backend import ensure_initialized
from .grid import Grid
from .options import as_integer
from .spread import spread_factor

__all__ = ["PlantStepper", "ftcs_interior", "LAUNCH_STEPS"]

#: the most steps one launch takes (its step counter is a 32-bit kernel argument)
LAUNCH_STEPS = 2**31 - 1


@ti.func
def ftcs_interior(u: ti.template(), lam: ti.template(), b, n, ratio, dt):
    """One FTCS step of the interior of plant ``b`` in place (``ratio = dt / dx^2``); returns the max and
    the sum of |u_j| over the new interior, j = 1 .. n - 2 in order, of the stored values (the stop test's,
    taken in the same pass; a caller that drops them pays nothing: the compiler removes them)."""
    left = u[b, 0]
    middle = u[b, 1]
    peak, size = 0.0, 0.0
    for j in range(1, n - 1):
        right = u[b, j + 1]
        u[b, j] = middle + ratio * (left - 2.0 * middle + right) + dt * lam[b, j] * middle
        peak = ti.max(peak, ti.abs(u[b, j]))  # the stored value (rounded to the state's precision)
        size += ti.abs(u[b, j])
        left = middle
        middle = right
    return peak, size


@ti.kernel
def _advance(u: ti.types.ndarray(ndim=2), lam: ti.types.ndarray(ndim=2),
             boundary: ti.types.ndarray(ndim=2), steps: ti.i32, ratio: float, dt: float):
    # Parallel over plants (spread outer loop); each thread runs all `steps` of its plant.
    batch, n = u.shape[0], u.shape[1]
    per_step = boundary.shape[1] > 1
    spread = spread_factor(batch)
    for task in range(batch * spread):
        if task % spread == 0:
            b = task // spread
            for s in range(steps):
                ftcs_interior(u, lam, b, n, ratio, dt)
                u[b, 0] = 0.0
                u[b, n - 1] = boundary[b, s] if per_step else boundary[b, 0]


class PlantStepper:
    """Advances B plants ``u_t = u_xx + lambda_b(x) u`` with explicit FTCS, many steps per launch.

    Args:
        grid: a :class:`~tisim.core.grid.Grid` with ``dt``; dt is checked against the stability
            bound for the most negative ``lam`` value.
        lam: lambda(x) on the grid, shape (N,) (shared by all plants) or (B, N).

    Good values: ``PlantStepper(Grid(101, dt=1e-5), lam=np.full(101, 25.0))``.
    """

    def __init__(self, grid: Grid, lam) -> None:
        runtime = ensure_initialized()
        self.grid = grid
        self.lam, _ = checks.as_profile_batch(lam, "lam", runtime.dtype, nx=grid.nx)
        grid.check_dt(lambda_min=float(self.lam.min()))
        self._dtype = runtime.dtype

    @property
    def batch(self) -> int:
        return self.lam.shape[0]

    def advance(self, u: np.ndarray, steps: int, boundary=0.0) -> np.ndarray:
        """Advance ``u`` (B, N), in place, by ``steps`` steps and return it.

        ``boundary`` is U at each new time level: a number, shape (B,) (held), or
        (B, steps) (one value per step).  ``u`` must be a C-contiguous array of the
        running precision (use :meth:`initial_state` to make one).  Any count is exact (counts past
        2^31 are launched in pieces); a state that overflows to inf/NaN raises
        :class:`~tisim.errors.NonFiniteError` instead of being returned.
        """
        if not isinstance(u, np.ndarray) or u.dtype != self._dtype or not u.flags.c_contiguous:
            raise InputError(f"u must be a C-contiguous {np.dtype(self._dtype).name} numpy array; "
                             "make one with PlantStepper.initial_state(u0)")
        batch = self.batch if self.batch > 1 else u.shape[0]
        if u.shape != (batch, self.grid.nx):
            raise InputError(f"u must have shape {(batch, self.grid.nx)}, got {u.shape}")
        steps = as_integer(steps, "steps", 0)  # a Python int: a count beyond 2^31 is launched in pieces, never wrapped
        values = checks.as_real_array(boundary, "boundary", self._dtype)
        per_step = False
        if values.ndim == 0:
            values = np.full((batch, 1), values, dtype=self._dtype)
        elif values.shape == (batch,):
            values = values.reshape(batch, 1).copy()
        elif values.shape == (batch, steps):
            per_step = True
        else:
            raise InputError(f"boundary must be a number, shape ({batch},) or ({batch}, {steps}), got {values.shape}")
        lam = self.lam if self.lam.shape[0] == batch else np.repeat(self.lam, batch, axis=0)
        ratio, dt = self.grid.dt / self.grid.dx**2, self.grid.dt
        for start in range(0, steps, LAUNCH_STEPS):  # the kernel's step counter is 32-bit
            count = min(LAUNCH_STEPS, steps - start)
            piece = np.ascontiguousarray(values[:, start:start + count]) if per_step else values
            _advance(u, lam, piece, count, ratio, dt)
        if steps and not math.isfinite(float(u.sum())):
            self._refuse_non_finite(u, steps)
        return u

    def _refuse_non_finite(self, u: np.ndarray, steps: int) -> None:
        bad = np.flatnonzero(~np.isfinite(u).all(axis=1))
        if bad.size == 0:  # finite entries whose sum overflows: still beyond what f64 holds
            bad = np.flatnonzero(~np.isfinite(np.abs(u).sum(axis=1)))
        lam_max = float(self.lam.max())
        raise NonFiniteError(
            f"plant(s) {bad.tolist()[:10]} overflowed to inf/NaN within {steps} steps (t = {steps * self.grid.dt:.3g}):"
            f" with lambda up to {lam_max:.3g} the state grows like exp({lam_max:.3g} t); advance fewer steps,"
            " apply a control, or lower lambda (u now holds the non-finite values)")

    def initial_state(self, u0, batch: int | None = None) -> np.ndarray:
        """A fresh state array (B, N) from ``u0``: a number, (N,) or (B, N)."""
        batch = self.batch if batch is None else as_integer(batch, "batch", 1)
        values = checks.as_real_array(u0, "u0", self._dtype)
        if values.ndim == 0:
            return np.full((batch, self.grid.nx), values, dtype=self._dtype)
        if values.shape not in ((self.grid.nx,), (batch, self.grid.nx)):
            raise InputError(f"u0 must be a number, shape ({self.grid.nx},) or ({batch}, {self.grid.nx}), got shape"
                             f" {values.shape}")
        return np.ascontiguousarray(np.broadcast_to(values, (batch, self.grid.nx)), dtype=self._dtype).copy()
