"""tisim: adaptive boundary control of PDEs with neural-operator gain kernels, for two plant classes:
reaction-diffusion (u_t = u_xx + lambda(x) u) and transport with recirculation (u_t = u_x + beta(x) u(0, t)).

Numerics run in Taichi; :func:`init` picks the backend (nothing starts Taichi at import, and nothing
imports it: each public name is loaded on first use).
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

import importlib  # noqa: E402

from ._version import __version__  # noqa: E402
from .core.lazy import submodule  # noqa: E402
from .errors import deprecated  # noqa: E402

# Public names are imported on first use (PEP 562), so that ``import tisim`` (and ``tisim --help``)
# loads neither Taichi nor the loop: each name -> (its module, its attribute; None for a module).
_EXPORTS = {
    "init": ("core.backend", "init"),
    "Grid": ("core.grid", "Grid"),
    "max_stable_dt": ("core.grid", "max_stable_dt"),
    "solve_kernel": ("core.kernel", "solve_kernel"),
    "solve_kernel_boundary": ("core.kernel", "solve_kernel_boundary"),
    "SCHEMES": ("core.kernel", "SCHEMES"),
    "solve_transport_kernel": ("core.transport", "solve_transport_kernel"),
    "PlantStepper": ("core.plant", "PlantStepper"),
    "QUADRATURES": ("core.transforms", "QUADRATURES"),
    "backstepping_transform": ("core.transforms", "backstepping_transform"),
    "adjoint_integral": ("core.transforms", "adjoint_integral"),
    "ClosedLoop": ("loop.closed_loop", "ClosedLoop"),
    "SOURCE_NAMES": ("loop.closed_loop", "SOURCE_NAMES"),
    "PLANT_NAMES": ("loop.plants", "PLANT_NAMES"),
    "simulate": ("loop.simulate", "simulate"),
    "SimulationResult": ("loop.simulate", "SimulationResult"),
    "families": ("core.families", None),
    "validation": ("testing.validation", None),
}

#: Old public names -> their new ones (issue 29's renames).
_RENAMED = {"BACKENDS": "SOURCE_NAMES"}


def __getattr__(name: str):
    if name in _RENAMED:  # an old name, kept for one release: warns
        deprecated(f"{__name__}.{name}", f"{__name__}.{_RENAMED[name]}")
        return __getattr__(_RENAMED[name])
    entry = _EXPORTS.get(name)
    if entry is None:  # a subpackage (tisim.core after a bare import tisim), else AttributeError
        return submodule(__name__, name)
    module = importlib.import_module(f"{__name__}.{entry[0]}")
    value = module if entry[1] is None else getattr(module, entry[1])
    globals()[name] = value  # looked up once
    return value


def __dir__() -> list[str]:
    return sorted(set(globals()) | set(_EXPORTS))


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
