"""A dataset store's pieces on disk: the packed-triangle layout, the commit record, and the encoding of
chunks where a batch was computed (a worker), for the one writer to commit.

A chunk's bytes are what zarr writes for its rows (little-endian bytes, then blosc with the
store's configuration; the last chunk padded with zeros), so the same rows give the same file
whoever encodes them.  See docs/formats.md and :meth:`tisim.data.store.KernelStore.commit`.
"""

from __future__ import annotations

import hashlib
import json
import math
import os
import shutil
import zlib
from concurrent.futures import ThreadPoolExecutor
from dataclasses import dataclass, field
from pathlib import Path

import numpy as np
from numcodecs import Blosc

from ..core.options import environment_integer
from ..errors import TisimError

__all__ = ["DatasetError", "ChunkLayout", "EncodedRows", "encode_rows", "assemble_chunks", "FORMAT", "CODECS", "DEFAULT_CODEC",
           "triangle_size", "pack_triangle", "unpack_triangle", "DEFAULT_PDE", "KERNEL_LAYOUTS", "KERNEL_ARRAYS",
           "kernel_size", "row_shape", "read_commit", "array_names", "store_kinds", "discard_unfinished"]

FORMAT = "tisim-kernel-dataset/3"
#: Store codecs (blosc, byte shuffle): name -> (blosc cname, clevel).  bench/generate.py measures them
#: (bytes per pair against pairs per second); lz4 writes 4-5x faster than zstd at level 5 for 3% more bytes.
CODECS = {"lz4": ("lz4", 5), "zstd1": ("zstd", 1), "zstd3": ("zstd", 3), "zstd5": ("zstd", 5)}
DEFAULT_CODEC = "lz4"
#: The kernel's row in a store, by plant class (the store's ``pde`` and ``kernel_layout`` attributes; a
#: store without them is a reaction-diffusion one): a reaction-diffusion kernel is a triangle, packed row
#: by row in the array ``kernel_tri`` (N (N+1) / 2 values a pair); a transport kernel is a function of
#: one variable, ``kernel`` (N values a pair).
DEFAULT_PDE = "reaction_diffusion"
KERNEL_LAYOUTS = {"reaction_diffusion": "triangle", "transport": "line"}
KERNEL_ARRAYS = {"triangle": "kernel_tri", "line": "kernel"}


def kernel_size(layout: str, n: int) -> int:
    """Values of one stored kernel on n points: N (N+1) / 2 (``triangle``) or N (``line``)."""
    return triangle_size(n) if layout == "triangle" else n


def array_names(layout: str) -> tuple[str, ...]:
    """A store's arrays, in the order they are written and digested."""
    return ("lambda_hat", KERNEL_ARRAYS[layout], "lambda_true", "plant_id", "time")


#: the remedy of a damaged store
REGENERATE = "regenerate with the same command after deleting the store"


def row_shape(name: str, layout: str, nx: int) -> tuple[int, ...]:
    """The shape of one row of a store's array ``name`` on ``nx`` points."""
    if name in ("plant_id", "time"):
        return ()
    return (kernel_size(layout, nx),) if name == KERNEL_ARRAYS[layout] else (nx,)


_ANY_ARRAY = {*array_names("triangle"), *array_names("line")}  # what a store of either layout may hold


def discard_unfinished(path) -> bool:
    """Remove what a creation killed before its commit record left at ``path``; False where ``path``
    holds anything that is not provably ours (nothing is removed then).  Call it holding the store's
    writer lock.

    Ours means: a ``zarr.json`` whose attributes carry this format (the creation writes them before
    anything else, see :meth:`tisim.data.store.KernelStore.create`), beside only the store's arrays and
    its own ``*.partial`` temporaries.  A folder without that ``zarr.json`` is the user's whatever it
    holds (``*.partial`` files or folders named like arrays included); an empty folder, or one holding
    only the writer lock, has nothing to remove."""
    path = Path(path)
    if not path.is_dir() or (path / "commit.json").exists():
        return False
    entries = [p for p in path.iterdir() if p.name != "writer.lock"]
    if not entries:
        return True
    if any(p.name not in (*_ANY_ARRAY, "zarr.json") and not p.name.endswith(".partial") for p in entries):
        return False
    try:
        attributes = json.loads((path / "zarr.json").read_text()).get("attributes", {})
    except (OSError, ValueError, AttributeError):  # absent, unreadable or not ours
        return False
    if not isinstance(attributes, dict) or attributes.get("format") != FORMAT:
        return False
    for entry in entries:
        shutil.rmtree(entry) if entry.is_dir() else entry.unlink()
    return True


