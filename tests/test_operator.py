"""DeepONet: shapes, gradients, a tiny training run, checkpoints, and the neural source in the loop."""

import json

import numpy as np
import pytest
import torch

import tisim
from tisim.core.metrics import triangle_rel_l2
from tisim.data.generate import generate
from tisim.experiments.sweep import run_sweep, sweep_families
from tisim.neural.operator import ARCHITECTURES, ROW_BLOCK, DeepONet, OperatorError, load_operator
from tisim.neural.training import pinned_threads, split_by_plant, train

TINY = {
    "grid": {"nx": 21, "dt": 1e-4, "t_end": 0.05},
    "plant": {"lambda": {"family": "chebyshev", "amplitude": 25.0, "offset": 25.0}, "plants": 10,
              "g_range": [8.5, 9.5], "seed": 3},
    "kernel": {"scheme": "second_order"},
    "dataset": {"sample_every": 10, "batch_plants": 10, "chunk_rows": 64},
}


@pytest.fixture(scope="module")
def tiny_model(tmp_path_factory):
    root = tmp_path_factory.mktemp("operator")
    generate(TINY, root / "tiny.zarr")
    metrics = train(root / "tiny.zarr", "tiny", root / "model", epochs=8, seed=0)
    return root, metrics


@pytest.mark.parametrize("name", ["tiny", "light", "paper"])
def test_shapes_backward_and_every_parameter_used(name):
    nx = 21 if name != "paper" else 31
    model = DeepONet(nx, ARCHITECTURES[name])
    lam = torch.randn(3, nx)
    out = model(lam)
    assert out.shape == (3, nx, nx)
    assert torch.all(torch.triu(out, 1) == 0)
    out.sum().backward()
    unused = [n for n, p in model.named_parameters() if p.grad is None or not torch.any(p.grad != 0)]
    assert unused == []


def test_paper_architecture_size():
    assert abs(sum(p.numel() for p in DeepONet(101, ARCHITECTURES["paper"]).parameters()) - 18.8e6) < 0.1e6


def test_trunk_is_cached_in_eval_mode():
    model = DeepONet(11, ARCHITECTURES["tiny"]).eval()
    first = model.trunk_basis()
    assert model.trunk_basis() is first
    model.train()
    assert model.trunk_basis() is not first


