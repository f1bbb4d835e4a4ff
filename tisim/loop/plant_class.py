"""What a plant class answers: the host's half of :class:`PlantClass` (the registry and the list of
the parts are in :mod:`tisim.loop.plants`)."""

from __future__ import annotations

import numpy as np

from ..core import checks
from ..core.grid import Grid

__all__ = ["PlantClass"]


class PlantClass:
    """What a plant class answers (the host's half; the step's half is :meth:`step`)."""

    name = ""  #: the scenario's ``plant.pde``
    coefficient = ""  #: the name of the plant's coefficient (lambda, beta)
    #: how recordings label it: the coefficient's symbol, its estimate's, and the first term of the
    #: Lyapunov functional V (the second is ||coefficient error||^2 / 2 gain)
    labels: dict = {"symbol": "", "estimate": "", "lyapunov": ""}
    schemes: dict = {}  #: kernel rule name -> compile-time code
    quadratures: dict = {}  #: quadrature name -> compile-time code
    default_scheme = ""
    default_quadrature = ""
    components = 0  #: lane vectors per node (the lane field's width)
    #: the scenario's defaults for this class (sections of keys), under the user's values
    scenario_defaults: dict = {}

    def kernel_shape(self, nx: int) -> tuple[int, ...]:
        """One plant's kernel: (N, N) on the triangle, or (N,) for a kernel of one variable."""
        raise NotImplementedError

    def cells(self, nx: int) -> int:
        """Stored values per plant (the kernel's size)."""
        return int(np.prod(self.kernel_shape(nx)))

    def scheme_code(self, scheme: str) -> int:
        return checks.choose(scheme, self.schemes, f"{self.name} kernel scheme")

    def quadrature_code(self, quadrature: str) -> int:
        return checks.choose(quadrature, self.quadratures, f"{self.name} quadrature")

    def step(self, scheme: int, quadrature: int):
        """The step's parts for this rule and quadrature (one compile-time template object)."""
        raise NotImplementedError

    def solve(self, estimate: np.ndarray, scheme: str) -> np.ndarray:
        """Kernels (B, *kernel_shape) of the estimates (B, N), checked (the public solver)."""
        raise NotImplementedError

    def solve_fast(self, estimate: np.ndarray, scheme: int) -> np.ndarray:
        """Kernels (B, *kernel_shape) of C-contiguous estimates in the backend's precision, unchecked
        (non-finite values are the caller's to flag): the loop's host refresh."""
        raise NotImplementedError

    def kernel_error(self, kernels: np.ndarray, reference: np.ndarray) -> np.ndarray:
        """Relative L2 error (B,) of kernels against reference kernels."""
        raise NotImplementedError

    def grid(self, nx: int, dt: float | None = None) -> Grid:
        """The grid of this class (its dt bound checked)."""
        return Grid(nx, dt=dt, pde=self.name)

    def __repr__(self) -> str:
        return f"<plant class {self.name}>"

    def cell_mask(self, nx: int) -> np.ndarray:
        """1 on the stored cells the step reads, 0 elsewhere (a kernel's shape)."""
        return np.ones(self.kernel_shape(nx))
