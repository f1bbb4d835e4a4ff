"""Batch generation of (lambda_hat, kernel) training pairs from adaptive closed loops.

A recipe is a scenario (see :mod:`tisim.loop.scenario`) plus a ``[dataset]`` section::

    [dataset]
    sample_every = 100        # steps between samples of lambda_hat
    samples_per_plant = 500   # default: t_end / (dt sample_every)
    memory_budget_mb = 512    # sets the plants per batch
    batch_plants = 0          # > 0 fixes the plants per batch instead
    chunk_rows = 500          # zarr chunk length along the sample axis
    kernel_dtype = "float64"  # or "float32": a third of the bytes on disk (networks train in f32)
    codec = "lz4"             # the store's blosc codec: lz4, zstd1, zstd3, zstd5 (docs/formats.md)
    early_until = 0.02        # also sample every early_every steps for t < early_until (0: off)
    early_every = 10          # the fast early transient, where lambda_hat moves most

Built-in recipes (:mod:`tisim.data.recipes`): ``seed`` (docs/math.md, section 5): 10 plants with g ~
U(8.5, 9.5), the FD loop with the seed's scheme and sums, a pair every 100 steps over T = 0.5: 5000
pairs on the 101-point grid; and for the transport class ``transport`` (the adaptive paper's 10000
(beta_hat, k_hat) pairs) and ``transport-broad``.  A store holds the pairs of one plant class.

Each batch of plants is an independent unit of work (its plants draw from their own random
streams), committed atomically; a killed run started again with the same command continues
where it stopped and ends with the same bytes an uninterrupted run writes.  The batches may run
elsewhere (``executor``: Ray tasks, see :mod:`tisim.distributed.ray_backend`); each task also
encodes its rows' chunks with the store's codec and digests them, and this process plans the
batches, holds the lock and only checks, writes and records what the tasks encoded, in order, so
the store's bytes do not change (the format and the protocol: docs/formats.md).

Before anything is allocated the run's size is estimated (:func:`estimate_dataset`: pairs,
bytes on disk, memory per batch) and what does not fit is refused (:class:`tisim.errors.SizeError`).
One writer at a time: the store is locked (``writer.lock``) for the whole run, and a store
found on disk is verified (every chunk against its digest) before it is continued or called
complete.
"""

from __future__ import annotations

import functools
import hashlib
import json
import math
import time
from collections.abc import Callable
from dataclasses import dataclass
from pathlib import Path

import numpy as np

from .._version import __version__
from ..core.backend import ensure_initialized
from ..core.files import WriterLock
from ..core.paths import require
from ..core.resources import format_bytes, require_disk, require_memory
from ..loop.closed_loop import loop_memory_per_plant
from .batches import LocalExecutor, early_steps, encode_batch, rows_per_plant
from .recipes import RECIPES, resolve_recipe
from .store import (
    DEFAULT_CODEC,
    KERNEL_LAYOUTS,
    DatasetError,
    KernelStore,
    kernel_size,
)

__all__ = ["RECIPES", "resolve_recipe", "generate", "GenerateReport", "estimate_dataset", "check_dataset_size",
           "LocalExecutor", "early_steps"]

#: bytes on disk per raw byte: blosc on these rows (bench/generate.py: 30 KiB a pair of 41 KiB at N = 101)
_DISK_RATIO = 0.8

def _units(config: dict) -> list[tuple[dict, np.ndarray, int]]:
    """The batches of a (possibly multi-part) recipe: (part config, plant indices in the part, plant id offset)."""
    units, offset = [], 0
    for part in config.get("parts", [config]):
        total, per_batch = part["plant"]["plants"], batch_plants_for(part)
        units += [(part, np.arange(b * per_batch, min(total, (b + 1) * per_batch)), offset)
                  for b in range(math.ceil(total / per_batch))]
        offset += total
    return units


#: Keys renamed since stores were first made, hashed under their old spelling (new -> old) so a
#: store keeps its fingerprint (and resumes) across the rename: kernel.backend became kernel.source.
FINGERPRINT_SPELLING = {"source": "backend"}


