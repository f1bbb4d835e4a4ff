"""Neural operators (torch): the DeepONet and the FNO, their model directories, and the trainer.

Public names are re-exported (``from tisim.neural import load_operator, train``), each imported on
first use: ``import tisim.neural`` does not load torch. It pins torch's CPU kernels to AVX2 before
torch's first operation (:mod:`tisim.core.cpu_kernels`: one instruction set's arithmetic on every x86-64 CPU).
"""

from ..core.cpu_kernels import pin
from ..core.lazy import lazy_exports

pin()

_EXPORTS = {
    "DeepONet": "operator", "ARCHITECTURES": "operator", "load_operator": "operator", "save_operator": "operator",
    "OperatorError": "operator", "FNO": "fno", "Trainer": "training", "TrainingPlan": "training", "PLANS": "training",
    "train": "training", "evaluate": "training",
}
__all__ = sorted(_EXPORTS)
__getattr__, __dir__ = lazy_exports(__name__, _EXPORTS)
