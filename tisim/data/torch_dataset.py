"""The torch view of a dataset store (imported only when torch is wanted)."""

from __future__ import annotations

import numpy as np
import torch
from torch.utils.data import Dataset, Sampler

from ..core.cpu_kernels import pin
from .store import KernelStore, unpack_triangle

pin()  # torch's CPU kernels are chosen at its first operation, not at its import (tisim.core.cpu_kernels)


class KernelTorchDataset(Dataset):
    """(lambda_hat (N,), kernel (N, N)) float32 pairs, read from the store a chunk at a time (a transport
    store's kernels are (N,): its packed and unpacked rows are the same).

    Rows are read lazily; the most recent zarr chunk of rows is cached, so a sequential
    or shuffled-within-chunk pass reads each chunk once.  Use :meth:`load` for a small
    store that fits in memory.
    """

    def __init__(self, store: KernelStore, indices=None, *, packed: bool = False) -> None:
        self.store = store
        self.packed = packed
        self.indices = np.arange(store.rows) if indices is None else np.asarray(indices, dtype=np.int64)
        self.nx = store.nx
        self.chunk_rows = store.chunk_rows
        self._cache_key = None
        self._cache = None

    def __len__(self) -> int:
        return len(self.indices)

    def _chunk_of(self, row: int):
        key = row // self.chunk_rows
        if key != self._cache_key:
            start = key * self.chunk_rows
            stop = min(start + self.chunk_rows, self.store.rows)
            self._cache = (self.store.lambda_hat(slice(start, stop)), self.store.kernels_packed(slice(start, stop)))
            self._cache_key = key
        return self._cache, row - key * self.chunk_rows

    def __getitem__(self, item: int):
        (lam, packed), offset = self._chunk_of(int(self.indices[item]))
        kernel = packed[offset] if self.packed or self.store.kernel_layout == "line" else \
            unpack_triangle(packed[offset], self.nx)
        return torch.from_numpy(lam[offset].astype(np.float32)), torch.from_numpy(kernel.astype(np.float32))

    def load(self, packed: bool = False) -> tuple[torch.Tensor, torch.Tensor]:
        """All pairs at once as tensors (B, N) and (B, N, N), or packed triangles (B, N (N+1)/2); a
        transport store's kernels (B, N) either way."""
        order = np.argsort(self.indices)
        lam = self.store.lambda_hat(self.indices[order])
        kernels = (self.store.kernels_packed if packed else self.store.kernels)(self.indices[order])
        inverse = np.empty_like(order)
        inverse[order] = np.arange(len(order))
        return (torch.from_numpy(lam[inverse].astype(np.float32)), torch.from_numpy(kernels[inverse].astype(np.float32)))


class ChunkShuffleSampler(Sampler):
    """Shuffles the order of the store's chunks and the rows within each chunk, so that a
    shuffled epoch over a store larger than memory still reads every chunk once."""

    def __init__(self, dataset: KernelTorchDataset, generator: torch.Generator) -> None:
        self.dataset, self.generator = dataset, generator
        chunks = dataset.indices // dataset.chunk_rows
        self.groups = [np.flatnonzero(chunks == c) for c in np.unique(chunks)]

    def __len__(self) -> int:
        return len(self.dataset)

    def __iter__(self):
        for g in torch.randperm(len(self.groups), generator=self.generator).tolist():
            group = self.groups[g]
            yield from group[torch.randperm(len(group), generator=self.generator).numpy()].tolist()
