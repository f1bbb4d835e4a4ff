"""tisim: adaptive boundary control of PDEs with neural-operator gain kernels, for two plant classes:
reaction-diffusion (u_t = u_xx + lambda(x) u) and transport with recirculation (u_t = u_x + beta(x) u(0, t)).

Numerics run in Taichi; :func:`init` picks the backend (nothing starts Taichi at import).
"""

import os

# Taichi prints a banner line at import; tisim's commands print their own output (set
# ENABLE_TAICHI_HEADER_PRINT=1 to see it again).
os.environ.setdefault("ENABLE_TAICHI_HEADER_PRINT", "False")
# Taichi's library aborts the process at import (std::string thrown, rc 134) without HOME unless
# XDG_CACHE_HOME names its cache folder: cron, systemd and some containers run without HOME.
if not os.environ.get("HOME") and not os.environ.get("XDG_CACHE_HOME"):
    import tempfile

    os.environ["XDG_CACHE_HOME"] = os.path.join(tempfile.gettempdir(), f"tisim-cache-{os.getuid()}")

from ._version import __version__  # noqa: E402
from .core import families  # noqa: E402
from .core.backend import init  # noqa: E402
from .core.grid import Grid, max_stable_dt  # noqa: E402
from .core.kernel import SCHEMES, solve_kernel, solve_kernel_boundary  # noqa: E402
from .core.plant import PlantStepper  # noqa: E402
from .core.transforms import QUADRATURES, adjoint_integral, backstepping_transform  # noqa: E402
from .core.transport import solve_transport_kernel  # noqa: E402
from .errors import renamed_module_names  # noqa: E402
from .loop.closed_loop import SOURCE_NAMES, ClosedLoop  # noqa: E402
from .loop.plants import PLANT_NAMES  # noqa: E402
from .loop.simulate import SimulationResult, simulate  # noqa: E402
from .testing import validation  # noqa: E402

__all__ = [
    "init",
    "Grid",
    "max_stable_dt",
    "solve_kernel",
    "solve_kernel_boundary",
    "solve_transport_kernel",
    "PLANT_NAMES",
    "SCHEMES",
    "QUADRATURES",
    "PlantStepper",
    "backstepping_transform",
    "adjoint_integral",
    "ClosedLoop",
    "SOURCE_NAMES",
    "simulate",
    "SimulationResult",
    "families",
    "validation",
    "__version__",
]

__getattr__ = renamed_module_names(__name__, {"BACKENDS": ("SOURCE_NAMES", SOURCE_NAMES)})
