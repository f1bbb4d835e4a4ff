"""The (lambda_hat, kernel) dataset store: chunked, compressed, appendable zarr; numpy and torch readers.

Layout of a store (a zarr v3 directory)::

    lambda_hat   (M, N)            float64   the estimate at the sample time
    kernel_tri   (M, N (N+1) / 2)  float64   the FD kernel of lambda_hat, lower triangle packed row by row
                                             (float32 with the recipe's dataset.kernel_dtype = "float32")
    lambda_true  (M, N)            float64   the plant's true lambda
    plant_id     (M,)              int64     global plant index (the test split is by plant)
    time         (M,)              float64   sample time
    attrs: format, recipe (resolved), fingerprint, seed, nx, scheme, tisim_version, batches

Commit protocol: a batch's rows are written past the committed end, then
``commit.json`` (rows, batches) is replaced atomically (write + ``os.replace``).
Readers and resumed writers trust ``commit.json`` alone, so a writer killed at any
point loses only its unfinished batch; rows past the committed end are dropped on resume.
"""

from __future__ import annotations

import json
import os
from pathlib import Path

import numpy as np

__all__ = ["DatasetError", "KernelStore", "pack_triangle", "unpack_triangle", "triangle_size", "FORMAT"]

FORMAT = "tisim-kernel-dataset/1"
_ARRAYS = ("lambda_hat", "kernel_tri", "lambda_true", "plant_id", "time")


class DatasetError(ValueError):
    """A store that cannot be read or appended to, with the reason."""


def triangle_size(n: int) -> int:
    return n * (n + 1) // 2


def pack_triangle(k: np.ndarray) -> np.ndarray:
    """(..., N, N) -> (..., N (N+1)/2): the entries j <= i, row by row."""
    n = k.shape[-1]
    rows, cols = np.tril_indices(n)
    return k[..., rows, cols]


def unpack_triangle(packed: np.ndarray, n: int) -> np.ndarray:
    """Inverse of :func:`pack_triangle`; zeros above the diagonal."""
    rows, cols = np.tril_indices(n)
    out = np.zeros(packed.shape[:-1] + (n, n), dtype=packed.dtype)
    out[..., rows, cols] = packed
    return out


def _atomic_write_json(path: Path, payload: dict) -> None:
    tmp = path.with_suffix(".tmp")
    with open(tmp, "w") as handle:
        json.dump(payload, handle)
        handle.flush()
        os.fsync(handle.fileno())
    os.replace(tmp, path)


