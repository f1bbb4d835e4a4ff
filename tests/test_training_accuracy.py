"""Issue 12's training options: the relative-L2 loss, per-point normalisation, the budgeted cosine,
the FNO and 'accurate' plans on a tiny store, and the dataset's early-transient sampling and parts."""

from __future__ import annotations

import numpy as np
import pytest
import torch

import tisim
from tisim.data.generate import generate, resolve_recipe
from tisim.data.store import KernelStore
from tisim.neural.operator import ARCHITECTURES, DeepONet, load_operator
from tisim.neural.training import BudgetCosine, TrainingError, relative_l2_loss, train

TINY = {
    "grid": {"nx": 15, "dt": 1e-4, "t_end": 0.04},
    "plant": {"lambda": {"family": "chebyshev", "amplitude": 25.0, "offset": 25.0}, "plants": 6,
              "g_range": [8.5, 9.5], "seed": 5},
    "kernel": {"scheme": "second_order"},
    "dataset": {"sample_every": 20, "batch_plants": 6, "chunk_rows": 64, "early_until": 0.004, "early_every": 5},
}


@pytest.fixture(scope="module")
def store(tmp_path_factory):
    tisim.init(arch="cpu")
    path = tmp_path_factory.mktemp("accuracy") / "tiny.zarr"
    generate(TINY, path)
    return path


def test_relative_l2_loss_is_the_hand_computation():
    k = torch.tensor([[3.0, 4.0, 0.0], [1.0, 0.0, 0.0]])
    k_hat = torch.tensor([[3.0, 4.0, 1.0], [0.0, 0.0, 0.0]])
    # sample 1: ||(0, 0, 1)|| / ||(3, 4, 0)|| = 1/5; sample 2: ||(-1, 0, 0)|| / 1 = 1; mean 0.6
    assert relative_l2_loss(k_hat, k).item() == pytest.approx(0.6)


def test_pointwise_normalisation_makes_every_varying_point_unit_variance():
    model = DeepONet(7, ARCHITECTURES["accurate"])
    lam = torch.randn(50, 7) * 3 + 10
    packed = torch.randn(50, 28) * torch.linspace(0.1, 10, 28)
    packed[:, 0] = 0.0  # k(x, 0) = 0 never varies
    model.set_normalisation(lam, packed)
    normalised = (packed - model.output_mean) / model.output_std
    assert torch.allclose(normalised[:, 1:].std(dim=0), torch.ones(27), atol=1e-5)
    assert torch.all(normalised[:, 0] == 0)
    assert model.input_std.shape == (7,)


def test_a_sensor_that_barely_moves_does_not_amplify_its_noise():
    """lambda_hat(0) never moves in the seed's loop (u(0) = 0): its own std is ~1e-5.  Its input std is
    floored at a fraction of the overall one, so a change of 1e-3 there moves the branch's input by
    far less than 1, and the sensors that do move keep their own std."""
    from tisim.neural.base import INPUT_STD_FLOOR

    model = DeepONet(7, ARCHITECTURES["accurate"])
    generator = torch.Generator().manual_seed(3)
    lam = torch.randn(200, 7, generator=generator) * torch.tensor([1e-5, 0.01, 5, 10, 10, 10, 10]) + 25
    model.set_normalisation(lam, torch.rand(200, 28, generator=generator))
    overall = float(lam.std())
    assert torch.allclose(model.input_std[:2], torch.full((2,), INPUT_STD_FLOOR * overall), rtol=1e-5)
    assert torch.allclose(model.input_std[3:], lam.std(dim=0)[3:], rtol=1e-6)
    moved = lam[:1].clone()
    moved[0, 0] += 1e-3
    shift = ((moved - model.input_mean) / model.input_std - (lam[:1] - model.input_mean) / model.input_std).abs()
    assert float(shift.max()) < 1e-3


def test_budget_cosine_decays_to_its_floor_over_the_horizon():
    optimizer = torch.optim.SGD([torch.nn.Parameter(torch.zeros(1))], lr=1.0)
    scheduler = BudgetCosine(optimizer, horizon=10, final_fraction=0.01)
    rates = []
    for _ in range(12):
        rates.append(optimizer.param_groups[0]["lr"])
        optimizer.step()
        scheduler.step()
    assert rates[0] == 1.0 and rates[5] == pytest.approx(0.505) and rates[10] == pytest.approx(0.01)
    assert all(a >= b for a, b in zip(rates, rates[1:], strict=False))
    assert scheduler.state_dict()["horizon"] == 10


def test_early_transient_rows_and_their_times(store):
    data = KernelStore(store)
    times = data.times()[data.plant_ids() == 0]
    steps = np.round(times / 1e-4).astype(int)
    # regular samples every 20 steps, and every 5 below t = 0.004 (40 steps)
    assert steps.tolist() == sorted(set(range(0, 40, 5)) | set(range(0, 400, 20)))
    assert "early_until" not in resolve_recipe("seed")["dataset"]  # old fingerprints unchanged


@pytest.mark.parametrize("config", ["accurate", "fno-tiny"])
def test_plans_train_and_load(store, tmp_path, config):
    plan = {"budget_minutes": 10.0}
    stopped = train(store, config, tmp_path / config, epochs=3, plan_overrides=plan, max_minutes=1e-9)
    assert stopped["epochs_done"] == 1 and stopped["epochs_planned"] == 3  # stopped by max_minutes, not finished
    assert stopped["cut_short"] is True
    metrics = train(store, config, tmp_path / config, epochs=3, plan_overrides=plan)  # resumes from the checkpoint
    assert metrics["epochs_done"] == 3 and metrics["epochs_this_call"] == 2 and np.isfinite(metrics["test"]["mean"])
    assert metrics["cut_short"] is False
    assert metrics["test"]["sup"] >= 0 and metrics["test"]["p90"] <= metrics["test"]["max"]
    if config == "accurate":  # DeepONets load through load_operator, their per-point buffers as saved
        assert load_operator(tmp_path / config).model.output_std.shape == (15 * 16 // 2,)


def test_budget_cuts_the_planned_epochs_and_bad_plans_are_refused(store, tmp_path):
    metrics = train(store, "accurate", tmp_path / "budget", epochs=50, plan_overrides={"budget_minutes": 1e-6})
    assert metrics["epochs_planned"] == 1 and metrics["epochs_done"] == 1
    bounded = train(store, "accurate", tmp_path / "bounded", epochs=1, plan_overrides={"lambda_hat_bound": 30.0})
    assert 0 < bounded["dropped_rows"] < KernelStore(store).rows
    assert bounded["test"]["count"] + bounded["train"]["count"] + bounded["dropped_rows"] == KernelStore(store).rows
    with pytest.raises(TrainingError, match="unknown loss"):
        train(store, "accurate", tmp_path / "bad", plan_overrides={"loss": "l1"})
    with pytest.raises(TrainingError, match="unknown training plan keys"):
        train(store, "accurate", tmp_path / "bad", plan_overrides={"lr": 1.0})
