"""The (lambda_hat, kernel) dataset store: chunked, compressed, appendable zarr; numpy and torch readers.

Layout of a store (a zarr v3 directory)::

    lambda_hat   (M, N)            float64   the estimate at the sample time
    kernel_tri   (M, N (N+1) / 2)  float64   the FD kernel of lambda_hat, lower triangle packed row by row
                                             (float32 with the recipe's dataset.kernel_dtype = "float32")
    lambda_true  (M, N)            float64   the plant's true lambda
    plant_id     (M,)              int64     global plant index (the test split is by plant)
    time         (M,)              float64   sample time
    attrs: format, recipe (resolved), fingerprint, seed, nx, scheme, tisim_version, batches
    commit.json  rows, batches and, per array, the digest of every chunk's committed rows
    writer.lock  while a writer appends (see :class:`tisim.core.files.WriterLock`)

Commit protocol: a batch's rows are written past the committed end, then
``commit.json`` (rows, batches, digests) is replaced atomically.  Readers and resumed
writers trust ``commit.json`` alone, so a writer killed at any point loses only its
unfinished batch; rows past the committed end are dropped on resume.

Integrity: every read decodes whole chunks and compares the sha256 of each chunk's
committed rows (their decoded bytes) with ``commit.json``.  A deleted chunk file (which
zarr would read back as zeros), a changed byte, or a chunk that does not decode is
refused with a :class:`DatasetError` naming the store, the array and the rows;
:meth:`KernelStore.verify` checks the whole store.  Digests of decoded rows (not of the
files) do not depend on the rows a killed writer left past the committed end.
"""

from __future__ import annotations

import contextlib
import hashlib
import json
import logging
import math
import shutil
import warnings
from concurrent.futures import ThreadPoolExecutor
from pathlib import Path

import numpy as np

from ..core.files import atomic_write_json
from ..errors import TisimError, environment_fault

__all__ = ["DatasetError", "KernelStore", "pack_triangle", "unpack_triangle", "triangle_size", "FORMAT"]

FORMAT = "tisim-kernel-dataset/2"
_OLD_FORMATS = ("tisim-kernel-dataset/1",)
_ARRAYS = ("lambda_hat", "kernel_tri", "lambda_true", "plant_id", "time")
_FLOAT_ARRAYS = ("lambda_hat", "kernel_tri", "lambda_true", "time")
_SPAN_BYTES = 64 * 2**20  # decoded bytes per zarr read: whole chunks, at least one
_REGENERATE = "regenerate with the same command after deleting the store"


class DatasetError(TisimError):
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


def _digest(*parts: np.ndarray) -> str:
    """sha256 (128 bits, hex) of the rows' bytes, parts in order (C order: as one concatenated array)."""
    h = hashlib.sha256()
    for part in parts:
        h.update(np.ascontiguousarray(part).view(np.uint8).reshape(-1))
    return h.hexdigest()[:32]


class _QuietAsync(logging.Filter):
    """zarr reads chunks in asyncio tasks; a failing chunk leaves its siblings' tasks to be
    reported as "Task was destroyed but it is pending!": noise after the one error that matters."""

    def filter(self, record: logging.LogRecord) -> bool:
        message = str(record.msg)
        return not message.startswith(("Task was destroyed", "Task exception was never retrieved"))


def _silence_async_noise() -> None:
    logger = logging.getLogger("asyncio")
    if not any(isinstance(f, _QuietAsync) for f in logger.filters):
        logger.addFilter(_QuietAsync())
        # the sibling reads that a failing chunk leaves unawaited, reported at exit
        warnings.filterwarnings("ignore", message=r"coroutine '.*concurrent_map.*' was never awaited",
                                category=RuntimeWarning)


def _commit_record(rows: int, batches: int, digests: dict) -> dict:
    return {"format": FORMAT, "rows": rows, "batches": batches, "digests": digests}


