"""tisim: adaptive boundary control of reaction-diffusion PDEs with neural-operator gain kernels.

Numerics run in Taichi; :func:`init` picks the backend (nothing starts Taichi at import).
"""

import os

# Taichi prints a banner line at import; tisim's commands print their own output (set
# ENABLE_TAICHI_HEADER_PRINT=1 to see it again).
os.environ.setdefault("ENABLE_TAICHI_HEADER_PRINT", "False")

from ._version import __version__  # noqa: E402
from .core import families  # noqa: E402
from .core.backend import init  # noqa: E402
from .core.grid import Grid, max_stable_dt  # noqa: E402
from .core.kernel import SCHEMES, solve_kernel, solve_kernel_boundary  # noqa: E402
from .core.plant import PlantStepper  # noqa: E402
from .core.transforms import QUADRATURES, adjoint_integral, backstepping_transform  # noqa: E402
from .loop.closed_loop import BACKENDS, ClosedLoop  # noqa: E402
from .loop.simulate import SimulationResult, simulate  # noqa: E402
from .testing import validation  # noqa: E402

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
