"""tisim: adaptive boundary control of reaction-diffusion PDEs with neural-operator gain kernels.

Numerics run in Taichi; :func:`init` picks the backend (nothing starts Taichi at import).
"""

from . import families, validation
from .backend import init
from .closed_loop import BACKENDS, ClosedLoop
from .grid import Grid, max_stable_dt
from .kernel import SCHEMES, solve_kernel, solve_kernel_boundary
from .plant import PlantStepper
from .simulate import SimulationResult, simulate
from .transforms import QUADRATURES, adjoint_integral, backstepping_transform

__version__ = "0.1.0"

__all__ = [
    "init",
    "Grid",
    "max_stable_dt",
    "solve_kernel",
    "solve_kernel_boundary",
    "SCHEMES",
    "QUADRATURES",
    "PlantStepper",
    "backstepping_transform",
    "adjoint_integral",
    "ClosedLoop",
    "BACKENDS",
    "simulate",
    "SimulationResult",
    "families",
    "validation",
    "__version__",
]
