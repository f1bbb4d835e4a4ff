"""Training a neural operator on a dataset store: a :class:`Trainer` with explicit collaborators.

``Trainer(model, data, optimizer, scheduler, device=..., checkpoint=...)`` runs epochs, evaluates
on the held-out plants and checkpoints after every epoch (atomically); :func:`train` is the
convenience wrapper the CLI uses: it builds the model, optimiser and scheduler of a named
configuration, trains, and writes the model directory.  Every epoch's shuffle comes from
(seed, epoch), so a resumed run ends with the weights of one that never stopped.  A non-finite
loss stops the run at that epoch and keeps the last good checkpoint.
"""

from __future__ import annotations

import json
import math
import time
from collections.abc import Callable, Iterator
from dataclasses import asdict, fields, replace
from pathlib import Path

import numpy as np
import torch

from ..core.cpu_kernels import check_pinned
from ..core.files import WriterLock
from ..core.options import COMMAND, INT32_MAX, as_integer, as_real
from ..core.paths import require
from ..data.store import KernelStore
from ..data.torch_dataset import ChunkShuffleSampler, KernelTorchDataset
from .base import OperatorError, TriangleModel, pinned_threads
from .checkpoint import Checkpoint, TrainingError
from .operator import default_device, save_operator
from .plans import PLANS, TrainingPlan, checked_numbers
from .registry import RENAMED, build_model, named_architecture

__all__ = ["TrainingPlan", "PLANS", "RENAMED", "LOSSES", "BudgetCosine", "mse_loss", "relative_l2_loss", "TrainingData", "Checkpoint", "Trainer", "TrainingError", "train",
           "evaluate", "relative_triangle_error", "split_by_plant", "pinned_threads"]


LossFunction = Callable[[torch.Tensor, torch.Tensor], torch.Tensor]


def mse_loss(prediction: torch.Tensor, target: torch.Tensor) -> torch.Tensor:
    """Mean squared error over the (normalised) triangle."""
    return ((prediction - target) ** 2).mean()


def relative_l2_loss(prediction: torch.Tensor, target: torch.Tensor) -> torch.Tensor:
    """The batch mean of the per-sample relative L2 error ||k - k_hat||_T / ||k||_T (physical units)."""
    return relative_triangle_error(prediction, target).mean()


relative_l2_loss.physical = True  # the Trainer passes physical kernels, not normalised ones
LOSSES = {"mse": mse_loss, "relative_l2": relative_l2_loss}


class BudgetCosine(torch.optim.lr_scheduler.LRScheduler):
    """Cosine decay from the base learning rate to ``final_fraction`` of it over ``horizon`` epochs
    (stepped once per epoch); ``horizon`` can be cut after the first epoch to fit a time budget,
    and is saved with the scheduler's state (a resumed run keeps the same curve)."""

    def __init__(self, optimizer: torch.optim.Optimizer, horizon: int, final_fraction: float = 0.01) -> None:
        self.horizon, self.final_fraction = int(horizon), float(final_fraction)
        super().__init__(optimizer)

    def factor(self, epoch: int) -> float:
        progress = min(epoch / max(self.horizon, 1), 1.0)  # plain floats: the state loads with weights_only
        return float(self.final_fraction + (1 - self.final_fraction) * 0.5 * (1 + math.cos(math.pi * progress)))

    def get_lr(self) -> list[float]:
        return [base * self.factor(self.last_epoch) for base in self.base_lrs]


def relative_triangle_error(k_hat: torch.Tensor, k: torch.Tensor) -> torch.Tensor:
    """||k - k_hat||_T / ||k||_T per sample over the triangle, for packed triangles (B, N (N+1)/2); over
    the N points for kernels of one variable (B, N)."""
    return torch.sqrt(((k_hat - k) ** 2).sum(-1) / (k**2).sum(-1).clamp_min(1e-30))


def split_by_plant(plant_ids: np.ndarray, test_fraction: float, seed: int) -> tuple[np.ndarray, np.ndarray]:
    """Row indices (train, test): the test rows come from plants never seen in training."""
    plants = np.unique(plant_ids)
    rng = np.random.default_rng(seed)
    count = max(1, round(test_fraction * len(plants))) if len(plants) > 1 else 0
    test_plants = rng.permutation(plants)[:count]
    test = np.isin(plant_ids, test_plants)
    return np.flatnonzero(~test), np.flatnonzero(test)


