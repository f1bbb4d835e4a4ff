"""Training the DeepONet on a dataset store: split by plant, Adam + StepLR, resumable, honest metrics."""

from __future__ import annotations

import json
import time
from collections.abc import Callable
from dataclasses import dataclass
from pathlib import Path

import numpy as np
import torch

from ..data.store import KernelStore
from .operator import ARCHITECTURES, DeepONet, default_device, save_operator

__all__ = ["TrainingPlan", "PLANS", "train", "relative_triangle_error", "split_by_plant"]


@dataclass(frozen=True)
class TrainingPlan:
    """Optimiser settings of a configuration (SPEC section 5 for ``seed``)."""

    epochs: int
    batch_size: int = 100
    learning_rate: float = 1e-3
    weight_decay: float = 1e-4
    step_size: int = 50
    gamma: float = 0.5


PLANS = {
    "seed": TrainingPlan(epochs=500, step_size=50),
    "light": TrainingPlan(epochs=150, batch_size=50, step_size=40, weight_decay=0.0),
    "tiny": TrainingPlan(epochs=5, batch_size=32, step_size=2),
}


def relative_triangle_error(k_hat: torch.Tensor, k: torch.Tensor) -> torch.Tensor:
    """||k - k_hat||_T / ||k||_T per sample over the triangle, for packed triangles (B, N (N+1)/2)."""
    return torch.sqrt(((k_hat - k) ** 2).sum(-1) / (k**2).sum(-1).clamp_min(1e-30))


def split_by_plant(plant_ids: np.ndarray, test_fraction: float, seed: int) -> tuple[np.ndarray, np.ndarray]:
    """Row indices (train, test): the test rows come from plants never seen in training."""
    plants = np.unique(plant_ids)
    rng = np.random.default_rng(seed)
    count = max(1, round(test_fraction * len(plants))) if len(plants) > 1 else 0
    test_plants = rng.permutation(plants)[:count]
    test = np.isin(plant_ids, test_plants)
    return np.flatnonzero(~test), np.flatnonzero(test)


def _summary(errors: torch.Tensor) -> dict:
    values = errors.detach().cpu().numpy()
    return {"mean": float(values.mean()), "median": float(np.median(values)), "max": float(values.max()),
            "count": int(values.size)}


