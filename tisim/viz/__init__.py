"""Viewing: Rerun recordings (the only subpackage that imports rerun).

Public names are re-exported (``from tisim.viz import record_simulation``), each imported on first
use: ``import tisim.viz`` does not load rerun.
"""

from ..core.lazy import lazy_exports

_EXPORTS = {"record_simulation": "recording", "HEATMAP_FRAMES": "recording", "check_recording": "viewer"}
__all__ = sorted(_EXPORTS)
__getattr__, __dir__ = lazy_exports(__name__, _EXPORTS)
