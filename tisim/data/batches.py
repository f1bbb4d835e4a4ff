"""One batch of plants, the unit of work of :func:`tisim.data.generate.generate`: run its closed loops,
solve their kernels and encode the rows for the store (a worker's task, in process or on Ray), and
the executor that runs batches in this process.
"""

from __future__ import annotations

from collections.abc import Callable, Iterator

import numpy as np

from ..core.kernel import solve_kernel
from ..core.transport import solve_transport_kernel
from ..errors import NonFiniteError
from ..loop.simulate import build_loop
from .chunks import KERNEL_ARRAYS, KERNEL_LAYOUTS, ChunkLayout, DatasetError, EncodedRows, encode_rows, kernel_size

__all__ = ["early_steps", "rows_per_plant", "run_batch", "encode_batch", "LocalExecutor", "EARLY_DEFAULTS"]

#: The early-transient keys of ``[dataset]`` and their defaults (off).
EARLY_DEFAULTS = {"early_until": 0.0, "early_every": 10}


def early_steps(config: dict) -> list[int]:
    """The extra sample steps of the early transient: multiples of ``early_every`` below
    ``early_until`` that are not already regular samples (multiples of ``sample_every``)."""
    dataset = config["dataset"]
    until, every = (dataset.get(k, v) for k, v in EARLY_DEFAULTS.items())
    end = min(round(until / config["grid"]["dt"]), (dataset["samples_per_plant"] - 1) * dataset["sample_every"])
    return [s for s in range(every, end, every) if s % dataset["sample_every"]]


def rows_per_plant(config: dict) -> int:
    """Samples of one plant: the regular ones and those of the early transient."""
    return config["dataset"]["samples_per_plant"] + len(early_steps(config))


def solve_rows(config: dict, lambda_hat: np.ndarray) -> np.ndarray:
    """The FD kernels of estimates (M, N) of a resolved recipe's plant class, as the store keeps them:
    packed triangles (reaction-diffusion) or (M, N) (transport), in the recipe's kernel dtype."""
    scheme, dtype, nx = config["kernel"]["scheme"], config["dataset"]["kernel_dtype"], config["grid"]["nx"]
    layout = KERNEL_LAYOUTS[config["plant"]["pde"]]
    if not len(lambda_hat):
        return np.empty((0, kernel_size(layout, nx)), dtype=dtype)
    if layout == "line":
        return solve_transport_kernel(lambda_hat, scheme, dtype=dtype)
    return solve_kernel(lambda_hat, scheme, triangle=True, dtype=dtype)


def run_batch(config: dict, indices: np.ndarray) -> tuple[dict, int]:
    """Run one batch of plants and return its rows (plant-major, time order) and the rows dropped."""
    dataset = config["dataset"]
    samples, every = dataset["samples_per_plant"], dataset["sample_every"]
    loop, lam, _ = build_loop(config, indices=indices, log_every=every, field_plants=len(indices))
    logs = loop.run((samples - 1) * every)  # samples at steps 0, every, ..., (samples - 1) every
    lambda_hat, times = logs.lambda_hat[:samples], logs.time[:samples]
    extra = early_steps(config)
    if extra:  # the early transient again from the same initial state (deterministic), logged densely
        early_every = dataset.get("early_every", EARLY_DEFAULTS["early_every"])
        early, _, _ = build_loop(config, indices=indices, log_every=early_every, field_plants=len(indices))
        early_logs = early.run(extra[-1])
        pick = np.array(extra) // early_every
        order = np.argsort(np.concatenate([np.arange(samples) * every, extra]), kind="stable")
        lambda_hat = np.concatenate([lambda_hat, early_logs.lambda_hat[pick]])[order]
        times = np.concatenate([times, early_logs.time[pick]])[order]
        samples = len(times)
    lambda_hat = np.ascontiguousarray(np.swapaxes(lambda_hat, 0, 1))  # (plants, samples, N)
    nx = config["grid"]["nx"]
    keep = np.isfinite(lambda_hat).all(axis=2)
    flat_keep = keep.reshape(-1)
    kept = lambda_hat.reshape(-1, nx)[flat_keep]
    try:  # every kept row in one launch, packed as the store keeps it
        kernels = solve_rows(config, kept)
    except NonFiniteError:
        for b in range(len(indices)):  # which plant (only on this error): one at a time
            try:
                solve_rows(config, lambda_hat[b, keep[b]])
            except NonFiniteError:
                raise DatasetError(
                    f"plant {int(indices[b])}: the FD kernel of its lambda_hat overflows (max |lambda_hat| "
                    f"{np.abs(lambda_hat[b, keep[b]]).max():.3g}); plants {int(indices[0])}-{int(indices[-1])} were not "
                    "written; use a smaller plant.lambda") from None
        raise
    rows = {
        "lambda_hat": kept,
        KERNEL_ARRAYS[KERNEL_LAYOUTS[config["plant"]["pde"]]]: kernels,
        "lambda_true": np.repeat(lam, samples, axis=0)[flat_keep],
        "plant_id": np.repeat(indices, samples)[flat_keep].astype(np.int64),
        "time": np.tile(times, len(indices))[flat_keep],
    }
    return rows, int((~flat_keep).sum())


def encode_batch(config: dict, indices: np.ndarray, *, layout: ChunkLayout, origin: int,
                  id_offset: int) -> tuple[EncodedRows, int]:
    """A worker's task: run the batch (:func:`run_batch`) and encode its rows for the store
    (:func:`tisim.data.store.encode_rows`) at the rows the plan gives them, ``origin + first plant x
    rows per plant`` (a batch after dropped rows is encoded again by the writer)."""
    rows, dropped = run_batch(config, indices)
    rows["plant_id"] = rows["plant_id"] + id_offset  # ids unique across the parts
    return encode_rows(layout, rows, origin + int(indices[0]) * rows_per_plant(config)), dropped


class LocalExecutor:
    """Runs every batch whole, in this process, one after the other (the default of :func:`tisim.data.generate.generate`).

    An executor's ``map(fn, config, batches, align)`` yields, for each batch in order, the list of the
    results of ``fn(config, shard)`` over the shards it split the batch into (here: the batch
    itself; shards of a multiple of ``align`` plants where it can); :class:`tisim.distributed.ray_backend.RayExecutor`
    runs the shards as Ray tasks.
    """

    workers = 1

    def map(self, fn: Callable, config: dict, batches, align: int = 1) -> Iterator[list]:
        for batch in batches:
            yield [fn(config, batch)]
