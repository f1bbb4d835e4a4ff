"""The adaptive closed loop: its Taichi kernels, the ``ClosedLoop`` class, scenarios and ``simulate``.

Public names are re-exported (``from tisim.loop import ClosedLoop``); the function ``simulate`` is
``tisim.simulate`` (``tisim.loop.simulate`` is its module).
"""

from ..core.lazy import lazy_exports

_EXPORTS = {
    "ClosedLoop": "closed_loop", "LoopLogs": "closed_loop", "SimulationResult": "simulate",
    "resolve": "scenario", "load_scenario": "scenario", "ScenarioError": "scenario",
}
__all__ = sorted(_EXPORTS)
__getattr__, __dir__ = lazy_exports(__name__, _EXPORTS)