class KernelStore:
    """Open a dataset store for reading (``mode="r"``) or appending (``mode="a"``).

    Reading: :attr:`rows`, :meth:`lambda_hat`, :meth:`kernels` (unpacked), :meth:`plant_ids`,
    and :class:`tisim.data.torch_dataset.KernelTorchDataset`.  Nothing is loaded until asked for;
    what is read is checked against the commit record's digests.
    """

    def __init__(self, path: str | Path, mode: str = "r") -> None:
        import zarr

        _silence_async_noise()
        self.path = Path(path)
        self.mode = mode
        if self.path.exists() and not self.path.is_dir():
            raise DatasetError(f"{self.path} is a file, not a tisim dataset store (a zarr directory)")
        if not (self.path / "zarr.json").exists() or not (self.path / "commit.json").exists():
            raise DatasetError(f"{self.path} is not a tisim dataset store (zarr.json or commit.json missing)")
        try:
            self._group = zarr.open_group(str(self.path), mode="r" if mode == "r" else "r+")
            self.attrs = dict(self._group.attrs)
        except Exception as error:  # zarr raises many kinds for damaged metadata
            raise environment_fault(error, self.path) or DatasetError(
                f"{self.path}: damaged dataset store ({type(error).__name__}: {error}); {_REGENERATE}") from None
        found = self.attrs.get("format")
        if found in _OLD_FORMATS:
            raise DatasetError(f"{self.path}: a dataset store of the old format {found!r} (no checksums); "
                               f"{_REGENERATE}")
        if found != FORMAT:
            raise DatasetError(f"{self.path}: unknown format {found!r}, expected {FORMAT!r}")
        try:
            self._arrays = {name: self._group[name] for name in _ARRAYS}
            self.nx = int(self.attrs["nx"])
            self.rows, self.batches, self._digests = self._read_commit()
        except DatasetError:
            raise
        except Exception as error:
            raise environment_fault(error, self.path) or DatasetError(
                f"{self.path}: damaged dataset store ({type(error).__name__}: {error}); {_REGENERATE}") from None
        for name, array in self._arrays.items():
            if array.shape[0] < self.rows:
                raise DatasetError(f"{self.path}: array {name} has {array.shape[0]} rows but {self.rows} are committed; "
                                   f"the store is damaged; {_REGENERATE}")
            if array.chunks[0] != self.chunk_rows:
                raise DatasetError(f"{self.path}: array {name} has chunks of {array.chunks[0]} rows, "
                                   f"lambda_hat of {self.chunk_rows}; the store is damaged; {_REGENERATE}")

    def _read_commit(self) -> tuple[int, int, dict]:
        where = f"{self.path / 'commit.json'}"
        try:
            commit = json.loads((self.path / "commit.json").read_text())
        except (OSError, ValueError) as error:
            raise DatasetError(f"{where} is damaged ({type(error).__name__}: {error}); {_REGENERATE}") from None
        rows, batches, digests = (commit.get(k) if isinstance(commit, dict) else None
                                  for k in ("rows", "batches", "digests"))
        if not all(isinstance(v, int) and not isinstance(v, bool) and v >= 0 for v in (rows, batches)):
            raise DatasetError(f"{where} is damaged (rows and batches must be integers >= 0); {_REGENERATE}")
        chunks = math.ceil(rows / self.chunk_rows)
        if (not isinstance(digests, dict) or set(digests) != set(_ARRAYS)
                or any(not isinstance(d, list) or len(d) != chunks or not all(isinstance(x, str) for x in d)
                       for d in digests.values())):
            raise DatasetError(f"{where} is damaged (the chunk digests do not match {rows} committed rows); "
                               f"{_REGENERATE}")
        return rows, batches, {name: list(digests[name]) for name in _ARRAYS}

    # -- writing -------------------------------------------------------------------------
    @classmethod
    def create(cls, path: str | Path, *, nx: int, attrs: dict, chunk_rows: int = 500,
               kernel_dtype: str = "float64") -> KernelStore:
        """A new, empty store at ``path`` (which must not exist, or be a folder holding only ``writer.lock``)."""
        import zarr
        from zarr.codecs import BloscCodec

        path = Path(path)
        if path.exists() and (not path.is_dir() or any(p.name != "writer.lock" for p in path.iterdir())):
            raise DatasetError(f"{path} already exists")
        group = zarr.open_group(str(path), mode="a")
        group.attrs.update({"format": FORMAT, "nx": nx, **attrs})  # first: marks an unfinished creation as ours
        compressors = [BloscCodec(cname="zstd", clevel=5, shuffle="shuffle")]
        tri = triangle_size(nx)
        specs = {"lambda_hat": ((0, nx), "f8"), "kernel_tri": ((0, tri), np.dtype(kernel_dtype).str),
                 "lambda_true": ((0, nx), "f8"),
                 "plant_id": ((0,), "i8"), "time": ((0,), "f8")}
        for name, (shape, dtype) in specs.items():
            chunks = (chunk_rows,) + shape[1:]
            group.create_array(name, shape=shape, chunks=chunks, dtype=dtype, compressors=compressors)
        # commit.json last: a store without it is an unfinished creation (see discard_unfinished)
        atomic_write_json(path / "commit.json", _commit_record(0, 0, {name: [] for name in _ARRAYS}))
        return cls(path, mode="a")

    @staticmethod
    def discard_unfinished(path: str | Path) -> bool:
        """Remove what a creation killed before its commit record left at ``path``; False where ``path``
        holds anything else (nothing is removed then).  Call it holding the store's writer lock."""
        path = Path(path)
        if not path.is_dir() or (path / "commit.json").exists():
            return False
        entries = [p for p in path.iterdir() if p.name != "writer.lock"]
        if any(p.name not in (*_ARRAYS, "zarr.json") and not p.name.endswith(".partial") for p in entries):
            return False
        if (path / "zarr.json").exists():  # written first, with the format (see create)
            try:
                attributes = json.loads((path / "zarr.json").read_text()).get("attributes", {})
            except (OSError, ValueError, AttributeError):
                return False
            if not isinstance(attributes, dict):
                return False
            if attributes.get("format") != FORMAT and (attributes or any(p.name in _ARRAYS for p in entries)):
                return False
        elif any(p.name in _ARRAYS for p in entries):
            return False
        for entry in entries:
            shutil.rmtree(entry) if entry.is_dir() else entry.unlink()
        return True

    def truncate_to_commit(self) -> None:
        """Drop rows past the committed end and the temporary files left by a writer that was killed."""
        for array in self._arrays.values():
            if array.shape[0] != self.rows:
                array.resize((self.rows,) + array.shape[1:])
        for leftover in [*self.path.rglob("*.partial"), *self.path.glob(".commit.json.*.tmp")]:
            with contextlib.suppress(FileNotFoundError):
                leftover.unlink()

    def _refuse_non_finite(self, values: dict[str, np.ndarray]) -> None:
        for name in _FLOAT_ARRAYS:
            rows = values[name].reshape(len(values[name]), -1)
            with np.errstate(over="ignore", invalid="ignore"):  # a row sum is finite iff its values are (or overflow)
                suspect = np.flatnonzero(~np.isfinite(rows.sum(axis=1)))
            bad = np.zeros(len(rows), dtype=bool)
            bad[suspect] = ~np.isfinite(rows[suspect]).all(axis=1)
            if bad.any():
                plants = np.unique(values["plant_id"][bad]).tolist()
                shown = ", ".join(map(str, plants[:10])) + (f" and {len(plants) - 10} more" if len(plants) > 10 else "")
                raise DatasetError(f"{self.path}: {name} of plant(s) {shown} is not finite (NaN or inf) in "
                                   f"{int(bad.sum())} row(s); the batch was not written (check the recipe's plant.lambda and grid "
                                   "for these plants)")

    def append_batch(self, data: dict[str, np.ndarray]) -> None:
        """Write one batch's rows past the committed end, then commit them (with their digests) atomically.

        Rows with a non-finite value are refused (naming their plants) and nothing is written.
        """
        if self.mode == "r":
            raise DatasetError(f"{self.path}: store opened read-only")
        count = len(data["plant_id"])
        start, end, size = self.rows, self.rows + count, self.chunk_rows
        values = {}
        for name in _ARRAYS:
            array = self._arrays[name]
            with np.errstate(over="ignore", invalid="ignore"):  # an overflow to inf is refused just below
                value = np.ascontiguousarray(data[name], dtype=array.dtype)
            if value.shape[1:] != array.shape[1:] or value.shape[0] != count:
                raise DatasetError(f"batch array {name} has shape {value.shape}, expected ({count}, *{array.shape[1:]})")
            values[name] = value
        self._refuse_non_finite(values)
        first = start // size
        # the committed rows sharing the first chunk (checked), then the new chunk digests, hashed in a
        # thread (hashlib releases the GIL) while zarr compresses and writes
        heads = {name: self._read_range(name, first * size, start) for name in _ARRAYS}
        with ThreadPoolExecutor(1) as pool:
            hashing = pool.submit(self._new_digests, values, heads, start, end)
            for name in _ARRAYS if count else ():
                array = self._arrays[name]
                array.resize((end,) + array.shape[1:])
                array[start:end] = values[name]
            digests = hashing.result()
        atomic_write_json(self.path / "commit.json", _commit_record(end, self.batches + 1, digests))
        self.rows, self.batches, self._digests = end, self.batches + 1, digests

    def _new_digests(self, values: dict, heads: dict, start: int, end: int) -> dict:
        """The commit record's digests once rows [start, end) (``values``) follow the committed ones."""
        size = self.chunk_rows
        first = start // size
        if end == start:
            return {name: list(d) for name, d in self._digests.items()}
        digests = {name: list(d[:first]) for name, d in self._digests.items()}  # the partial chunk is redone
        for name in _ARRAYS:
            for chunk in range(first, (end - 1) // size + 1):
                lo, hi = max(chunk * size, start) - start, min((chunk + 1) * size, end) - start
                parts = (heads[name], values[name][lo:hi]) if chunk == first else (values[name][lo:hi],)
                digests[name].append(_digest(*parts))
        return digests

    # -- reading -------------------------------------------------------------------------
    def _damaged(self, name: str, chunk: int, reason: str) -> DatasetError:
        lo, hi = chunk * self.chunk_rows, min((chunk + 1) * self.chunk_rows, self.rows) - 1
        array = self._arrays[name]
        key = array.metadata.encode_chunk_key((chunk,) + (0,) * (array.ndim - 1))
        if not (self.path / name / key).exists() and reason == "checksum mismatch":
            reason = f"chunk file {name}/{key} missing"
        return DatasetError(f"{self.path}: {name} rows {lo}-{hi}: chunk missing or damaged ({reason}); {_REGENERATE}")

    def _decode(self, name: str, lo: int, hi: int) -> np.ndarray:
        """Rows [lo, hi) as zarr decodes them, a failing chunk named."""
        array = self._arrays[name]
        try:
            return array[lo:hi]
        except Exception as error:  # a chunk that does not decode: find which one
            size = self.chunk_rows
            for chunk in range(lo // size, (hi - 1) // size + 1):
                try:
                    array[chunk * size:min((chunk + 1) * size, hi)]
                except Exception as failed:
                    raise environment_fault(failed, self.path) or self._damaged(
                        name, chunk, f"{type(failed).__name__}: {failed}") from None
            raise environment_fault(error, self.path) or DatasetError(
                f"{self.path}: cannot read {name} rows {lo}-{hi - 1} ({type(error).__name__}: "
                f"{error}); the store is damaged; {_REGENERATE}") from None

    def _chunks_per_read(self, name: str) -> int:
        array = self._arrays[name]
        row_bytes = array.dtype.itemsize * math.prod(array.shape[1:])
        return max(1, _SPAN_BYTES // max(1, row_bytes * self.chunk_rows))

    def _read_range(self, name: str, start: int, stop: int, out: np.ndarray | None = None) -> np.ndarray:
        """Committed rows [start, stop), decoded a few whole chunks at a time and each chunk checked."""
        array, size = self._arrays[name], self.chunk_rows
        if out is None:
            out = np.empty((max(stop - start, 0),) + array.shape[1:], dtype=array.dtype)
        if stop <= start:
            return out
        first, last, step = start // size, (stop - 1) // size, self._chunks_per_read(name)
        for a in range(first, last + 1, step):
            b = min(a + step, last + 1)
            lo, hi = a * size, min(b * size, self.rows)
            block = self._decode(name, lo, hi)
            for chunk in range(a, b):
                s, e = chunk * size - lo, min((chunk + 1) * size, self.rows) - lo
                if _digest(block[s:e]) != self._digests[name][chunk]:
                    raise self._damaged(name, chunk, "checksum mismatch")
            s, e = max(start, lo), min(stop, hi)
            out[s - start:e - start] = block[s - lo:e - lo]
        return out

    def _read(self, name: str, index) -> np.ndarray:
        array = self._arrays[name]
        if isinstance(index, slice):
            start, stop, step = index.indices(self.rows)
            if step == 1:
                return self._read_range(name, start, max(start, stop))
            index = np.arange(start, stop, step)
        index = np.asarray(index)
        if index.ndim == 0:
            return self._read(name, index.reshape(1))[0]
        if index.dtype == bool:
            if index.shape != (self.rows,):
                raise IndexError(f"a boolean row mask must have {self.rows} entries, got {index.shape}")
            index = np.flatnonzero(index)
        if index.ndim != 1 or (index.size and index.dtype.kind not in "iu"):
            raise IndexError(f"rows must be a slice or integer indices, got {index.dtype} {index.shape}")
        index = index.astype(np.int64)
        if index.size and (index.min() < 0 or index.max() >= self.rows):
            raise IndexError(f"row index out of range [0, {self.rows})")
        out = np.empty((len(index),) + array.shape[1:], dtype=array.dtype)
        order = np.argsort(index, kind="stable")
        ordered = index[order]
        chunks, starts = np.unique(ordered // self.chunk_rows, return_index=True)
        starts, step, i = [*starts.tolist(), len(ordered)], self._chunks_per_read(name), 0
        while i < len(chunks):  # runs of consecutive chunks holding requested rows, a few at a time
            j = i
            while j + 1 < len(chunks) and chunks[j + 1] == chunks[j] + 1 and chunks[j + 1] - chunks[i] < step:
                j += 1
            lo = int(chunks[i]) * self.chunk_rows
            block = self._read_range(name, lo, min((int(chunks[j]) + 1) * self.chunk_rows, self.rows))
            out[order[starts[i]:starts[j + 1]]] = block[ordered[starts[i]:starts[j + 1]] - lo]
            i = j + 1
        return out

    def verify(self) -> None:
        """Decode every committed row of every array and check it against the digests (DatasetError if not)."""
        for name in _ARRAYS:
            step = self._chunks_per_read(name) * self.chunk_rows
            for lo in range(0, self.rows, step):
                self._read_range(name, lo, min(lo + step, self.rows))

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