class KernelStore:
    """Open a dataset store for reading (``mode="r"``) or appending (``mode="a"``).

    Reading: :attr:`rows`, :meth:`lambda_hat`, :meth:`kernels` (unpacked), :meth:`plant_ids`,
    and :class:`tisim.data.torch_dataset.KernelTorchDataset`.  Nothing is loaded until asked for.
    """

    def __init__(self, path: str | Path, mode: str = "r") -> None:
        import zarr

        self.path = Path(path)
        self.mode = mode
        if not (self.path / "zarr.json").exists() or not (self.path / "commit.json").exists():
            raise DatasetError(f"{self.path} is not a tisim dataset store (zarr.json or commit.json missing)")
        try:
            self._group = zarr.open_group(str(self.path), mode="r" if mode == "r" else "r+")
            self.attrs = dict(self._group.attrs)
            self._arrays = {name: self._group[name] for name in _ARRAYS}
            commit = json.loads((self.path / "commit.json").read_text())
            self.rows, self.batches = int(commit["rows"]), int(commit["batches"])
        except DatasetError:
            raise
        except Exception as error:  # zarr raises many kinds for damaged metadata
            raise DatasetError(f"{self.path}: damaged dataset store ({type(error).__name__}: {error})") from None
        if self.attrs.get("format") != FORMAT:
            raise DatasetError(f"{self.path}: unknown format {self.attrs.get('format')!r}, expected {FORMAT!r}")
        self.nx = int(self.attrs["nx"])
        for name, array in self._arrays.items():
            if array.shape[0] < self.rows:
                raise DatasetError(f"{self.path}: array {name} has {array.shape[0]} rows but {self.rows} are committed")

    # -- writing -------------------------------------------------------------------------
    @classmethod
    def create(cls, path: str | Path, *, nx: int, attrs: dict, chunk_rows: int = 500,
               kernel_dtype: str = "float64") -> KernelStore:
        """A new, empty store at ``path`` (which must not exist)."""
        import zarr
        from zarr.codecs import BloscCodec

        path = Path(path)
        if path.exists():
            raise DatasetError(f"{path} already exists")
        group = zarr.open_group(str(path), mode="w")
        compressors = [BloscCodec(cname="zstd", clevel=5, shuffle="shuffle")]
        tri = triangle_size(nx)
        specs = {"lambda_hat": ((0, nx), "f8"), "kernel_tri": ((0, tri), np.dtype(kernel_dtype).str),
                 "lambda_true": ((0, nx), "f8"),
                 "plant_id": ((0,), "i8"), "time": ((0,), "f8")}
        for name, (shape, dtype) in specs.items():
            chunks = (chunk_rows,) + shape[1:]
            group.create_array(name, shape=shape, chunks=chunks, dtype=dtype, compressors=compressors)
        group.attrs.update({"format": FORMAT, "nx": nx, **attrs})
        _atomic_write_json(path / "commit.json", {"rows": 0, "batches": 0})
        return cls(path, mode="a")

    def truncate_to_commit(self) -> None:
        """Drop rows past the committed end (left by a writer that was killed)."""
        for array in self._arrays.values():
            if array.shape[0] != self.rows:
                array.resize((self.rows,) + array.shape[1:])

    def append_batch(self, data: dict[str, np.ndarray]) -> None:
        """Write one batch's rows past the committed end, then commit them atomically."""
        if self.mode == "r":
            raise DatasetError("store opened read-only")
        count = len(data["plant_id"])
        start, end = self.rows, self.rows + count
        for name in _ARRAYS:
            array = self._arrays[name]
            values = np.asarray(data[name])
            if values.shape[1:] != array.shape[1:] or values.shape[0] != count:
                raise DatasetError(f"batch array {name} has shape {values.shape}, expected ({count}, *{array.shape[1:]})")
            array.resize((end,) + array.shape[1:])
            array[start:end] = values
        _atomic_write_json(self.path / "commit.json", {"rows": end, "batches": self.batches + 1})
        self.rows, self.batches = end, self.batches + 1

    # -- reading -------------------------------------------------------------------------
    def _read(self, name: str, index) -> np.ndarray:
        array = self._arrays[name]
        if isinstance(index, slice):
            start, stop, step = index.indices(self.rows)
            selection = (slice(start, stop, step),)
        else:
            index = np.asarray(index)
            if index.size and (index.min() < 0 or index.max() >= self.rows):
                raise IndexError(f"row index out of range [0, {self.rows})")
            selection = (index,)
        try:
            return array.get_orthogonal_selection(selection + (slice(None),) * (array.ndim - 1))
        except Exception as error:  # a damaged chunk: zarr or the codec raise their own errors
            raise DatasetError(f"{self.path}: cannot read {name} ({type(error).__name__}: {error}); the store is damaged") from None

    def lambda_hat(self, index=slice(None)) -> np.ndarray:
        return self._read("lambda_hat", index)

    def lambda_true(self, index=slice(None)) -> np.ndarray:
        return self._read("lambda_true", index)

    def kernels(self, index=slice(None)) -> np.ndarray:
        """Unpacked kernels (M, N, N)."""
        return unpack_triangle(self._read("kernel_tri", index), self.nx)

    def kernels_packed(self, index=slice(None)) -> np.ndarray:
        return self._read("kernel_tri", index)

    def plant_ids(self) -> np.ndarray:
        return self._read("plant_id", slice(None))

    def times(self) -> np.ndarray:
        return self._read("time", slice(None))

    def fingerprint(self) -> str:
        """Identifies the data: recipe fingerprint and committed rows."""
        return f"{self.attrs.get('fingerprint')}:{self.rows}"

    @property
    def chunk_rows(self) -> int:
        """Rows per zarr chunk (a read of one row decodes its whole chunk)."""
        return int(self._arrays["lambda_hat"].chunks[0])

    def nbytes_on_disk(self) -> int:
        return sum(f.stat().st_size for f in self.path.rglob("*") if f.is_file())
