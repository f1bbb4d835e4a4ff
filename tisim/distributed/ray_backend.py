"""Batches of plants as Ray tasks: the executor that :func:`tisim.data.generate.generate` and
:func:`tisim.experiments.sweep.run_sweep` take to run their work on a Ray cluster.

    with connect("auto"):                        # or "local" (a Ray started for the run), "host:port", "ray://..."
        generate("seed", "data/seed.zarr", executor=RayExecutor(arch="cuda"))

An executor maps ``fn(config, indices)`` over batches of plant indices and yields, batch by batch
and in order, the list of its shards' results (shards of a multiple of ``align`` plants where the
batch allows: a generation's shards then start on store chunk boundaries and each worker encodes
all of its chunks) (:class:`tisim.data.generate.LocalExecutor` runs each
batch whole in this process).  :class:`RayExecutor` splits each batch into shards (contiguous, at least two plants
where the batch has two) and runs each shard as a Ray task, keeping about two tasks per worker in
flight, so the driver commits batch k while the workers run the batches after it.

Why the results are the same: a plant draws from its own random stream (``default_rng([seed, b])``)
and its loop does not depend on the other plants of its batch (Taichi without fast math; the
neural backend's batched forward pass rounds the same for any batch of two plants or more on the
CPU, which is why a shard never holds one plant alone unless its batch does).  Each worker
process starts Taichi once (:func:`tisim.init` for the driver's arch and precision, its CPU thread
pool sized to the task's CPUs); ``arch="cuda"`` asks Ray for a share of a GPU per task.

Ray retries a task whose worker dies (``max_retries``); a task that raises is not retried and
its exception reaches the driver as itself.  Test hook: with ``TISIM_TEST_KILL_ONCE=<path>`` set
in the driver's environment, the first task that creates ``<path>`` kills its worker
(``os._exit(1)``) after its work and before its result is returned.
"""

from __future__ import annotations

import contextlib
import logging
import math
import os
import socket
from collections import deque
from collections.abc import Callable, Iterable, Iterator

import numpy as np

from ..core.backend import init as start_taichi
from ..core.backend import runtime
from ..errors import TisimError

__all__ = ["connect", "RayExecutor", "split_plants", "INSTALL_HINT"]

INSTALL_HINT = "install the distributed extra: pip install 'tisim[distributed]'"
KILL_HOOK = "TISIM_TEST_KILL_ONCE"

_started: tuple | None = None  # (arch, precision) this worker process started Taichi with
_remote = None  # the ray.remote of _task, made on first use


def _ray():
    try:
        import ray
    except ImportError:
        raise TisimError(f"--ray needs Ray; {INSTALL_HINT}") from None
    return ray


def _check_reachable(address: str) -> None:
    """One line naming ``address`` when nothing listens there (ray.init would wait, then print pages)."""
    target = address.removeprefix("ray://")
    host, _, port = target.rpartition(":")
    if not host or not port.isdigit():
        host, port = target, "10001" if address.startswith("ray://") else ""
    if not port:
        raise TisimError(f"--ray {address}: expected 'auto', HOST:PORT or ray://HOST:PORT")
    try:
        socket.create_connection((host, int(port)), timeout=5).close()
    except OSError as error:
        start = "`ray start --head` (ray:// talks to its client server, port 10001)" if address.startswith("ray://") \
            else f"`ray start --head --port {port}`"
        raise TisimError(f"cannot reach the Ray cluster at {address} ({error.strerror or error}); start one there with "
                         f"{start}, or give the address of a running one") from None


@contextlib.contextmanager
def connect(address: str | None = "local", *, num_cpus: int | None = None):
    """Ray for the ``with`` block: ``"local"`` (or None) starts one on this machine for the block,
    ``"auto"``, ``HOST:PORT`` or ``ray://HOST:PORT`` joins a running cluster.  Where Ray is already
    initialised in this process (a notebook, a test), that connection is used and left open."""
    ray = _ray()
    if ray.is_initialized():
        yield ray
        return
    quiet = {"log_to_driver": False, "logging_level": logging.WARNING}
    try:
        if address in (None, "local"):
            ray.init(address="local", num_cpus=num_cpus, include_dashboard=False, **quiet)  # a new one, always
        else:
            if address != "auto":
                _check_reachable(address)
            ray.init(address=address, **quiet)
    except TisimError:
        raise
    except Exception as error:  # Ray raises ConnectionError, RuntimeError, ValueError, ... with long texts
        first = (str(error).strip().splitlines() or [type(error).__name__])[0]
        where = "a local Ray" if address in (None, "local") else f"the Ray cluster at {address}"
        raise TisimError(f"cannot connect to {where} ({type(error).__name__}: {first})") from None
    try:
        yield ray
    finally:
        ray.shutdown()


