"""Training plans: what each named configuration trains (its optimiser, schedule, loss, epochs and
architecture), and the checks of a plan's numbers.  :mod:`tisim.neural.training` runs them."""

from __future__ import annotations

from dataclasses import dataclass, replace

from ..core.options import INT32_MAX, as_integer, as_real

__all__ = ["TrainingPlan", "PLANS", "checked_numbers"]


@dataclass(frozen=True)
class TrainingPlan:
    """Optimiser settings of a configuration (docs/math.md, section 5, for ``paper``).

    ``loss``: ``"mse"`` (normalised outputs, the seed's) or ``"relative_l2"`` (per-sample relative L2
    on the triangle, physical units: the metric itself).  ``schedule``: ``"step"`` (StepLR) or
    ``"cosine"`` (:class:`tisim.neural.training.BudgetCosine`, down to ``final_lr_fraction`` over ``epochs``).  Every plan
    is a fixed amount of work (epochs of optimiser steps), so the same command ends with the same
    weights on a loaded machine; ``budget_minutes`` (off in every plan, an ablation's override)
    instead refits the cosine's horizon to a wall-clock budget after every epoch.  ``threads``:
    torch's intra-op threads while training, pinned (the weights depend on the count; one
    thread is also the fastest on a shared machine).  ``architecture``: the
    :data:`tisim.neural.registry.ARCHITECTURES` entry (default: the plan's name).
    """

    epochs: int
    batch_size: int = 100
    learning_rate: float = 1e-3
    weight_decay: float = 1e-4
    step_size: int = 50
    gamma: float = 0.5
    loss: str = "mse"
    schedule: str = "step"
    final_lr_fraction: float = 0.01
    budget_minutes: float | None = None
    architecture: str | None = None
    points_per_step: int | None = None  # DeepONet: train each step on this many random triangle points
    samples_per_epoch: int | None = None  # an epoch of this many shuffled rows (default: all of them)
    lambda_hat_bound: float | None = None  # train and test on rows with max |lambda_hat| <= this only
    threads: int = 1
    pde: str | None = None  # the plant class whose stores the plan is for (None: either)


PLANS = {
    "paper": TrainingPlan(epochs=500, step_size=50),
    "light": TrainingPlan(epochs=150, batch_size=50, step_size=40, weight_decay=0.0),
    "tiny": TrainingPlan(epochs=5, batch_size=32, step_size=2),
    # issue 12: light's size with per-point normalisation, the relative L2 loss, a cosine over the
    # epochs and 600 random triangle points per step (the main job's, on the seed-varied recipe)
    "accurate": TrainingPlan(epochs=400, batch_size=64, learning_rate=2e-3, weight_decay=0.0, loss="relative_l2",
                             schedule="cosine", points_per_step=600, lambda_hat_bound=100.0),
    "fno": TrainingPlan(epochs=60, batch_size=16, learning_rate=3e-3, weight_decay=0.0, loss="relative_l2",
                        schedule="cosine", samples_per_epoch=512, lambda_hat_bound=100.0),
    "fno-tiny": TrainingPlan(epochs=3, batch_size=8, learning_rate=3e-3, weight_decay=0.0, loss="relative_l2",
                             schedule="cosine"),
    # the transport class (issue 27, docs/operators.md): the notebook's DeepONet and its 500 epochs of MSE;
    # a pointwise-normalised DeepONet on the relative L2 loss (batch 32, lr 5e-3: docs/transport.md); a 1-D FNO
    "transport-paper": TrainingPlan(epochs=500, step_size=100, weight_decay=0.0, pde="transport"),
    "transport": TrainingPlan(epochs=150, batch_size=32, learning_rate=5e-3, weight_decay=0.0, loss="relative_l2",
                              schedule="cosine", pde="transport"),
    "transport-fno": TrainingPlan(epochs=60, batch_size=32, learning_rate=3e-3, weight_decay=0.0, loss="relative_l2",
                                  schedule="cosine", samples_per_epoch=2048, pde="transport"),
}



#: the plan's numbers and their bounds (the one schema's helpers: tisim.core.options); None where optional
_COUNTS = ("epochs", "batch_size", "step_size", "threads", "points_per_step", "samples_per_epoch")
_POSITIVE = ("learning_rate", "gamma", "final_lr_fraction", "budget_minutes", "lambda_hat_bound")


def checked_numbers(plan: TrainingPlan) -> TrainingPlan:
    """``plan`` with every count an integer >= 1 and every rate finite (> 0; weight decay >= 0)."""
    changes = {name: as_integer(getattr(plan, name), name, 1, INT32_MAX, "a count torch takes")
               for name in _COUNTS if getattr(plan, name) is not None}
    changes.update({name: as_real(getattr(plan, name), name, 0.0, low_open=True)
                    for name in _POSITIVE if getattr(plan, name) is not None})
    changes["weight_decay"] = as_real(plan.weight_decay, "weight_decay", 0.0)
    return replace(plan, **changes)