def test_the_trunk_runs_once_per_model_and_grid_in_the_loop_and_on_another_grid():
    """What does not depend on lambda_hat (the trunk on the grid's points) is evaluated once per model and
    grid, not per call: a spy on the trunk counts its forward passes (issue 28, item 6)."""
    from tisim.neural.base import output_points, resample_line
    from tisim.neural.operator import NeuralKernels

    torch.manual_seed(0)
    model = DeepONet(21, ARCHITECTURES["tiny"]).double().eval()
    passes = []
    model.trunk.register_forward_hook(lambda module, inputs, output: passes.append(inputs[0].shape[0]))
    function = NeuralKernels(model, torch.device("cpu"))
    run = tisim.simulate("seed", grid={"nx": 21, "t_end": 2e-4}, kernel={"source": "neural"}, kernel_function=function)
    assert run.summary["steps"] == 20 and passes == [21 * 22 // 2]  # 21 refreshes, one trunk pass
    lam = torch.as_tensor(tisim.families.chebyshev(41, np.linspace(8.5, 9.5, 3)))
    with torch.inference_mode():
        first, again = model.packed_on_grid(lam), model.packed_on_grid(lam)
    assert passes == [231, 41 * 42 // 2]  # another grid: its own pass, once
    # the same bits as the pass made afresh
    points = output_points(model.layout, 41, lam.device, lam.dtype)
    with torch.inference_mode():
        fresh = model._merge(resample_line(lam, 21), model._trunk_at(points))
    mean, std = model._normalisation_on(41)
    assert torch.equal(first, again) and torch.equal(first, fresh * std + mean)
    del passes[2:]  # the test's own pass above
    with torch.no_grad():  # new weights in place (a load_state_dict): the basis is made again, once
        model.trunk[0].weight.mul_(2.0)
    with torch.inference_mode():
        model.packed_on_grid(lam), model.packed_on_grid(lam)
    assert passes == [231, 861, 861]


def test_split_is_by_plant():
    ids = np.repeat(np.arange(20), 5)
    train_rows, test_rows = split_by_plant(ids, 0.1, seed=0)
    assert set(ids[train_rows]).isdisjoint(ids[test_rows]) and len(set(ids[test_rows])) == 2


def test_training_lowers_the_loss_and_checkpoint_round_trips(tiny_model):
    root, metrics = tiny_model
    history = metrics["history"]
    assert history[-1]["train_loss"] < 0.5 * history[0]["train_loss"]
    loaded = load_operator(root / "model", nx=21, device=torch.device("cpu"))
    info = json.loads((root / "model" / "model.json").read_text())
    # the loaded model is the trained one: its test figures are the ones the trainer measured on the
    # model in memory before saving it (a loader that dropped a buffer or rebuilt another
    # architecture would give others)
    from tisim.data.store import KernelStore
    from tisim.neural.training import TrainingData, evaluate

    split = TrainingData(KernelStore(root / "tiny.zarr"), test_fraction=0.1, seed=0)
    assert evaluate(loaded.model, split.test_lambda_hat, split.test_kernels) == metrics["test"]
    assert info["nx"] == 21 and info["config"] == "tiny" and "data_fingerprint" in info
    from tisim.data.store import KernelStore

    store = KernelStore(root / "tiny.zarr")  # the range the loop flags against: the training rows' extremes
    train_rows = ~np.isin(store.plant_ids(), info["test_plants"])
    np.testing.assert_allclose(info["lambda_hat_range"]["min"], store.lambda_hat()[train_rows].min(axis=0), rtol=1e-6)
    np.testing.assert_allclose(info["lambda_hat_range"]["max"], store.lambda_hat()[train_rows].max(axis=0), rtol=1e-6)
    assert info["metrics"]["test"]["count"] > 0


def test_resume_continues_from_the_saved_epoch(tiny_model, tmp_path):
    root, _ = tiny_model
    first = train(root / "tiny.zarr", "tiny", tmp_path / "m", epochs=2)
    again = train(root / "tiny.zarr", "tiny", tmp_path / "m", epochs=4)
    assert first["epochs_done"] == 2 and again["epochs_done"] == 4
    assert [h["epoch"] for h in again["history"]] == [1, 2, 3, 4]
    assert first["epochs_this_call"] == 2 and again["epochs_this_call"] == 2
    # stopped after 2 epochs and continued gives the weights of 4 epochs without a stop
    straight = train(root / "tiny.zarr", "tiny", tmp_path / "straight", epochs=4)
    assert straight["train"] == again["train"]
    resumed, whole = load_operator(tmp_path / "m").model, load_operator(tmp_path / "straight").model
    for (name, a), (_, b) in zip(resumed.state_dict().items(), whole.state_dict().items(), strict=True):
        assert torch.equal(a, b), name


def test_wrong_grid_and_damaged_files_refused(tiny_model, tmp_path):
    root, _ = tiny_model
    with pytest.raises(OperatorError, match="nx = 21"):
        load_operator(root / "model", nx=101)
    broken = tmp_path / "broken"
    broken.mkdir()
    (broken / "model.json").write_text((root / "model" / "model.json").read_text())
    (broken / "model.safetensors").write_bytes(b"\x00" * 64)
    with pytest.raises(OperatorError, match="model.safetensors is 64 bytes, but model.json's architecture holds"):
        load_operator(broken)
    data = bytearray((root / "model" / "model.safetensors").read_bytes())
    data[-1] ^= 0x01  # the right size and header, one bit of the last weight flipped
    (broken / "model.safetensors").write_bytes(bytes(data))
    with pytest.raises(OperatorError, match="model.safetensors cannot be loaded: its sha256 does not match"):
        load_operator(broken)
    (broken / "model.json").write_text("{")
    with pytest.raises(OperatorError, match="damaged"):
        load_operator(broken)
    with pytest.raises(OperatorError, match="no model.json"):
        load_operator(tmp_path)


def test_neural_source_runs_in_the_loop(tiny_model):
    root, _ = tiny_model
    run = tisim.simulate({**{k: v for k, v in TINY.items() if k != "dataset"}},
                         kernel={"source": "neural", "model": str(root / "model"), "reference": True},
                         plant={"plants": 2}, output={"log_every": 50})
    assert run.summary["plants"] == 2 and not any(run.summary["diverged"])
    # the logged kernel error is the model's error against FD at the logged estimates, recomputed here
    function = load_operator(root / "model").kernel_function()
    for entry in (0, len(run.logs.time) // 2, -1):
        lambda_hat = run.logs.lambda_hat[entry]
        expected = triangle_rel_l2(function(lambda_hat), tisim.solve_kernel(lambda_hat, "second_order"))
        np.testing.assert_allclose(run.logs.kernel_error[entry], expected, rtol=1e-5)
    assert run.summary["kernel_rel_l2_mean"] == pytest.approx(float(np.nanmean(run.logs.kernel_error)))
    with pytest.raises(OperatorError, match="nx = 21"):
        tisim.simulate("seed", kernel={"source": "neural", "model": str(root / "model")}, grid={"t_end": 0.001})
    # the in-place path (into the loop's own buffer) runs the same loop as the plain callable
    function = load_operator(root / "model").kernel_function()
    scenario = {k: v for k, v in TINY.items() if k != "dataset"}
    plain = tisim.simulate(scenario, kernel={"source": "neural"}, plant={"plants": 2},
                           kernel_function=lambda a: function(a))
    fast = tisim.simulate(scenario, kernel={"source": "neural"}, plant={"plants": 2}, kernel_function=function)
    np.testing.assert_array_equal(plain.logs.final_u, fast.logs.final_u)
    np.testing.assert_array_equal(plain.logs.scalars, fast.logs.scalars)


def test_neural_kernels_into_a_buffer(tiny_model):
    root, _ = tiny_model
    loaded = load_operator(root / "model")
    function, model = loaded.kernel_function(), loaded.model
    lam = np.random.default_rng(3).uniform(0, 50, (3, model.nx))
    padded = np.concatenate([lam, np.repeat(lam[-1:], ROW_BLOCK - len(lam), axis=0)])  # the plug-in's block
    with torch.no_grad(), pinned_threads(1):  # the plug-in's one thread: a product's bits depend on the count
        expected = model(torch.as_tensor(padded, dtype=torch.float32)).double().numpy()[:len(lam)]
    np.testing.assert_array_equal(function(lam), expected)
    out = np.full((3, model.nx, model.nx), 7.0)
    assert function.into(lam, out) is out
    lower = np.tril(np.ones((model.nx, model.nx), dtype=bool))
    np.testing.assert_array_equal(out[:, lower], expected[:, lower])
    assert (out[:, ~lower] == 7.0).all()  # above the diagonal: untouched
    out32 = np.zeros((3, model.nx, model.nx), dtype=np.float32)
    np.testing.assert_allclose(function.into(lam, out32), expected, rtol=1e-6, atol=1e-6)
    with pytest.raises(ValueError, match="out must be"):
        function.into(lam, np.zeros((2, model.nx, model.nx)))
    with pytest.raises(ValueError, match="out must be"):
        function.into(lam, np.zeros((3, model.nx, model.nx))[:, :, ::-1])


def test_sweep_experiment_with_the_tiny_model(tiny_model, tmp_path):
    root, _ = tiny_model
    report = run_sweep(root / "model", tmp_path / "sweep", plants=6, t_end=0.005, neural_update_every=5,
                       log=lambda m: None)
    assert set(report["results"]) == {f"{f}/{b}" for f in ("chebyshev", "random_smooth") for b in ("fd", "neural", "frozen")}
    # each entry's figures, recomputed from a run of the same plants outside the sweep
    overrides = sweep_families(6)["chebyshev"]
    kernel = {"source": "neural", "scheme": "seed", "quadrature": "seed", "reference": True,
              "model": str(root / "model"), "update_every": 5}
    run = tisim.simulate("seed", grid={"t_end": 0.005, "nx": 21}, kernel=kernel,
                         output={"log_every": 1000, "field_plants": 3}, **overrides)
    final = np.array(run.summary["final_u_l2"], dtype=float)
    neural = report["results"]["chebyshev/neural"]
    assert neural["plants"] == 3
    assert neural["regulated_fraction"] == pytest.approx(np.mean(final < 1e-2 * run.logs.series("u_l2")[0]))
    per_plant = np.nanmean(run.logs.kernel_error, axis=0)
    assert neural["kernel_rel_l2_quantiles"]["0.5"] == pytest.approx(float(np.median(per_plant)), rel=1e-6)
    assert neural["kernel_rel_l2_max"] == pytest.approx(float(np.nanmax(run.logs.kernel_error)), rel=1e-6)
    assert neural["final_u_l2_quantiles"]["0.9"] == pytest.approx(float(np.quantile(final, 0.9)), rel=1e-9)
    assert (tmp_path / "sweep" / "sweep-chebyshev-worst.rrd").stat().st_size > 0
    assert f"| chebyshev/neural | 3 | {neural['regulated_fraction']:.1%} |" in (tmp_path / "sweep" / "report.md").read_text()
    # started again with the same arguments, the finished runs are kept (nothing is rerun)
    messages = []
    again = run_sweep(root / "model", tmp_path / "sweep", plants=6, t_end=0.005, neural_update_every=5,
                      log=messages.append)
    assert again["results"] == json.loads(json.dumps(report["results"]))
    assert all("kept" in m for m in messages) and len(messages) == 6


def test_streaming_training_from_the_store(tiny_model, tmp_path):
    root, _ = tiny_model
    metrics = train(root / "tiny.zarr", "tiny", tmp_path / "stream", epochs=10, in_memory_limit_bytes=0)
    history = metrics["history"]
    assert history[-1]["train_loss"] < 0.5 * history[0]["train_loss"]
    assert metrics["test"]["count"] > 0


@pytest.mark.parametrize("name", ["tiny", "fno-tiny"])
def test_a_plants_neural_kernel_does_not_depend_on_the_batch_it_shares(name):
    """Ray shards and local batches give the same bits: each row of any batch size equals that row
    inside a batch of 64 (a CPU matrix product changes code path with the row count)."""

    from tisim.neural.operator import NeuralKernels
    from tisim.neural.registry import ARCHITECTURES, build_model

    torch.manual_seed(3)
    model = build_model(21, ARCHITECTURES[name]).eval()
    function = NeuralKernels(model, torch.device("cpu"))
    lambda_hat = np.random.default_rng(0).uniform(-20, 20, (64, 21))
    whole = function(lambda_hat)
    for size in (1, 2, 3, 5, 7, 9, 13):
        for start in (0, 64 - size):
            np.testing.assert_array_equal(function(lambda_hat[start:start + size]), whole[start:start + size],
                                          err_msg=f"batch of {size} from row {start}")


@pytest.mark.parametrize("name", ["tiny", "fno-tiny"])
def test_forward_packed_of_the_first_rows_is_the_whole_outputs_first_rows(name):
    """``rows=`` (the plug-in's padded blocks): the network runs on the whole block and only the kept
    rows get the elementwise rest (bias, normalisation); the bits are those of the whole output's rows."""
    from tisim.neural.registry import ARCHITECTURES, build_model

    torch.manual_seed(4)
    model = build_model(21, ARCHITECTURES[name]).eval()
    with torch.no_grad():  # a normalisation that is not the identity, and a bias
        model.output_mean.uniform_(-1, 1)
        model.output_std.uniform_(0.5, 2)
        if hasattr(model, "bias"):
            model.bias.fill_(0.3)
    block = torch.as_tensor(np.random.default_rng(1).uniform(-20, 20, (8, 21)), dtype=torch.float32)
    with torch.inference_mode():
        whole = model.forward_packed(block)
        for rows in (1, 3, 7, 8):
            kept = model.forward_packed(block, rows=rows)
            assert kept.shape == (rows, whole.shape[1])
            assert torch.equal(kept, whole[:rows])


def test_the_test_figure_is_watched_every_few_epochs_and_changes_no_weight(tiny_model):
    """Trainer(monitor_every=3): the test figure at epochs 3 and 6 and at the last, the same values as
    a run that watches every epoch, and the same weights (watching buys no accuracy, and costs none)."""
    from tisim.data.store import KernelStore
    from tisim.neural.registry import ARCHITECTURES, build_model
    from tisim.neural.training import Trainer, TrainingData

    root, _ = tiny_model
    split = TrainingData(KernelStore(root / "tiny.zarr"), test_fraction=0.1, seed=0)

    def trained(every):
        torch.manual_seed(0)
        model = build_model(21, ARCHITECTURES["tiny"])
        model.set_normalisation(split.train_lambda_hat, split.train_kernels)
        optimizer = torch.optim.Adam(model.parameters(), lr=1e-3, foreach=True)
        trainer = Trainer(model, split, optimizer, torch.optim.lr_scheduler.StepLR(optimizer, 2), batch_size=16,
                          monitor_every=every)
        shown = []
        trainer.fit(7, progress=lambda epoch, total, loss, test: shown.append(test))
        return model, [h["test_rel_l2_mean"] for h in trainer.history], shown

    every, figures, _ = trained(1)
    sparse, watched, shown = trained(3)
    assert all(f is not None for f in figures)
    assert [f is not None for f in watched] == [False, False, True, False, False, True, True]
    assert [watched[i] for i in (2, 5, 6)] == [figures[i] for i in (2, 5, 6)]
    assert np.isnan(shown[:2]).all() and shown[2:5] == [figures[2]] * 3 and shown[5:] == figures[5:]
    for (name, a), (_, b) in zip(every.state_dict().items(), sparse.state_dict().items(), strict=True):
        assert torch.equal(a, b), name


def test_adam_over_all_tensors_at_once_gives_the_per_tensor_weights():
    """train() builds Adam with foreach=True (its updates in a few calls): the weights of torch's
    per-tensor loop, bit for bit, with and without weight decay."""
    from tisim.neural.registry import ARCHITECTURES, build_model

    torch.manual_seed(5)
    start = build_model(21, ARCHITECTURES["tiny"])
    lam = torch.randn(32, 21)
    for decay in (0.0, 1e-4):
        results = []
        for foreach in (False, True):
            model = build_model(21, ARCHITECTURES["tiny"])
            model.load_state_dict(start.state_dict())
            optimizer = torch.optim.Adam(model.parameters(), lr=1e-2, weight_decay=decay, foreach=foreach)
            for _ in range(5):
                optimizer.zero_grad()
                (model.forward_normalised(lam) ** 2).mean().backward()
                optimizer.step()
            results.append(model.state_dict())
        for name in results[0]:
            assert torch.equal(results[0][name], results[1][name]), (decay, name)
