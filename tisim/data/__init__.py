"""Datasets of (lambda_hat, kernel) pairs: the zarr store, its torch Dataset, and generation.

Public names are re-exported (``from tisim.data import KernelStore``), each imported on first use
(zarr and torch load only then).  The generator is ``tisim.data.generate.generate`` (the module
``generate`` shadows a function of the same name here).
"""

from ..core.lazy import lazy_exports

_EXPORTS = {
    "KernelStore": "store", "DatasetError": "store", "pack_triangle": "store", "unpack_triangle": "store",
    "triangle_size": "store", "FORMAT": "store", "CODECS": "store",
    "RECIPES": "generate", "resolve_recipe": "generate", "GenerateReport": "generate",
    "KernelTorchDataset": "torch_dataset",
}
__all__ = sorted(_EXPORTS)
__getattr__, __dir__ = lazy_exports(__name__, _EXPORTS)