def read_commit(path: Path, names, chunk_rows: int) -> tuple[int, list[int], dict]:
    """The committed rows, each batch's end row and the chunk digests of the store at ``path`` (its arrays
    ``names``, chunks of ``chunk_rows`` rows), from ``commit.json``, checked against its own digest."""
    where = f"{path / 'commit.json'}"
    try:
        commit = json.loads((path / "commit.json").read_text())
    except (OSError, ValueError) as error:
        raise DatasetError(f"{where} is damaged ({type(error).__name__}: {error}); {REGENERATE}") from None
    rows, batches, batch_rows, digests = (commit.get(k) if isinstance(commit, dict) else None
                                          for k in ("rows", "batches", "batch_rows", "digests"))
    if not all(isinstance(v, int) and not isinstance(v, bool) and v >= 0 for v in (rows, batches)):
        raise DatasetError(f"{where} is damaged (rows and batches must be integers >= 0); {REGENERATE}")
    if (not isinstance(batch_rows, list) or len(batch_rows) != batches or batch_rows != sorted(batch_rows)
            or (batch_rows and batch_rows[-1] != rows) or (not batch_rows and rows)):
        raise DatasetError(f"{where} is damaged (batch_rows does not end at {rows} rows after {batches} batches); "
                           f"{REGENERATE}")
    chunks = math.ceil(rows / chunk_rows)
    if (not isinstance(digests, dict) or set(digests) != set(names)
            or any(not isinstance(d, list) or len(d) != chunks or not all(isinstance(x, str) for x in d)
                   for d in digests.values())):
        raise DatasetError(f"{where} is damaged (the chunk digests do not match {rows} committed rows); "
                           f"{REGENERATE}")
    if commit.get("record_digest") != _record_digest(commit):
        raise DatasetError(f"{where} does not match its own digest (record_digest): it was changed after tisim "
                           f"wrote it; {REGENERATE}")
    return rows, list(batch_rows), {name: list(digests[name]) for name in names}


def store_kinds(attrs: dict, where) -> tuple[str, str]:
    """(pde, kernel_layout) of a store's attributes (absent: reaction-diffusion, triangle), checked."""
    pde, layout = attrs.get("pde", DEFAULT_PDE), attrs.get("kernel_layout", "triangle")
    if KERNEL_LAYOUTS.get(pde) != layout:
        raise DatasetError(f"{where}: attributes pde {pde!r} and kernel_layout {layout!r} do not fit (expected one of "
                           f"{KERNEL_LAYOUTS}); the store is damaged; regenerate it")
    return pde, layout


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


def _record_digest(record: dict) -> str:
    """sha256 (128 bits) of a commit record's fields, ``record_digest`` left out: covers the metadata
    that reads the data (rows, batches, the batch ends, the chunk digests)."""
    fields = {key: value for key, value in record.items() if key != "record_digest"}
    return hashlib.sha256(json.dumps(fields, sort_keys=True, separators=(",", ":")).encode()).hexdigest()[:32]


def _commit_record(batch_rows: list[int], digests: dict) -> dict:
    rows = batch_rows[-1] if batch_rows else 0
    record = {"format": FORMAT, "rows": rows, "batches": len(batch_rows), "batch_rows": batch_rows,
              "digests": digests}
    return {**record, "record_digest": _record_digest(record)}


class DatasetError(TisimError):
    """A store that cannot be read or appended to, with the reason."""


def _digest(*parts: np.ndarray) -> str:
    """sha256 (128 bits, hex) of the rows' bytes, parts in order (C order: as one concatenated array)."""
    h = hashlib.sha256()
    for part in parts:
        h.update(np.ascontiguousarray(part).view(np.uint8).reshape(-1))
    return h.hexdigest()[:32]


def _blosc(config: dict):
    """numcodecs' Blosc for a zarr v3 blosc configuration, built as zarr builds it (same bytes)."""
    shuffle = {"noshuffle": 0, "shuffle": 1, "bitshuffle": 2}[config["shuffle"]]
    return Blosc.from_config({"cname": config["cname"], "clevel": config["clevel"], "shuffle": shuffle,
                              "blocksize": config["blocksize"], "typesize": config["typesize"]})


