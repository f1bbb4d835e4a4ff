"""The (lambda_hat, kernel) dataset store: chunked, compressed, appendable zarr; numpy and torch readers.

The format (arrays, attributes, the commit record, the codecs) is described in docs/formats.md.

Writing is split in two so that many workers can feed one writer: :func:`encode_rows` (run
where a batch was computed: a worker) compresses every chunk that lies wholly inside the
batch's rows with the store's codec and digests it; :meth:`KernelStore.commit` (the one
writer) checks each chunk's transfer checksum, encodes only the chunks a batch shares with
its neighbours, writes the files (temp + rename) and replaces ``commit.json`` atomically.
Readers and resumed writers trust ``commit.json`` alone, so a writer killed at any point
loses only its unfinished batch; rows past the committed end are dropped on resume.

Integrity: every read decodes whole chunks and compares the sha256 of each chunk's
committed rows (their decoded bytes) with ``commit.json``, and ``commit.json`` carries a
digest of its own fields, so an edited record (rows, batches) is refused as well.
"""

from __future__ import annotations

import logging
import math
import os
import shutil
import uuid
import warnings
from concurrent.futures import ThreadPoolExecutor
from pathlib import Path

import numpy as np

from ..core.files import atomic_write_json, sweep_temporaries
from ..errors import environment_fault
from .chunks import (
    CODECS,
    DEFAULT_CODEC,
    DEFAULT_PDE,
    FORMAT,
    KERNEL_ARRAYS,
    KERNEL_LAYOUTS,
    REGENERATE,
    ChunkLayout,
    DatasetError,
    EncodedRows,
    _commit_record,
    _digest,
    _threads,
    array_names,
    assemble_chunks,
    check_crc,
    discard_unfinished,
    encode_rows,
    kernel_size,
    pack_triangle,
    read_commit,
    row_shape,
    store_kinds,
    triangle_size,
    unpack_triangle,
)

__all__ = ["DatasetError", "KernelStore", "pack_triangle", "unpack_triangle", "triangle_size", "FORMAT", "CODECS",
           "DEFAULT_CODEC", "ChunkLayout", "EncodedRows", "encode_rows"]

_OLD_FORMATS = ("tisim-kernel-dataset/1", "tisim-kernel-dataset/2")
_SPAN_BYTES = 64 * 2**20  # decoded bytes per zarr read: whole chunks, at least one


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


