"""Numerics and the shared services under them: the Taichi backend, the grid, lambda families, the
kernel sweep, the plant and the transforms; the option schema and the checks; and the one file
writer (:mod:`tisim.core.files`: atomic writes, the flock writer lock), the output ledger
(:mod:`tisim.core.outputs`), paths and size checks, which every layer above writes through.

Nothing here orchestrates a run or chooses what to write; everything above builds on it.  The public
names below are re-exported (``from tisim.core import Grid``); ``tisim.core.families`` is a module.
"""

from .lazy import lazy_exports

_EXPORTS = {
    "init": "backend", "Grid": "grid", "max_stable_dt": "grid", "SCHEMES": "kernel", "solve_kernel": "kernel",
    "solve_kernel_boundary": "kernel", "PlantStepper": "plant", "QUADRATURES": "transforms",
    "backstepping_transform": "transforms", "adjoint_integral": "transforms", "triangle_rel_l2": "metrics",
}
__all__ = sorted(_EXPORTS)
__getattr__, __dir__ = lazy_exports(__name__, _EXPORTS)