@dataclass
class ChunkLayout:
    """What a worker needs to encode a store's chunks: per array its dtype, row shape and blosc
    configuration (read from the store's zarr metadata), and the rows per chunk.  Plain data: it
    pickles to Ray workers."""

    where: str
    chunk_rows: int
    arrays: dict  # name -> (dtype str, row shape, blosc configuration)
    _codecs: dict = field(default_factory=dict, repr=False, compare=False)

    def __getstate__(self) -> dict:
        return {"where": self.where, "chunk_rows": self.chunk_rows, "arrays": self.arrays, "_codecs": {}}

    def values(self, data: dict[str, np.ndarray]) -> dict[str, np.ndarray]:
        """A batch's arrays in the store's dtypes and shapes (a DatasetError naming the one that is not)."""
        count = len(data["plant_id"])
        values = {}
        for name, (dtype, shape, _) in self.arrays.items():
            with np.errstate(over="ignore", invalid="ignore"):  # an overflow to inf is refused by encode_rows
                value = np.ascontiguousarray(data[name], dtype=dtype)
            if value.shape[1:] != tuple(shape) or value.shape[0] != count:
                raise DatasetError(f"batch array {name} has shape {value.shape}, expected ({count}, *{tuple(shape)})")
            values[name] = value
        return values

    def encode(self, name: str, rows: np.ndarray) -> bytes:
        """One chunk's bytes as zarr writes them: ``rows`` (at most chunk_rows, the rest padded with zeros)."""
        if name not in self._codecs:
            self._codecs[name] = _blosc(self.arrays[name][2])
        if len(rows) < self.chunk_rows:
            padded = np.zeros((self.chunk_rows,) + rows.shape[1:], dtype=rows.dtype)
            padded[:len(rows)] = rows
            rows = padded
        return self._codecs[name].encode(np.ascontiguousarray(rows))


@dataclass
class EncodedRows:
    """A run of rows for a store, encoded for rows ``[start, start + count)``: the chunks wholly inside
    (``chunks[name]``: (bytes, crc32 of the bytes, digest of the rows) from chunk ``first_chunk`` on), and
    the rows before and after them (``head``, ``tail``), which share chunks with the neighbouring runs."""

    start: int
    count: int
    first_chunk: int
    chunks: dict
    head: dict
    tail: dict

    def rows(self, layout: ChunkLayout) -> dict:
        """All rows, decoded (used when the run must be committed at another start than it was encoded for)."""
        out = {}
        for name, (dtype, shape, config) in layout.arrays.items():
            codec = _blosc(config)
            middle = [np.frombuffer(codec.decode(data), dtype=dtype).reshape((layout.chunk_rows, *shape))
                      for data, _, _ in self.chunks[name]]
            out[name] = np.concatenate([self.head[name], *middle, self.tail[name]])
        return out


def check_crc(layout: ChunkLayout, name: str, chunk: int, data: bytes, crc: int | None) -> None:
    """Refuse a worker's chunk whose bytes do not have the crc32 it was sent with."""
    if crc is not None and zlib.crc32(data) != crc:
        raise DatasetError(f"{layout.where}: {name} chunk {chunk} arrived damaged from its worker (crc32 mismatch); "
                           "the batch was not committed; run the same command again")


def _threads() -> int:
    return environment_integer("TISIM_ENCODE_THREADS", 0, 0, 4096) or os.cpu_count() or 1


