"""Datasets of (lambda_hat, kernel) pairs: the zarr store, its torch Dataset, and generation.

``from tisim.data import KernelStore``: the store's names come with the package, the torch view
(which imports torch) on first use; generation is :func:`tisim.data.generate.generate`.
"""

from .store import CODECS, FORMAT, DatasetError, KernelStore, pack_triangle, triangle_size, unpack_triangle

__all__ = ["KernelStore", "DatasetError", "FORMAT", "CODECS", "pack_triangle", "unpack_triangle", "triangle_size",
           "KernelTorchDataset"]


def __getattr__(name: str):
    if name == "KernelTorchDataset":
        from .torch_dataset import KernelTorchDataset

        return KernelTorchDataset
    raise AttributeError(f"module {__name__!r} has no attribute {name!r}")