def _as_fingerprinted(config):
    """``config`` with every ``kernel`` section's renamed keys spelled as when the fingerprint was defined."""
    if isinstance(config, list):
        return [_as_fingerprinted(item) for item in config]
    if not isinstance(config, dict):
        return config
    spelled = {key: _as_fingerprinted(value) for key, value in config.items()}
    kernel = spelled.get("kernel")
    if isinstance(kernel, dict):
        spelled["kernel"] = {FINGERPRINT_SPELLING.get(key, key): value for key, value in kernel.items()}
    return spelled


def _fingerprint(config: dict) -> str:
    """The recipe's fingerprint: sha256 of its resolved config (old key spellings: :data:`FINGERPRINT_SPELLING`)."""
    return hashlib.sha256(json.dumps(_as_fingerprinted(config), sort_keys=True).encode()).hexdigest()[:16]


def _kernel_values(config: dict) -> int:
    """Values of one stored kernel of a resolved recipe (its plant class's layout)."""
    return kernel_size(KERNEL_LAYOUTS[config["plant"]["pde"]], config["grid"]["nx"])


def _plant_bytes(config: dict) -> tuple[int, int]:
    """(bytes per plant of a batch, bytes once per batch)."""
    nx, samples = config["grid"]["nx"], rows_per_plant(config)
    # per plant: the loop, the batch's rows (lambda_hat, lambda_true, packed kernels) twice (as solved,
    # and encoded: compressed, at most as large) and the solver's rolling rows (4 N a sample)
    row = 8 * 2 * nx + np.dtype(config["dataset"]["kernel_dtype"]).itemsize * _kernel_values(config) + 16
    per_plant = loop_memory_per_plant(nx, samples, stored=False) + samples * (2 * row + 8 * 4 * nx)
    return per_plant, 0


def chunk_aligned_plants(config: dict) -> int:
    """The fewest plants whose rows fill whole store chunks: batches and shards of a multiple of it
    start on a chunk boundary, so their workers encode every chunk and the writer none."""
    return config["dataset"]["chunk_rows"] // math.gcd(config["dataset"]["chunk_rows"], rows_per_plant(config))