def encode_rows(layout: ChunkLayout, data: dict, start: int) -> EncodedRows:
    """Encode a batch's rows (``data``: array name -> rows) meant for rows ``[start, ...)`` of a store:
    every chunk wholly inside compressed and digested (on ``TISIM_ENCODE_THREADS`` threads, default
    every CPU: blosc and hashlib release the GIL).  Non-finite rows are refused (DatasetError)."""
    values = layout.values(data)
    count = len(values["plant_id"])
    _refuse_non_finite(layout.where, values)
    size = layout.chunk_rows
    first, last = -(-start // size), (start + count) // size  # chunks [first, last) lie wholly inside
    if last <= first:
        return EncodedRows(start, count, first, {name: [] for name in values}, dict(values),
                           {name: v[count:] for name, v in values.items()})
    lo, hi = first * size - start, last * size - start
    jobs = [(name, c) for name in values for c in range(first, last)]

    def encode(job):
        name, chunk = job
        rows = values[name][chunk * size - start:(chunk + 1) * size - start]
        data = layout.encode(name, rows)
        return data, zlib.crc32(data), _digest(rows)

    with ThreadPoolExecutor(min(_threads(), len(jobs))) as pool:
        encoded = list(pool.map(encode, jobs))
    chunks = {name: encoded[i * (last - first):(i + 1) * (last - first)] for i, name in enumerate(values)}
    return EncodedRows(start, count, first, chunks, {name: v[:lo] for name, v in values.items()},
                       {name: v[hi:] for name, v in values.items()})


def _refuse_non_finite(where: str, values: dict[str, np.ndarray]) -> None:
    for name in (name for name, value in values.items() if value.dtype.kind == "f"):
        rows = values[name].reshape(len(values[name]), -1)
        with np.errstate(over="ignore", invalid="ignore"):  # a row sum is finite iff its values are (or overflow)
            suspect = np.flatnonzero(~np.isfinite(rows.sum(axis=1)))
        bad = np.zeros(len(rows), dtype=bool)
        bad[suspect] = ~np.isfinite(rows[suspect]).all(axis=1)
        if bad.any():
            plants = np.unique(values["plant_id"][bad]).tolist()
            shown = ", ".join(map(str, plants[:10])) + (f" and {len(plants) - 10} more" if len(plants) > 10 else "")
            raise DatasetError(f"{where}: {name} of plant(s) {shown} is not finite (NaN or inf) in "
                               f"{int(bad.sum())} row(s); the batch was not written (check the recipe's plant.lambda and grid "
                               "for these plants)")


def assemble_chunks(layout: ChunkLayout, tail: dict, end: int, runs: list[EncodedRows],
                    digests: dict) -> tuple[list, dict, dict, int]:
    """The chunk files of ``runs`` (in row order) appended after ``end`` committed rows, whose partial
    last chunk holds ``tail``: ``(files, digests, tail after, end after)``, ``files`` as (array, chunk,
    bytes, crc32 from the worker or None), ``digests`` (the committed whole chunks' digests) extended.
    The chunks a run shares with its neighbours (or the committed rows) are encoded here; a run
    encoded for another start (rows were dropped before it) is decoded and encoded again.  A worker's
    chunk never holds committed rows, so writing it before every crc32 is checked risks nothing.
    """
    size, names = layout.chunk_rows, list(layout.arrays)
    pending, pending_start = dict(tail), end // size * size  # rows not yet in a chunk file
    files: list[tuple[str, int, bytes, int | None]] = []

    def flush(final: bool) -> None:  # the pending rows' whole chunks (and, at the end, the partial one)
        nonlocal pending, pending_start
        count = len(pending["plant_id"])
        while count >= size or (final and count):
            take = min(size, count)
            for name in names:
                rows = pending[name][:take]
                files.append((name, pending_start // size, layout.encode(name, rows), None))
                digests[name].append(_digest(rows))
            pending = {name: v[take:] for name, v in pending.items()}
            pending_start, count = pending_start + take, count - take

    for run in runs:
        if run.count == 0:
            continue
        if run.start != end:
            values = run.rows(layout)
            run = EncodedRows(end, run.count, -(-end // size), {name: [] for name in names}, values,
                              {name: v[run.count:] for name, v in values.items()})
        pending = {name: np.concatenate([pending[name], run.head[name]]) for name in names}
        flush(final=False)
        if run.chunks["plant_id"]:
            if len(pending["plant_id"]) or pending_start != run.first_chunk * size:  # pragma: no cover - a bug
                raise RuntimeError(f"run at row {run.start}: its chunks do not follow the committed rows")
            for name in names:
                for offset, (data, crc, digest) in enumerate(run.chunks[name]):
                    files.append((name, run.first_chunk + offset, data, crc))
                    digests[name].append(digest)
            pending, pending_start = dict(run.tail), (run.first_chunk + len(run.chunks["plant_id"])) * size
        end += run.count
    tail = dict(pending)  # rows [end // size * size, end): the next commit's first chunk starts with them
    flush(final=True)
    return files, digests, tail, end
