"""The spatial grid and time step, checked once and never recomputed.

Convention (docs/math.md, section 1): ``nx`` points ``x_j = j / (nx - 1)``, ``j = 0..nx-1``,
both boundaries included, so ``dx = 1 / (nx - 1)``.  Index 0 is the Dirichlet
end ``u(0) = 0``; index ``nx - 1`` is the actuated end ``u(1) = U(t)``.
"""

from __future__ import annotations

from dataclasses import dataclass
from functools import cached_property

import numpy as np

from ..errors import InputError
from .options import INT32_MAX, as_integer, as_real

__all__ = ["Grid", "max_stable_dt", "max_upwind_dt", "DT_BOUNDS"]


def max_stable_dt(nx: int, lambda_min: float = 0.0) -> float:
    """Largest dt for which explicit FTCS on ``nx`` points is stable.

    The amplification factor of mode ``s`` is ``1 - 4 (dt/dx^2) s + dt lambda``
    with ``s in (0, 1]``; it must stay >= -1.  A negative reaction coefficient
    tightens the bound: ``dt <= 2 dx^2 / (4 - min(lambda_min, 0) dx^2)``, which
    is ``dx^2 / 2`` for ``lambda >= 0``.  A positive lambda only adds physical
    growth, so it does not relax the bound here.
    """
    dx = 1.0 / (as_integer(nx, "nx", 3) - 1)
    lam = min(as_real(lambda_min, "lambda_min"), 0.0)
    return 2.0 * dx * dx / (4.0 - lam * dx * dx)


def max_upwind_dt(nx: int, lambda_min: float = 0.0) -> float:
    """Largest dt for which explicit first-order upwind transport on ``nx`` points is stable: the CFL
    bound dt <= dx at unit speed (the recirculation term beta u(0) is a physical source, not a limit)."""
    as_real(lambda_min, "lambda_min")
    return 1.0 / (as_integer(nx, "nx", 3) - 1)


#: Each plant class's explicit stability bound (its scheme's name in the message): one line per class.
DT_BOUNDS = {
    "reaction_diffusion": (max_stable_dt, "explicit (FTCS)"),
    "transport": (max_upwind_dt, "upwind CFL"),
}


@dataclass(frozen=True)
class Grid:
    """``nx`` grid points on [0, 1] and (optionally) the time step ``dt``.

    Good values: ``Grid(nx=101, dt=1e-5)`` (the seed's; ``dx^2/2 = 5e-5``).
    ``dt`` above the explicit stability bound of the plant class ``pde`` (:data:`DT_BOUNDS`) is
    refused here, with the bound in the message, so no run ever starts into NaNs.
    """

    nx: int
    dt: float | None = None
    pde: str = "reaction_diffusion"

    def __post_init__(self) -> None:
        # nx >= 3: both boundaries and one interior point
        object.__setattr__(self, "nx", as_integer(self.nx, "nx", 3, INT32_MAX, "a grid index is 32-bit"))
        if not isinstance(self.pde, str) or self.pde not in DT_BOUNDS:
            raise InputError(f"pde must be one of {list(DT_BOUNDS)}, got {self.pde!r}")
        if self.dt is not None:
            object.__setattr__(self, "dt", as_real(self.dt, "dt", 0.0, low_open=True))
            self.check_dt()

    @property
    def dx(self) -> float:
        return 1.0 / (self.nx - 1)

    @cached_property
    def x(self) -> np.ndarray:
        """The grid points, shape (nx,), float64."""
        return np.linspace(0.0, 1.0, self.nx)

    def max_stable_dt(self, lambda_min: float = 0.0) -> float:
        """The class's bound (:func:`max_stable_dt` for reaction-diffusion, :func:`max_upwind_dt` for transport)."""
        return DT_BOUNDS[self.pde][0](self.nx, lambda_min)

    def check_dt(self, lambda_min: float = 0.0) -> None:
        """Raise :class:`~tisim.errors.InputError` (a ``ValueError``) unless ``dt`` is stable for a reaction term >= ``lambda_min``."""
        if self.dt is None:
            raise InputError("this Grid has no dt; build it as Grid(nx, dt=...) to step a plant")
        bound = self.max_stable_dt(lambda_min)
        if self.dt > bound:
            detail = f", min lambda = {min(lambda_min, 0.0):.6g}" if self.pde == "reaction_diffusion" else ""
            raise InputError(
                f"dt = {self.dt:.6g} is above the {DT_BOUNDS[self.pde][1]} stability bound for nx = {self.nx}"
                f" (dx = {self.dx:.6g}{detail}): the largest stable"
                f" dt is {bound:.6g}. Use dt <= {bound:.6g} or fewer grid points."
            )

    def steps_for(self, duration: float) -> int:
        """Number of steps of size ``dt`` that make up ``duration`` (must divide evenly)."""
        if self.dt is None:
            raise InputError("this Grid has no dt; build it as Grid(nx, dt=...)")
        duration = as_real(duration, "duration", 0.0, low_open=True)
        steps = round(duration / self.dt)
        if steps < 1 or abs(steps * self.dt - duration) > 1e-9 * max(duration, 1.0):
            raise InputError(f"duration {duration} is not a positive whole number of steps dt = {self.dt}")
        return steps