def train(data: str | Path, config: str, out: str | Path, *, epochs: int | None = None, seed: int = 0,
          test_fraction: float = 0.1, device: torch.device | None = None, max_minutes: float | None = None,
          in_memory_limit_bytes: float = 2 * 2**30,
          progress: Callable[[int, int, float, float], None] | None = None) -> dict:
    """Train configuration ``config`` on the store ``data``; write the model to ``out``; return its metrics.

    A training split that fits in ``in_memory_limit_bytes`` (as float32) is loaded once; a
    larger one streams from the store through its torch Dataset, a chunk at a time.  A run
    that stops (interrupted, or ``max_minutes``) leaves ``out/train_state.pt``; the same call
    continues from it.  ``progress(epoch, epochs, train_loss, test_error_mean)`` per epoch.
    """
    if config not in ARCHITECTURES:
        raise ValueError(f"unknown configuration {config!r}; expected one of {sorted(ARCHITECTURES)}")
    plan = PLANS[config]
    epochs = plan.epochs if epochs is None else int(epochs)
    device = device or default_device()
    store = KernelStore(data)
    out = Path(out)
    out.mkdir(parents=True, exist_ok=True)
    torch.manual_seed(seed)
    train_rows, test_rows = split_by_plant(store.plant_ids(), test_fraction, seed)
    from torch.utils.data import DataLoader

    from ..data.store import triangle_size
    from ..data.torch_dataset import ChunkShuffleSampler, KernelTorchDataset

    train_data = KernelTorchDataset(store, train_rows, packed=True)
    streaming = len(train_rows) * (store.nx + triangle_size(store.nx)) * 4 > in_memory_limit_bytes
    if streaming:  # normalisation from a sample of the training rows
        sample = np.sort(np.random.default_rng(seed).choice(train_rows, size=min(len(train_rows), 5000), replace=False))
        train_lam, train_k = KernelTorchDataset(store, sample, packed=True).load(packed=True)
    else:
        train_lam, train_k = train_data.load(packed=True)
    test_lam, test_k = KernelTorchDataset(store, test_rows).load(packed=True) if len(test_rows) else (train_lam[:0], train_k[:0])
    model = DeepONet(store.nx, ARCHITECTURES[config])
    model.set_normalisation(train_lam, train_k)
    model.to(device)
    optimizer = torch.optim.Adam(model.parameters(), lr=plan.learning_rate, weight_decay=plan.weight_decay)
    scheduler = torch.optim.lr_scheduler.StepLR(optimizer, step_size=plan.step_size, gamma=plan.gamma)
    fingerprint = store.fingerprint()
    state_path = out / "train_state.pt"
    start_epoch, history = 0, []
    if state_path.exists():
        state = torch.load(state_path, map_location=device, weights_only=True)
        if state["fingerprint"] != fingerprint or state["config"] != config:
            raise ValueError(f"{state_path} belongs to another dataset or configuration; remove it or use another --out")
        model.load_state_dict(state["model"])
        optimizer.load_state_dict(state["optimizer"])
        scheduler.load_state_dict(state["scheduler"])
        start_epoch, history = int(state["epoch"]), json.loads(state["history"])
        torch.set_rng_state(state["rng"])
    train_lam, train_k = train_lam.to(device), train_k.to(device)
    target = (train_k - model.output_mean) / model.output_std
    started = time.perf_counter()
    generator = torch.Generator().manual_seed(seed)
    def batches():
        if streaming:
            loader = DataLoader(train_data, batch_size=plan.batch_size,
                                sampler=ChunkShuffleSampler(train_data, generator))
            for lam, packed in loader:
                lam, packed = lam.to(device), packed.to(device)
                yield lam, (packed - model.output_mean) / model.output_std
        else:
            order = torch.randperm(len(train_lam), generator=generator).to(device)
            for i in range(0, len(order), plan.batch_size):
                index = order[i : i + plan.batch_size]
                yield train_lam[index], target[index]

    for epoch in range(start_epoch, epochs):
        epoch_started = time.perf_counter()
        generator.manual_seed(seed * 1_000_003 + epoch)  # each epoch's order from (seed, epoch): resume == no stop
        model.train()
        total, count = 0.0, 0
        for lam, goal in batches():
            prediction = model.forward_normalised(lam)
            loss = ((prediction - goal) ** 2).mean()  # MSE over the triangle
            optimizer.zero_grad(set_to_none=True)
            loss.backward()
            optimizer.step()
            total, count = total + loss.item(), count + 1
        scheduler.step()
        test_error = evaluate(model, test_lam, test_k)["mean"] if len(test_rows) else float("nan")
        history.append({"epoch": epoch + 1, "train_loss": total / max(count, 1), "test_rel_l2_mean": test_error,
                        "seconds": time.perf_counter() - epoch_started})
        torch.save({"model": model.state_dict(), "optimizer": optimizer.state_dict(),
                    "scheduler": scheduler.state_dict(), "epoch": epoch + 1, "history": json.dumps(history),
                    "fingerprint": fingerprint, "config": config, "rng": torch.get_rng_state()}, state_path)
        if progress is not None:
            progress(epoch + 1, epochs, history[-1]["train_loss"], test_error)
        if max_minutes is not None and time.perf_counter() - started > 60 * max_minutes:
            break
    model.eval()
    metrics = {"train": evaluate(model, train_lam, train_k),
               "test": evaluate(model, test_lam, test_k) if len(test_rows) else None,
               "g9_path": g9_path_error(model, store.attrs.get("recipe")),
               "epochs_done": history[-1]["epoch"] if history else 0, "epochs_planned": epochs,
               "epochs_this_call": len(history) - start_epoch,
               # every epoch's time, over the calls that made them (a resumed run counts the earlier ones too)
               "train_seconds": sum(h.get("seconds", 0.0) for h in history), "history": history}
    save_operator(model, out, metadata={"config": config, "data": str(data), "data_fingerprint": fingerprint,
                                        "plan": plan.__dict__, "seed": seed, "metrics": metrics,
                                        "test_plants": np.unique(store.plant_ids()[test_rows]).tolist()})
    return metrics


def evaluate(model: DeepONet, lambda_hat: torch.Tensor, kernels: torch.Tensor, batch: int = 500) -> dict:
    """Relative L2 errors over the triangle (``kernels`` packed): mean, median, max."""
    model.eval()
    device = next(model.parameters()).device
    errors = []
    with torch.no_grad():
        for i in range(0, len(lambda_hat), batch):
            errors.append(relative_triangle_error(model.forward_packed(lambda_hat[i : i + batch].to(device)),
                                                  kernels[i : i + batch].to(device)))
    return _summary(torch.cat(errors)) if errors else {"mean": float("nan"), "median": float("nan"),
                                                        "max": float("nan"), "count": 0}


def g9_path_error(model: DeepONet, recipe: dict | None) -> dict | None:
    """Errors along the lambda_hat path of the seed's unseen g = 9 plant (FD loop of the recipe's settings).

    None when the recipe is not of the Chebyshev family (there is no g = 9 plant then).
    """
    if not recipe or recipe["plant"]["lambda"]["family"] != "chebyshev":
        return None
    from ..core.kernel import solve_kernel
    from ..loop.simulate import simulate

    spec = recipe["plant"]["lambda"]
    run = simulate({"grid": recipe["grid"], "kernel": {**recipe["kernel"], "reference": False},
                    "adaptation": recipe["adaptation"],
                    "plant": {"lambda": {**spec, "g": 9.0}, "u0": recipe["plant"]["u0"], "plants": 1},
                    "output": {"log_every": recipe["dataset"]["sample_every"], "field_plants": 1}})
    path = run.logs.lambda_hat[:, 0]
    path = path[np.isfinite(path).all(axis=1)]
    from ..data.store import pack_triangle

    reference = torch.as_tensor(pack_triangle(solve_kernel(path, recipe["kernel"]["scheme"])), dtype=torch.float32)
    return evaluate(model, torch.as_tensor(path, dtype=torch.float32), reference)
