"""End-to-end experiments: the seed experiment, the transport benchmark, the plant sweep, the stability
margin, the operators table and the kernel timing table.

Public names are re-exported (``from tisim.experiments import run_sweep``), each imported on first use.
"""

from ..core.lazy import lazy_exports

_EXPORTS = {"run_seed_experiment": "seed", "run_transport_experiment": "transport", "run_sweep": "sweep",
            "run_margin": "margin", "kernel_timing_table": "timing"}
__all__ = sorted(_EXPORTS)
__getattr__, __dir__ = lazy_exports(__name__, _EXPORTS)