def split_plants(batch: np.ndarray, parts: int, minimum: int = 2, align: int = 1) -> list[np.ndarray]:
    """``batch`` in at most ``parts`` contiguous shards of near-equal size, each of at least
    ``minimum`` plants (one shard where the batch has fewer), every shard but the last a multiple
    of ``align`` plants (its rows then fill whole store chunks)."""
    batch = np.asarray(batch)
    block = max(align, 1)
    blocks = -(-len(batch) // block)
    parts = max(1, min(parts, blocks, len(batch) // minimum))
    ends = [len(piece) * block for piece in np.array_split(np.arange(blocks), parts)]
    shards = np.split(batch, np.cumsum(ends)[:-1])
    if len(shards) > 1 and len(shards[-1]) < minimum:  # a short last block joins the shard before it
        shards[-2:] = [np.concatenate(shards[-2:])]
    return shards


def _claim(marker: str) -> bool:
    try:
        os.close(os.open(marker, os.O_CREAT | os.O_EXCL | os.O_WRONLY, 0o644))
    except FileExistsError:
        return False
    return True


def _worker_init(arch: str, precision: str, cpus: float) -> None:
    """Taichi once per worker process, its thread pool no larger than the task's CPUs."""
    global _started
    if _started != (arch, precision) or runtime() is None:
        os.environ.setdefault("TI_CPU_MAX_NUM_THREADS", str(max(1, int(cpus))))
        os.environ.setdefault("TISIM_ENCODE_THREADS", str(max(1, int(cpus))))  # the store encoding's threads
        start_taichi(arch=arch, precision=precision)
        _started = (arch, precision)


def _task(fn: Callable, config: dict, indices: np.ndarray, arch: str, precision: str, cpus: float,
          kill_marker: str | None):
    _worker_init(arch, precision, cpus)
    result = fn(config, indices)
    if kill_marker and _claim(kill_marker):
        os._exit(1)  # the test hook: this worker dies with its work done, its result lost
    return result


class RayExecutor:
    """Shards of each batch as Ray tasks (see the module docstring); call inside :func:`connect`.

    ``task_plants`` fixes the plants per task (default: each batch split over the workers);
    ``gpus_per_task`` defaults to 0.25 for ``arch="cuda"``, else 0.
    """

    def __init__(self, *, arch: str = "auto", precision: str = "f64", cpus_per_task: float = 1,
                 gpus_per_task: float | None = None, task_plants: int | None = None, max_retries: int = 3) -> None:
        self.arch, self.precision, self.cpus_per_task = arch, precision, cpus_per_task
        self.gpus_per_task = (0.25 if arch == "cuda" else 0.0) if gpus_per_task is None else gpus_per_task
        self.task_plants, self.max_retries = task_plants, max_retries
        self.kill_marker = os.environ.get(KILL_HOOK) or None

    @property
    def workers(self) -> int:
        """Tasks the cluster runs at once: its CPUs (and GPUs, when asked for) over a task's share."""
        resources = _ray().cluster_resources()
        slots = resources.get("CPU", 0) / self.cpus_per_task if self.cpus_per_task else math.inf
        if self.gpus_per_task:
            slots = min(slots, resources.get("GPU", 0) / self.gpus_per_task)
        if not slots or slots < 1:
            raise TisimError(f"the Ray cluster has no room for a task of {self.cpus_per_task} CPU(s) and "
                             f"{self.gpus_per_task} GPU(s) (it has {resources.get('CPU', 0)} CPUs, "
                             f"{resources.get('GPU', 0)} GPUs)")
        return int(slots) if math.isfinite(slots) else 1

    def _shards(self, batch: np.ndarray, workers: int, align: int) -> list[np.ndarray]:
        parts = math.ceil(len(batch) / self.task_plants) if self.task_plants else workers
        return split_plants(batch, parts, align=align)

    def map(self, fn: Callable, config: dict, batches: Iterable[np.ndarray], align: int = 1) -> Iterator[list]:
        ray = _ray()
        global _remote
        if _remote is None:
            _remote = ray.remote(_task)
        task = _remote.options(num_cpus=self.cpus_per_task, num_gpus=self.gpus_per_task, max_retries=self.max_retries)
        workers = self.workers
        window = 2 * workers
        config_ref = ray.put(config)
        pending: deque = deque()
        in_flight, batches = 0, iter(batches)
        try:
            while True:
                while in_flight < window or not pending:
                    batch = next(batches, None)
                    if batch is None:
                        break
                    shards = self._shards(batch, workers, align)
                    refs = [task.remote(fn, config_ref, s, self.arch, self.precision, self.cpus_per_task,
                                        self.kill_marker) for s in shards]
                    pending.append((batch, refs))
                    in_flight += len(refs)
                if not pending:
                    return
                batch, refs = pending.popleft()
                in_flight -= len(refs)
                yield self._gather(ray, refs, batch)
        finally:
            for _, refs in pending:  # the driver stopped early (an error, Ctrl-C): drop the rest
                for ref in refs:
                    with contextlib.suppress(Exception):
                        ray.cancel(ref)

    def _gather(self, ray, refs: list, batch: np.ndarray) -> list:
        try:
            return ray.get(refs)
        except ray.exceptions.RayTaskError as error:  # the task raised: its own exception, as itself
            cause = getattr(error, "cause", None)
            if isinstance(cause, Exception):
                raise cause from None
            raise TisimError(f"a Ray task for plants {int(batch[0])}-{int(batch[-1])} failed: "
                             f"{str(error).strip().splitlines()[0]}") from None
        except ray.exceptions.RayError as error:
            raise TisimError(f"a Ray task for plants {int(batch[0])}-{int(batch[-1])} failed ({type(error).__name__}, "
                             f"after {self.max_retries} retries); run the same command again to continue") from None