def batch_plants_for(config: dict) -> int:
    """Plants per batch: fixed, or what the memory budget allows (the loop, then a plant's rows and kernels),
    rounded down to a multiple of :func:`chunk_aligned_plants` where one fits."""
    dataset = config["dataset"]
    if dataset["batch_plants"]:
        return dataset["batch_plants"]
    per_plant, once = _plant_bytes(config)
    budget = max(dataset["memory_budget_mb"] * 2**20 - once, per_plant)
    plants = max(1, min(config["plant"]["plants"], budget // per_plant))
    align = chunk_aligned_plants(config)
    return plants // align * align if align <= plants < config["plant"]["plants"] else plants


def estimate_dataset(config: dict, rows_done: int = 0) -> dict:
    """What a resolved recipe will need: pairs, bytes on disk (estimate and uncompressed), batches and
    memory per batch.  O(1): nothing per plant.  A recipe of parts sums its parts."""
    if "parts" in config:
        plans = [estimate_dataset(part) for part in config["parts"]]
        total = {key: sum(p[key] for p in plans) for key in ("pairs", "bytes_raw", "bytes_on_disk", "batches")}
        share = max(total["pairs"] - rows_done, 0) / max(total["pairs"], 1)
        return {**total, "bytes_to_write": int(total["bytes_on_disk"] * share),
                "batch_plants": max(p["batch_plants"] for p in plans),
                "batch_memory": max(p["batch_memory"] for p in plans)}
    dataset, nx = config["dataset"], config["grid"]["nx"]
    pairs = config["plant"]["plants"] * rows_per_plant(config)
    raw_per_pair = 8 * 2 * nx + np.dtype(dataset["kernel_dtype"]).itemsize * _kernel_values(config) + 8 + 8
    per_batch = batch_plants_for(config)
    per_plant, once = _plant_bytes(config)
    remaining = max(pairs - rows_done, 0)
    return {"pairs": pairs, "bytes_raw": pairs * raw_per_pair, "bytes_on_disk": int(pairs * raw_per_pair * _DISK_RATIO),
            "bytes_to_write": int(remaining * raw_per_pair * _DISK_RATIO), "batch_plants": per_batch,
            "batches": math.ceil(config["plant"]["plants"] / per_batch), "batch_memory": per_batch * per_plant + once}


def check_dataset_size(config: dict, out: Path, rows_done: int = 0) -> dict:
    """Refuse (:class:`tisim.errors.SizeError`) a dataset whose rows would not fit on the disk of ``out``,
    or whose batch would not fit in memory; the estimate of :func:`estimate_dataset` otherwise."""
    plan = estimate_dataset(config, rows_done)
    dataset, plants = config["dataset"], config["plant"]["plants"]
    require_disk(plan["bytes_to_write"], out,
                 f"dataset {out}: {plants:,} plants x {dataset['samples_per_plant']:,} samples = {plan['pairs']:,} pairs"
                 f" ({format_bytes(plan['bytes_raw'])} uncompressed)",
                 "lower --plants, raise dataset.sample_every (or lower dataset.samples_per_plant), or choose another --out")
    what = (f"a batch of {plan['batch_plants']:,} plants" if plan["batch_plants"] > 1
            else f"one plant ({dataset['samples_per_plant']:,} samples on {config['grid']['nx']} points)")
    require_memory(plan["batch_memory"], f"dataset {out}: {what}",
                   f"lower dataset.batch_plants (now {dataset['batch_plants']}) or dataset.memory_budget_mb (now "
                   f"{dataset['memory_budget_mb']}), or raise dataset.sample_every")
    return plan


@dataclass
class GenerateReport:
    path: Path
    rows: int
    batches: int
    new_batches: int
    wall_s: float
    pairs_per_s: float
    bytes_on_disk: int
    skipped_diverged_rows: int
    planned_pairs: int = 0
    commit_s: float = 0.0  # of wall_s, the driver's commits (check, write, record): its own limit


def _committed_rows(out: Path) -> int:
    try:
        rows = json.loads((out / "commit.json").read_text())["rows"]
        return rows if isinstance(rows, int) else 0
    except (OSError, ValueError, KeyError, TypeError):
        return 0


def _open_store(out: Path, config: dict, fingerprint: str, precision: str = "f64") -> KernelStore:
    """The store at ``out`` (held under its writer lock): created, or found, checked and verified."""
    pde = config["plant"]["pde"]
    if not (out / "commit.json").exists():
        if not KernelStore.discard_unfinished(out):
            raise DatasetError(f"{out} exists and is not a tisim dataset store; choose another --out or remove it")
        return KernelStore.create(out, nx=config["grid"]["nx"], chunk_rows=config["dataset"]["chunk_rows"],
                                  kernel_dtype=config["dataset"]["kernel_dtype"], pde=pde,
                                  codec=config["dataset"].get("codec", DEFAULT_CODEC), attrs={
            "recipe": config, "fingerprint": fingerprint, "seed": config["plant"]["seed"],
            "scheme": config["kernel"]["scheme"], "tisim_version": __version__,
            **({} if precision == "f64" else {"precision": precision}),  # f64 stores: the attributes they had
        })
    store = KernelStore(out, mode="a")
    if store.pde != pde:
        raise DatasetError(f"{out} is a dataset store of the {store.pde} plant class, but this recipe is {pde} "
                           "(plant.pde); choose another --out or remove it")
    made_in = store.attrs.get("precision", "f64")  # a store without the attribute was made before it: f64
    if made_in != precision:
        raise DatasetError(f"{out} was generated in {made_in} but this run is {precision} (TISIM_PRECISION or"
                           f" --precision); resume it in {made_in}, or choose another --out")
    if store.attrs.get("fingerprint") != fingerprint:
        raise DatasetError(
            f"{out} was made by a different recipe (fingerprint {store.attrs.get('fingerprint')}, this recipe"
            f" {fingerprint}); choose another --out or remove it"
        )
    store.truncate_to_commit()
    store.verify()  # what was found is checked before it is continued or called complete
    return store


def generate(recipe="seed", out: str | Path = "data/seed.zarr", *, plants: int | None = None,
             overrides: dict | None = None, progress: Callable[[int, int, int], None] | None = None,
             executor=None) -> GenerateReport:
    """Generate (or resume) the dataset of ``recipe`` at ``out``; see the module docstring.

    ``progress(plants_done, plants_total, rows)`` is called after every committed batch.
    ``executor`` runs the batches (default :class:`LocalExecutor`; a
    :class:`tisim.distributed.ray_backend.RayExecutor` runs them on Ray): whichever runs them,
    this process holds the lock, plans the batches and commits them in order, so the store's
    bytes are the same.
    Raises :class:`~tisim.errors.SizeError` before any work for a dataset that does not fit, :class:`DatasetError`
    for a damaged or foreign store, :class:`tisim.core.files.LockError` while another writer runs.
    """
    config = resolve_recipe(recipe, plants=plants, overrides=overrides)
    out = require(out, "output store", "out", error=DatasetError)  # judged by what it is (tisim.core.paths)
    if out.exists() and not out.is_dir():
        raise DatasetError(f"{out} is a file; --out must name a dataset store (a folder)")
    plan = check_dataset_size(config, out, _committed_rows(out))
    precision = ensure_initialized().precision
    # the precision the loops ran in is part of what made the pairs (f64 stores keep their fingerprints)
    fingerprint = _fingerprint(config if precision == "f64" else {**config, "precision": precision})
    out.mkdir(parents=True, exist_ok=True)
    with WriterLock(out / "writer.lock", f"dataset store {out}"):
        store = _open_store(out, config, fingerprint, precision)
        report = _fill(store, config, progress, executor)
    report.planned_pairs = plan["pairs"]
    return report


def _check_commit_fits(store: KernelStore, units: list) -> None:
    """Refuse a commit record that does not fit the recipe's batches (more batches, or more rows in one,
    than planned): continuing it would write plants twice or skip them."""
    planned, ends = 0, store.batch_rows
    if len(ends) > len(units):
        raise DatasetError(f"{store.path / 'commit.json'} records {len(ends)} batches but the recipe has {len(units)}; "
                           "the store does not belong to this recipe; choose another --out or remove it")
    previous = 0
    for (part, indices, _), end in zip(units, ends, strict=False):
        planned += len(indices) * rows_per_plant(part)
        if end > planned or end - previous > len(indices) * rows_per_plant(part):
            raise DatasetError(f"{store.path / 'commit.json'}: its batch ends {ends[:5]}... do not fit the recipe's "
                               "batches; the store is damaged; regenerate with the same command after deleting the store")
        previous = end


def _fill(store: KernelStore, config: dict, progress, executor=None) -> GenerateReport:
    """Run the batches the store has not committed (on ``executor``: each task runs a shard and encodes
    its rows) and commit each batch, in order: this process only checks, writes and records."""
    total = config["plant"]["plants"]
    every_unit = _units(config)
    _check_commit_fits(store, every_unit)
    units = every_unit[store.batches:]
    start, first, skipped, commit_s = time.perf_counter(), store.batches, 0, 0.0
    rows_before = store.rows
    executor = executor or LocalExecutor()
    layout = store.layout()
    origins, cursor = {}, store.rows  # per part: the planned row of its plant 0 (rows after the committed end)
    for part, indices, _ in units:
        origins.setdefault(id(part), cursor - int(indices[0]) * rows_per_plant(part))
        cursor += len(indices) * rows_per_plant(part)

    def results():  # part by part (a multi-part recipe), each part's batches on the executor, in order
        parts = [unit[0] for unit in units]
        for index, part in enumerate(parts):
            if index == 0 or part is not parts[index - 1]:
                offset = next(u[2] for u in units if u[0] is part)
                task = functools.partial(encode_batch, layout=layout, origin=origins[id(part)], id_offset=offset)
                yield from executor.map(task, part, [u[1] for u in units if u[0] is part],
                                        align=chunk_aligned_plants(part))

    for (_part, indices, offset), shards in zip(units, results(), strict=True):
        committing = time.perf_counter()
        store.commit([run for run, _ in shards])
        commit_s += time.perf_counter() - committing
        skipped += sum(dropped for _, dropped in shards)
        if progress is not None:
            progress(offset + int(indices[-1]) + 1, total, store.rows)
    wall = time.perf_counter() - start
    new_rows = store.rows - rows_before
    return GenerateReport(path=store.path, rows=store.rows, batches=store.batches, new_batches=store.batches - first,
                          wall_s=wall, pairs_per_s=new_rows / wall if wall > 0 and new_rows else 0.0,
                          bytes_on_disk=store.nbytes_on_disk(), skipped_diverged_rows=skipped, commit_s=commit_s)