class KernelStore:
    """Open a dataset store for reading (``mode="r"``) or appending (``mode="a"``).

    Reading: :attr:`rows`, :meth:`lambda_hat`, :meth:`kernels` (unpacked), :meth:`plant_ids`,
    and :class:`tisim.data.torch_dataset.KernelTorchDataset`.  Nothing is loaded until asked for;
    what is read is checked against the commit record's digests.  :attr:`pde` is the plant class
    of its pairs (``kernel_layout``: ``triangle`` or ``line``); ``pde`` given and different is refused.
    """

    def __init__(self, path: str | Path, mode: str = "r", *, pde: str | None = None) -> None:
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
                f"{self.path}: damaged dataset store ({type(error).__name__}: {error}); {REGENERATE}") from None
        found = self.attrs.get("format")
        if found in _OLD_FORMATS:
            raise DatasetError(f"{self.path}: a dataset store of the old format {found!r} (no digest of its commit "
                               f"record); {REGENERATE}")
        if found != FORMAT:
            raise DatasetError(f"{self.path}: unknown format {found!r}, expected {FORMAT!r}")
        self.pde, self.kernel_layout = store_kinds(self.attrs, self.path)
        if pde is not None and pde != self.pde:
            raise DatasetError(f"{self.path} is a dataset store of the {self.pde} plant class, not {pde}; generate one "
                               f"with a {pde} recipe (tisim generate ... --out another store)")
        self.names = array_names(self.kernel_layout)
        try:
            self._arrays = {name: self._group[name] for name in self.names}
            self.nx = int(self.attrs["nx"])
            self.rows, self._batch_rows, self._digests = read_commit(self.path, self.names, self.chunk_rows)
        except DatasetError:
            raise
        except Exception as error:
            raise environment_fault(error, self.path) or DatasetError(
                f"{self.path}: damaged dataset store ({type(error).__name__}: {error}); {REGENERATE}") from None
        for name, array in self._arrays.items():
            if self.nx < 3 or array.shape[1:] != row_shape(name, self.kernel_layout, self.nx):
                raise DatasetError(f"{self.path}: array {name} has shape {array.shape}, which does not fit the store's"
                                   f" nx = {self.nx}; the store is damaged; {REGENERATE}")
            if array.shape[0] < self.rows:
                raise DatasetError(f"{self.path}: array {name} has {array.shape[0]} rows but {self.rows} are committed; "
                                   f"the store is damaged; {REGENERATE}")
            if array.chunks[0] != self.chunk_rows:
                raise DatasetError(f"{self.path}: array {name} has chunks of {array.chunks[0]} rows, "
                                   f"lambda_hat of {self.chunk_rows}; the store is damaged; {REGENERATE}")
        self._tail: dict | None = None  # the committed rows of the last, partial chunk (a writer's, read once)
        self._layout: ChunkLayout | None = None
        self._known_folders: set = set()

    @property
    def batches(self) -> int:
        """Batches committed (each a run of rows; ``commit.json``'s ``batch_rows`` holds where each ends)."""
        return len(self._batch_rows)

    @property
    def batch_rows(self) -> tuple[int, ...]:
        """The row where each committed batch ends (the commit record's ``batch_rows``)."""
        return tuple(self._batch_rows)

    # -- writing -------------------------------------------------------------------------
    @classmethod
    def create(cls, path: str | Path, *, nx: int, attrs: dict, chunk_rows: int = 500,
               kernel_dtype: str = "float64", codec: str = DEFAULT_CODEC, pde: str = DEFAULT_PDE) -> KernelStore:
        """A new, empty store at ``path`` (which must not exist, or be a folder holding only ``writer.lock``);
        ``codec`` one of :data:`CODECS`; the kernels of the plant class ``pde`` (:data:`KERNEL_LAYOUTS`)."""
        import zarr
        from zarr.codecs import BloscCodec

        path = Path(path)
        if path.exists() and (not path.is_dir() or any(p.name != "writer.lock" for p in path.iterdir())):
            raise DatasetError(f"{path} already exists")
        group = zarr.open_group(str(path), mode="a")
        layout = KERNEL_LAYOUTS[pde]
        # first: marks an unfinished creation as ours
        group.attrs.update({"format": FORMAT, "nx": nx, "pde": pde, "kernel_layout": layout, **attrs})
        if codec not in CODECS:
            raise DatasetError(f"unknown store codec {codec!r}; expected one of {sorted(CODECS)}")
        cname, clevel = CODECS[codec]
        compressors = [BloscCodec(cname=cname, clevel=clevel, shuffle="shuffle")]
        specs = {"lambda_hat": ((0, nx), "f8"), KERNEL_ARRAYS[layout]: ((0, kernel_size(layout, nx)),
                                                                        np.dtype(kernel_dtype).str),
                 "lambda_true": ((0, nx), "f8"),
                 "plant_id": ((0,), "i8"), "time": ((0,), "f8")}
        for name, (shape, dtype) in specs.items():
            chunks = (chunk_rows,) + shape[1:]
            group.create_array(name, shape=shape, chunks=chunks, dtype=dtype, compressors=compressors)
        # commit.json last: a store without it is an unfinished creation (see discard_unfinished)
        atomic_write_json(path / "commit.json", _commit_record([], {name: [] for name in specs}))
        return cls(path, mode="a")

    #: remove what a creation killed before its commit record left (:func:`tisim.data.chunks.discard_unfinished`)
    discard_unfinished = staticmethod(discard_unfinished)

    def truncate_to_commit(self) -> None:
        """Drop rows past the committed end and the temporary files left by a writer that was killed."""
        chunks = -(-self.rows // self.chunk_rows)
        for name, array in self._arrays.items():
            if array.shape[0] != self.rows:
                array.resize((self.rows,) + array.shape[1:])
            folder = self.path / name / "c"  # chunk files a killed commit wrote before the arrays grew
            for entry in folder.iterdir() if folder.is_dir() else ():
                if entry.name.isdigit() and int(entry.name) >= chunks:
                    shutil.rmtree(entry) if entry.is_dir() else entry.unlink()
        self._tail = None
        for leftover in self.path.rglob("*.partial"):  # the chunk writer's temporaries (no fsync, no flock)
            leftover.unlink(missing_ok=True)
        sweep_temporaries(self.path / "commit.json")  # the atomic writer's: the one sweeper

    def layout(self) -> ChunkLayout:
        """What :func:`encode_rows` needs to encode this store's chunks (from its zarr metadata)."""
        if self._layout is None:
            from zarr.codecs import BloscCodec, BytesCodec

            arrays = {}
            for name, array in self._arrays.items():
                codecs = array.metadata.codecs
                if (len(codecs) != 2 or not isinstance(codecs[0], BytesCodec) or not isinstance(codecs[1], BloscCodec)
                        or array.metadata.fill_value != 0 or array.dtype.byteorder == ">"):
                    raise DatasetError(f"{self.path}: array {name} is not stored as tisim writes stores (little-endian "
                                       f"bytes, then blosc); it can be read but not appended to")
                arrays[name] = (array.dtype.str, tuple(array.shape[1:]), codecs[1].to_dict()["configuration"])
            self._layout = ChunkLayout(str(self.path), self.chunk_rows, arrays)
        return self._layout

    def append_batch(self, data: dict[str, np.ndarray]) -> None:
        """Encode one batch's rows here and commit them (:meth:`commit`).

        Rows with a non-finite value are refused (naming their plants) and nothing is written.
        """
        if self.mode == "r":
            raise DatasetError(f"{self.path}: store opened read-only")
        self.commit([encode_rows(self.layout(), data, self.rows)])

    def commit(self, runs: list[EncodedRows]) -> None:
        """Append ``runs`` (one batch, in row order) past the committed end and commit them as one batch.

        Each worker-encoded chunk's crc32 is checked as it is written; the chunks a run shares with the committed rows
        or with the next run are encoded here.  Chunk files are written whole (temp + rename), then the
        arrays' shapes, then ``commit.json`` atomically: a writer killed before that leaves the store at
        its last commit.  A run encoded for another start (rows were dropped before it) is decoded and
        encoded again here.
        """
        if self.mode == "r":
            raise DatasetError(f"{self.path}: store opened read-only")
        layout, size = self.layout(), self.chunk_rows
        if self._tail is None:  # the committed rows of the partial last chunk, read (and checked) once
            self._tail = {name: self._read_range(name, self.rows // size * size, self.rows) for name in self.names}
        committed = {name: list(d[:self.rows // size]) for name, d in self._digests.items()}
        files, digests, tail, end = assemble_chunks(layout, self._tail, self.rows, runs, committed)
        with ThreadPoolExecutor(_threads()) as pool:  # crc32 and writes release the GIL
            list(pool.map(lambda file: self._write_chunk(layout, *file), files))
        for array in self._arrays.values():
            if array.shape[0] != end:
                array.resize((end,) + array.shape[1:])
        batch_rows = [*self._batch_rows, end]
        atomic_write_json(self.path / "commit.json", _commit_record(batch_rows, digests))
        self.rows, self._batch_rows, self._digests, self._tail = end, batch_rows, digests, tail

    def _write_chunk(self, layout: ChunkLayout, name: str, chunk: int, data: bytes, crc: int | None) -> None:
        """One chunk file (its crc32 checked), whole: written beside it, then renamed over it (a kill
        leaves a .partial)."""
        check_crc(layout, name, chunk, data, crc)
        array = self._arrays[name]
        target = self.path / name / array.metadata.encode_chunk_key((chunk,) + (0,) * (array.ndim - 1))
        if target.parent not in self._known_folders:
            target.parent.mkdir(parents=True, exist_ok=True)
            self._known_folders.add(target.parent)
        temporary = target.with_name(f"{target.name}.{uuid.uuid4().hex}.partial")
        with open(temporary, "wb") as handle:
            handle.write(data)
        os.replace(temporary, target)

    # -- reading -------------------------------------------------------------------------
    def _damaged(self, name: str, chunk: int, reason: str) -> DatasetError:
        lo, hi = chunk * self.chunk_rows, min((chunk + 1) * self.chunk_rows, self.rows) - 1
        array = self._arrays[name]
        key = array.metadata.encode_chunk_key((chunk,) + (0,) * (array.ndim - 1))
        if not (self.path / name / key).exists() and reason == "checksum mismatch":
            reason = f"chunk file {name}/{key} missing"
        return DatasetError(f"{self.path}: {name} rows {lo}-{hi}: chunk missing or damaged ({reason}); {REGENERATE}")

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
                f"{error}); the store is damaged; {REGENERATE}") from None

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
        for name in self.names:
            step = self._chunks_per_read(name) * self.chunk_rows
            for lo in range(0, self.rows, step):
                self._read_range(name, lo, min(lo + step, self.rows))

    def lambda_hat(self, index=slice(None)) -> np.ndarray:
        return self._read("lambda_hat", index)

    def lambda_true(self, index=slice(None)) -> np.ndarray:
        return self._read("lambda_true", index)

    def kernels(self, index=slice(None)) -> np.ndarray:
        """Unpacked kernels: (M, N, N) triangles (zeros above the diagonal), or (M, N) for a ``line`` store."""
        rows = self.kernels_packed(index)
        return unpack_triangle(rows, self.nx) if self.kernel_layout == "triangle" else rows

    def kernels_packed(self, index=slice(None)) -> np.ndarray:
        """The kernels as stored: (M, N (N+1) / 2) packed triangles, or (M, N) for a ``line`` store."""
        return self._read(KERNEL_ARRAYS[self.kernel_layout], index)

    @property
    def kernel_size(self) -> int:
        """Values of one stored kernel (a row of :meth:`kernels_packed`)."""
        return kernel_size(self.kernel_layout, self.nx)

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