class TrainingData:
    """A store split by plant: the training rows (in memory, or streamed a chunk at a time when they
    would not fit in ``in_memory_limit_bytes`` as float32) and the test rows (in memory).

    ``lambda_hat_bound``: rows with max |lambda_hat| above it are left out of both (:attr:`dropped_rows`;
    an unprojected loop of an extreme plant drives lambda_hat to 600 and k to 1e8, swamping the normalisation)."""

    def __init__(self, store: KernelStore, *, test_fraction: float = 0.1, seed: int = 0,
                 in_memory_limit_bytes: float = 2 * 2**30, lambda_hat_bound: float | None = None) -> None:
        self.store, self.seed = store, seed
        self._resident = None
        self.train_rows, self.test_rows = split_by_plant(store.plant_ids(), test_fraction, seed)
        self.dropped_rows = 0
        if lambda_hat_bound is not None:
            inside = np.abs(store.lambda_hat()).max(axis=1) <= lambda_hat_bound
            self.dropped_rows = int((~inside).sum())
            self.train_rows, self.test_rows = self.train_rows[inside[self.train_rows]], self.test_rows[inside[self.test_rows]]
        self._dataset = KernelTorchDataset(store, self.train_rows, packed=True)
        self.streaming = len(self.train_rows) * (store.nx + store.kernel_size) * 4 > in_memory_limit_bytes
        if self.streaming:  # normalisation from a sample of the training rows
            sample = np.random.default_rng(seed).choice(self.train_rows, size=min(len(self.train_rows), 5000),
                                                        replace=False)
            self.train_lambda_hat, self.train_kernels = KernelTorchDataset(store, np.sort(sample)).load(packed=True)
        else:
            self.train_lambda_hat, self.train_kernels = self._dataset.load(packed=True)
        if len(self.test_rows):
            self.test_lambda_hat, self.test_kernels = KernelTorchDataset(store, self.test_rows).load(packed=True)
        else:
            self.test_lambda_hat, self.test_kernels = self.train_lambda_hat[:0], self.train_kernels[:0]

    @property
    def test_plants(self) -> list[int]:
        return np.unique(self.store.plant_ids()[self.test_rows]).tolist()

    def batches(self, batch_size: int, generator: torch.Generator, device: torch.device
                ) -> Iterator[tuple[torch.Tensor, torch.Tensor]]:
        """(lambda_hat, packed kernels) training batches in the order ``generator`` draws."""
        if self.streaming:
            loader = torch.utils.data.DataLoader(self._dataset, batch_size=batch_size,
                                                 sampler=ChunkShuffleSampler(self._dataset, generator))
            for lambda_hat, packed in loader:
                yield lambda_hat.to(device), packed.to(device)
            return
        if self._resident is None or self._resident[0].device != device:  # moved to the device once
            self._resident = (self.train_lambda_hat.to(device), self.train_kernels.to(device))
        lambda_hat, kernels = self._resident
        order = torch.randperm(len(lambda_hat), generator=generator).to(device)
        for i in range(0, len(order), batch_size):
            index = order[i : i + batch_size]
            yield lambda_hat[index], kernels[index]


class Trainer:
    """Epochs of ``optimizer`` steps on ``data`` for ``model``, with ``scheduler`` stepped per epoch.

    ``loss`` works on normalised packed triangles (default MSE), or on physical ones when it has
    ``loss.physical = True`` (:func:`relative_l2_loss`).  ``points_per_step`` (DeepONet) trains each
    step on that many triangle points drawn at random (from the epoch's generator);
    ``samples_per_epoch`` ends an epoch after that many shuffled rows (a model too slow for whole
    epochs in its budget); the test figure is on ``monitor_rows`` evenly spaced test rows, every
    ``monitor_every`` epochs and at the last epoch of a :meth:`fit` (it is only watched: the weights are
    the same whatever the interval; every epoch's cost 5% of `accurate`'s training).  ``checkpoint``
    (optional) is restored at construction and saved after every epoch.
    """

    def __init__(self, model: TriangleModel, data: TrainingData, optimizer: torch.optim.Optimizer,
                 scheduler: torch.optim.lr_scheduler.LRScheduler, *, batch_size: int, seed: int = 0,
                 device: torch.device | None = None, checkpoint: Checkpoint | None = None,
                 loss: LossFunction = mse_loss, points_per_step: int | None = None,
                 samples_per_epoch: int | None = None, monitor_rows: int = 256, monitor_every: int = 10) -> None:
        self.model, self.data, self.optimizer, self.scheduler = model, data, optimizer, scheduler
        self.points_per_step, self.samples_per_epoch = points_per_step, samples_per_epoch
        step = max(1, -(-len(data.test_lambda_hat) // monitor_rows))  # every epoch's test figure: evenly spaced rows
        self._monitor = (data.test_lambda_hat[::step], data.test_kernels[::step])
        self.monitor_every = as_integer(monitor_every, "monitor_every", 1)
        self._last_test = None  # the latest test figure (the progress shows it between monitored epochs)
        self.batch_size, self.seed, self.loss, self.checkpoint = batch_size, seed, loss, checkpoint
        self.device = device or next(model.parameters()).device
        self.epoch, self.history = 0, []
        if checkpoint is not None:
            checkpoint.restore(self)

    def run_epoch(self, monitor: bool = True) -> dict:
        """One pass over the training rows; returns its history entry (and checkpoints it); ``monitor``:
        with the test figure (else None in the entry)."""
        started = time.perf_counter()
        generator = torch.Generator().manual_seed(self.seed * 1_000_003 + self.epoch)  # resume == no stop
        self.model.train()
        total, count, seen = 0.0, 0, 0
        mean, std = self.model.output_mean, self.model.output_std
        physical = getattr(self.loss, "physical", False)
        size = mean.numel()
        for lambda_hat, packed in self.data.batches(self.batch_size, generator, self.device):
            if self.points_per_step and self.points_per_step < size:
                points = torch.randperm(size, generator=generator)[: self.points_per_step].to(self.device)
                output, packed = self.model.forward_normalised(lambda_hat, points), packed[:, points]
                m, s = mean[points], (std[points] if std.ndim else std)
            else:
                output, m, s = self.model.forward_normalised(lambda_hat), mean, std
            loss = self.loss(output * s + m, packed) if physical else self.loss(output, (packed - m) / s)
            if not torch.isfinite(loss):
                raise TrainingError(f"the loss became non-finite in epoch {self.epoch + 1}; the last good checkpoint"
                                    f" (epoch {self.epoch}) is kept; lower the learning rate or check the data")
            self.optimizer.zero_grad(set_to_none=True)
            loss.backward()
            self.optimizer.step()
            total, count, seen = total + loss.item(), count + 1, seen + len(lambda_hat)
            if self.samples_per_epoch is not None and seen >= self.samples_per_epoch:
                break
        self.scheduler.step()
        test = evaluate(self.model, *self._monitor)["mean"] if monitor else None
        if test is not None:
            self._last_test = test
        self.epoch += 1
        entry = {"epoch": self.epoch, "train_loss": total / max(count, 1), "test_rel_l2_mean": test,
                 "seconds": time.perf_counter() - started}
        self.history.append(entry)
        if self.checkpoint is not None:
            self.checkpoint.save(self)
        return entry

    def fit(self, epochs: int, *, max_minutes: float | None = None,
            progress: Callable[[int, int, float, float], None] | None = None) -> list[dict]:
        """Epochs up to ``epochs`` in total (a resumed run continues); stops early after ``max_minutes``."""
        started = time.perf_counter()
        while self.epoch < epochs:
            entry = self.run_epoch(monitor=(self.epoch + 1) % self.monitor_every == 0 or self.epoch + 1 >= epochs)
            if progress is not None:
                test = self._last_test
                progress(self.epoch, epochs, entry["train_loss"], float("nan") if test is None else test)
            if max_minutes is not None and time.perf_counter() - started > 60 * max_minutes:
                break
        return self.history


def evaluate(model: TriangleModel, lambda_hat: torch.Tensor, kernels: torch.Tensor, batch: int = 500) -> dict:
    """Per-sample errors on the triangle (``kernels`` packed; on the N points for a transport model): the
    relative L2 error's mean, median, p90 and max, the sup-norm error max |k - k_hat| (its max and its max
    relative to max |k|), and ``mse``, the mean of (k - k_hat)^2 over every point and sample (physical units)."""
    model.eval()
    device = next(model.parameters()).device
    relative, sup, scale, squares = [], [], [], 0.0
    with torch.no_grad():
        for i in range(0, len(lambda_hat), batch):
            k = kernels[i : i + batch].to(device)
            k_hat = model.forward_packed(lambda_hat[i : i + batch].to(device))
            relative.append(relative_triangle_error(k_hat, k))
            sup.append((k_hat - k).abs().amax(-1))
            scale.append(k.abs().amax(-1))
            squares += float(((k_hat - k).double() ** 2).sum())
    if not relative:  # no rows (a store of one plant has no test split): no figures, and valid JSON
        return {"mean": None, "median": None, "p90": None, "max": None, "sup": None, "sup_relative": None,
                "mse": None, "count": 0}
    values = torch.cat(relative).cpu().numpy().astype(np.float64)
    sup_values, scales = torch.cat(sup).cpu().numpy(), torch.cat(scale).cpu().numpy()
    return {"mean": float(values.mean()), "median": float(np.median(values)), "p90": float(np.quantile(values, 0.9)),
            "max": float(values.max()), "sup": float(sup_values.max()),
            "sup_relative": float((sup_values / np.maximum(scales, 1e-30)).max()),
            "mse": squares / (values.size * kernels.shape[-1]), "count": int(values.size)}


def training_range(data: TrainingData) -> dict:
    """Per grid point, the smallest and largest lambda_hat the model was trained on (the loop flags a
    plant whose estimate leaves it)."""
    values = data.train_lambda_hat.double()
    return {"min": values.min(dim=0).values.tolist(), "max": values.max(dim=0).values.tolist()}


def _plan(config: str, overrides: dict | None) -> TrainingPlan:
    if config in RENAMED:
        raise TrainingError(f"configuration {config!r} is now called {RENAMED[config]!r}")
    if config not in PLANS:
        raise TrainingError(f"unknown configuration {config!r}; expected one of {sorted(PLANS)}")
    plan = PLANS[config]
    unknown = set(overrides or {}) - {f.name for f in fields(TrainingPlan)}
    if unknown:
        raise TrainingError(f"unknown training plan keys {sorted(unknown)}")
    plan = replace(plan, **(overrides or {}))
    if plan.loss not in LOSSES:
        raise TrainingError(f"unknown loss {plan.loss!r}; expected one of {sorted(LOSSES)}")
    if plan.schedule not in ("step", "cosine"):
        raise TrainingError(f"unknown schedule {plan.schedule!r}; expected 'step' or 'cosine'")
    try:
        named_architecture(plan.architecture or config)
    except OperatorError as error:
        raise TrainingError(str(error)) from None
    return checked_numbers(plan)


def _fit_to_budget(trainer: Trainer, plan: TrainingPlan, epochs: int, progress, max_minutes: float | None) -> int:
    """Epochs until ``plan.budget_minutes`` of training time is spent, the cosine's horizon refitted
    after every epoch to what the rest of the budget allows at the recent pace (the mean of the last
    three epochs), so the schedule reaches its floor when the budget ends even if the shared machine
    speeds up or slows down.  Returns the epochs the run ended with; a resumed run goes on from its
    checkpoint's epoch, horizon and time spent; ``max_minutes`` stops this call early (resumably)."""
    budget, limit, started = 60.0 * plan.budget_minutes, epochs, time.perf_counter()
    horizon = trainer.scheduler.horizon if isinstance(trainer.scheduler, BudgetCosine) and trainer.epoch else limit
    while True:
        spent = sum(h.get("seconds", 0.0) for h in trainer.history)
        if trainer.epoch >= horizon or spent >= budget:
            return trainer.epoch
        trainer.fit(trainer.epoch + 1, progress=None if progress is None else
                    lambda epoch, _, loss, test, total=horizon: progress(epoch, total, loss, test))  # total: the horizon
        spent += trainer.history[-1]["seconds"]
        pace = float(np.mean([h["seconds"] for h in trainer.history[-3:]]))
        # longer or shorter as the pace changes, never past the plan's epochs
        horizon = max(trainer.epoch, min(limit, trainer.epoch + int(max(budget - spent, 0.0) / max(pace, 1e-9))))
        if isinstance(trainer.scheduler, BudgetCosine):
            trainer.scheduler.horizon = horizon
            if trainer.checkpoint is not None:  # the horizon with the epoch it belongs to
                trainer.checkpoint.save(trainer)
        if max_minutes is not None and time.perf_counter() - started > 60 * max_minutes:
            return horizon


def train(data: str | Path, config: str, out: str | Path, *, epochs: int | None = None, seed: int = 0,
          test_fraction: float = 0.1, device: torch.device | None = None, max_minutes: float | None = None,
          in_memory_limit_bytes: float = 2 * 2**30, plan_overrides: dict | None = None,
          progress: Callable[[int, int, float, float], None] | None = None) -> dict:
    """Train configuration ``config`` on the store ``data``; write the model to ``out``; return its metrics.

    The model, Adam, the schedule and the loss come from the configuration's :data:`PLANS` entry
    (``plan_overrides`` replaces fields of it: the ablations); a run that stops (interrupted, or
    ``max_minutes``) leaves ``out/train_state.pt`` and the same call continues from it.
    ``progress(epoch, epochs, train_loss, test_error_mean)`` per epoch.
    """
    plan = _plan(config, plan_overrides)
    epochs = plan.epochs if epochs is None else as_integer(epochs, "epochs", 1, INT32_MAX, "a count torch takes")
    # at least one plant must be left to train on: a fraction of 1 tests on every plant
    test_fraction = as_real(test_fraction, "test_fraction", 0.0, 0.99)
    seed = COMMAND["--seed"].check(seed, "seed")  # the one schema (tisim.core.options): no float seeds, no nan minutes
    max_minutes = None if max_minutes is None else COMMAND["--max-minutes"].check(max_minutes, "max_minutes")
    device = device or default_device()
    store = KernelStore(require(data, "input folder", "data"))  # judged by what they are (tisim.core.paths)
    if plan.pde is not None and store.pde != plan.pde:
        raise TrainingError(f"{data} is a dataset store of the {store.pde} plant class, but configuration {config!r} is "
                            f"for {plan.pde} stores; use another configuration (e.g. light, accurate, fno) or a "
                            f"{plan.pde} store")
    out = require(out, "output folder", "out")
    out.mkdir(parents=True, exist_ok=True)
    # torch's CPU kernels (tisim.core.cpu_kernels: AVX2 on every x86-64 CPU), recorded with the metrics
    cpu_kernels = check_pinned() if torch.device(device).type == "cpu" else None
    with WriterLock(out / "writer.lock", f"model directory {out}"), pinned_threads(plan.threads):
        torch.manual_seed(seed)
        split = TrainingData(store, test_fraction=test_fraction, seed=seed, in_memory_limit_bytes=in_memory_limit_bytes,
                             lambda_hat_bound=plan.lambda_hat_bound)
        # the architecture's family with the store's plant class: a transport store makes a transport model
        model = build_model(store.nx, named_architecture(plan.architecture or config), pde=store.pde)
        model.set_normalisation(split.train_lambda_hat, split.train_kernels)
        model.to(device)
        # foreach: the parameters' updates in a few calls, not ten per tensor (the same weights, bit for bit)
        optimizer = torch.optim.Adam(model.parameters(), lr=plan.learning_rate, weight_decay=plan.weight_decay,
                                     foreach=True)
        scheduler = (BudgetCosine(optimizer, epochs, plan.final_lr_fraction) if plan.schedule == "cosine" else
                     torch.optim.lr_scheduler.StepLR(optimizer, step_size=plan.step_size, gamma=plan.gamma))
        checkpoint = Checkpoint(out / "train_state.pt", fingerprint=store.fingerprint(),
                                config=config if not plan_overrides else f"{config}:{json.dumps(plan_overrides, sort_keys=True)}")
        trainer = Trainer(model, split, optimizer, scheduler, batch_size=plan.batch_size, seed=seed, device=device,
                          checkpoint=checkpoint, loss=LOSSES[plan.loss], points_per_step=plan.points_per_step,
                          samples_per_epoch=plan.samples_per_epoch)
        start = trainer.epoch
        if plan.budget_minutes is not None:
            epochs = _fit_to_budget(trainer, plan, epochs, progress, max_minutes)
            history = trainer.history
        else:
            history = trainer.fit(epochs, max_minutes=max_minutes, progress=progress)
        every = max(1, -(-len(split.train_lambda_hat) // 2000))  # the training figure on <= 2000 evenly spaced rows
        metrics = {"train": evaluate(model, split.train_lambda_hat[::every], split.train_kernels[::every]),
                   "test": evaluate(model, split.test_lambda_hat, split.test_kernels) if len(split.test_rows) else None,
                   "epochs_done": trainer.epoch, "epochs_planned": epochs, "epochs_this_call": trainer.epoch - start,
                   # stopped by max_minutes before the planned work was done: not the plan's model yet
                   "cut_short": trainer.epoch < epochs, "threads": plan.threads, "cpu_kernels": cpu_kernels,
                   "dropped_rows": split.dropped_rows,
                   # every epoch's time, over the calls that made them (a resumed run counts the earlier ones too)
                   "train_seconds": sum(h.get("seconds", 0.0) for h in history), "history": history}
        save_operator(model, out, metadata={"config": config, "data": str(data), "data_fingerprint": store.fingerprint(),
                                            "plan": asdict(plan), "seed": seed, "metrics": metrics,
                                            "test_plants": split.test_plants,
                                            "lambda_hat_range": training_range(split)})
    return metrics
