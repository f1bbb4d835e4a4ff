"""Transport operators: DeepONet and FNO on beta_hat -> k_hat (kernels of one variable) through the same
trainer, registry, model directory and loader as the reaction-diffusion ones, and the loop's plug-in."""

import json
from dataclasses import replace

import numpy as np
import pytest
import torch

import tisim
from tisim.data.generate import generate
from tisim.data.store import KernelStore
from tisim.loop.plants import plant_class
from tisim.neural.base import OperatorError, pinned_threads
from tisim.neural.deeponet import DeepONet
from tisim.neural.fno import FNO, SpectralConv
from tisim.neural.operator import ROW_BLOCK, NeuralKernels, json_digest, load_operator
from tisim.neural.registry import ARCHITECTURES, MODEL_KINDS, architecture_from_dict, build_model
from tisim.neural.training import PLANS, TrainingError, train

TINY = {
    "grid": {"nx": 21, "dt": 0.01, "t_end": 0.6},
    "plant": {"pde": "transport", "lambda": {"family": "chebyshev", "amplitude": 5.0, "offset": 0.0}, "plants": 6,
              "g_range": [2.7, 3.2], "seed": 3},
    "adaptation": {"gain": 0.5},
    "dataset": {"sample_every": 6},
}
CPU = torch.device("cpu")


@pytest.fixture(scope="module")
def store(tmp_path_factory):
    return generate(TINY, tmp_path_factory.mktemp("transport") / "t.zarr").path


@pytest.fixture(scope="module")
def models(store, tmp_path_factory):
    """A DeepONet and an FNO trained (a few epochs) on the transport store, by the reaction-diffusion plans."""
    root = tmp_path_factory.mktemp("models")
    for config in ("tiny", "fno-tiny"):
        train(store, config, root / config, device=CPU, epochs=2)
    return root


@pytest.mark.parametrize("name", ["tiny", "accurate", "fno-tiny", "transport", "transport-paper", "transport-fno"])
def test_each_family_has_a_one_variable_output(name):
    torch.manual_seed(0)
    model = build_model(17, ARCHITECTURES[name], pde="transport")
    kind = MODEL_KINDS[model.architecture.kind]
    assert model.architecture.pde == "transport" and model.layout == "line"
    assert sum(p.numel() for p in model.parameters()) == kind.parameter_count(17, model.architecture)
    assert sum(v.numel() for v in model.state_dict().values()) == kind.state_size(17, model.architecture)
    beta = torch.randn(3, 17)
    out = model(beta)
    assert out.shape == (3, 17) and torch.equal(out, model.forward_packed(beta))
    assert torch.equal(model.forward_grid(beta), out)  # on its own grid, the forward pass itself
    assert model.forward_grid(torch.randn(2, 33)).shape == (2, 33)  # resolution transfer
    out.sum().backward()
    unused = [n for n, p in model.named_parameters() if p.grad is None or not torch.any(p.grad != 0)]
    assert not unused, unused
    if isinstance(model, DeepONet):
        assert model.trunk[0].in_features == 1 and model.trunk_basis().shape[1] == 17  # x alone, at the N points
    else:
        assert model.dims == 1 and model.spectral[0].weight.ndim == 4  # (in, out, k, re/im)
        rd = build_model(17, ARCHITECTURES[name], pde="reaction_diffusion")
        assert rd.dims == 2 and rd(beta).shape == (3, 17, 17)


def test_a_transport_deeponet_on_a_finer_grid_is_its_own_output_at_the_shared_points():
    """Resolution transfer of a line: on a grid of 2 (N - 1) + 1 points, the branch reads beta_hat back at
    its sensors and the trunk runs at the old points among the new; the per-point normalisation is
    resampled linearly, exact at the old points."""
    torch.manual_seed(1)
    model = build_model(17, ARCHITECTURES["transport"], pde="transport")
    generator = torch.Generator().manual_seed(2)
    model.set_normalisation(torch.randn(40, 17, generator=generator) + 2,
                            torch.randn(40, 17, generator=generator) * torch.linspace(0.5, 4, 17) - 3)
    model.eval()
    beta = torch.randn(3, 17) + 1
    fine = torch.nn.functional.interpolate(beta[:, None], size=33, mode="linear", align_corners=True)[:, 0]
    with torch.no_grad():
        assert torch.allclose(model.forward_grid(fine)[:, ::2], model(beta), rtol=1e-5, atol=1e-5)


def test_the_one_dimensional_truncated_dft_equals_rfft():
    torch.manual_seed(0)
    layer = SpectralConv(3, 4, dims=1)
    v = torch.randn(2, 3, 20)
    coefficients = torch.fft.rfft(v, norm="ortho")
    full = torch.zeros(2, 3, 11, dtype=coefficients.dtype)
    full[:, :, :4] = torch.einsum("bik,iok->bok", coefficients[:, :, :4], torch.view_as_complex(layer.weight))
    assert torch.allclose(layer(v), torch.fft.irfft(full, n=20, norm="ortho"), atol=1e-6)


@pytest.mark.parametrize("config", ["tiny", "fno-tiny"])
def test_a_transport_store_trains_a_transport_model(models, store, config):
    directory = models / config
    info = json.loads((directory / "model.json").read_text())
    assert info["pde"] == "transport" and info["architecture"]["pde"] == "transport"
    loaded = load_operator(directory, nx=21, pde="transport", device=CPU)
    test_rows = np.flatnonzero(np.isin(KernelStore(store).plant_ids(), info["test_plants"]))
    assert info["metrics"]["test"]["count"] == len(test_rows) > 0
    with torch.no_grad():  # the MSE in physical units over every point and test sample
        k_hat = loaded.model(torch.as_tensor(KernelStore(store).lambda_hat(test_rows), dtype=torch.float32)).double()
    mse = float(((k_hat.numpy() - KernelStore(store).kernels(test_rows).astype(np.float32)) ** 2).mean())
    assert info["metrics"]["test"]["mse"] == pytest.approx(mse, rel=1e-4)
    assert loaded.pde == "transport" and loaded.model.layout == "line"
    with pytest.raises(OperatorError) as refused:
        load_operator(directory, pde="reaction_diffusion")
    message = str(refused.value)
    assert "\n" not in message and message == (
        f"{directory} is a model of the transport plant class, but the loop's plant is reaction_diffusion (plant.pde);"
        " train one for this class (tisim train on a reaction_diffusion store)")
    beta = KernelStore(store).lambda_hat()[:5]
    with torch.no_grad(), pinned_threads(1):  # the plug-in's one thread: a product's bits depend on the count
        padded = np.concatenate([beta, np.repeat(beta[-1:], ROW_BLOCK - 5, axis=0)])
        expected = loaded.model(torch.as_tensor(padded, dtype=torch.float32)).double().numpy()[:5]
    function = loaded.kernel_function()
    assert function.shape == (21,)
    np.testing.assert_array_equal(function(beta), expected)
    out = np.full((5, 21), 7.0)
    assert function.into(beta, out) is out
    np.testing.assert_array_equal(out, expected)
    out32 = np.zeros((5, 21), dtype=np.float32)
    np.testing.assert_allclose(function.into(beta, out32), expected, rtol=1e-6, atol=1e-6)
    with pytest.raises(ValueError, match=r"out must be .* of shape \(5, 21\)"):
        function.into(beta, np.zeros((5, 21, 21)))


@pytest.mark.parametrize("name", ["transport", "transport-fno"])
def test_a_transport_plants_neural_kernel_does_not_depend_on_the_batch_it_shares(name):
    """As for reaction-diffusion (operator.ROW_BLOCK): each row of any batch equals that row in a batch of 64."""
    torch.manual_seed(3)
    function = NeuralKernels(build_model(21, ARCHITECTURES[name]).eval(), CPU)
    beta = np.random.default_rng(0).uniform(-5, 5, (64, 21))
    whole = function(beta)
    assert whole.shape == (64, 21)
    for size in (1, 2, 3, 5, 7, 9, 13):
        for start in (0, 64 - size):
            np.testing.assert_array_equal(function(beta[start:start + size]), whole[start:start + size],
                                          err_msg=f"batch of {size} from row {start}")


def test_the_transport_plans_refuse_a_reaction_diffusion_store(tmp_path):
    from test_transport_data import rd_store

    rd = rd_store(tmp_path / "rd.zarr")
    assert {name for name, plan in PLANS.items() if plan.pde == "transport"} == \
        {"transport", "transport-paper", "transport-fno"}
    with pytest.raises(TrainingError, match=r"rd.zarr is a dataset store of the reaction_diffusion plant class, but "
                                            r"configuration 'transport' is for transport stores"):
        train(rd, "transport", tmp_path / "m", device=CPU, epochs=1)
    assert not (tmp_path / "m" / "model.json").exists()


def _resign(directory, change):
    info = json.loads((directory / "model.json").read_text())
    change(info)
    info.pop("json_sha256")
    info["json_sha256"] = json_digest(info)
    (directory / "model.json").write_text(json.dumps(info))


def test_model_json_without_pde_is_reaction_diffusion_and_a_contradiction_is_damage(tmp_path):
    """A directory from before the transport class (no pde at all) loads as it did."""
    from tisim.neural.operator import save_operator

    torch.manual_seed(0)
    model = DeepONet(13, ARCHITECTURES["tiny"])
    save_operator(model, tmp_path / "old", metadata={})
    assert json.loads((tmp_path / "old" / "model.json").read_text())["pde"] == "reaction_diffusion"
    _resign(tmp_path / "old", lambda info: (info.pop("pde"), info["architecture"].pop("pde")))
    loaded = load_operator(tmp_path / "old", pde="reaction_diffusion", device=CPU)
    beta = torch.randn(2, 13)
    with torch.no_grad():
        assert torch.equal(loaded.model(beta), model.eval()(beta))
    with pytest.raises(OperatorError, match="a model of the reaction_diffusion plant class"):
        load_operator(tmp_path / "old", pde="transport")
    _resign(tmp_path / "old", lambda info: info.update(pde="transport"))  # the architecture says otherwise
    with pytest.raises(OperatorError, match=r"pde 'transport' is not the architecture's 'reaction_diffusion'; the "
                                            "file is damaged"):
        load_operator(tmp_path / "old")
    with pytest.raises(OperatorError, match=r"architecture.pde must be one of"):
        architecture_from_dict({**ARCHITECTURES["fno-tiny"].__dict__, "pde": "wave"}, 13)


def test_transport_weights_do_not_load_as_a_reaction_diffusion_architecture(tmp_path):
    """The layout is part of the architecture: a transport FNO's weights under pde = reaction_diffusion
    are refused by their size before anything is built."""
    from tisim.neural.operator import save_operator

    save_operator(FNO(13, ARCHITECTURES["transport-fno"]), tmp_path / "fno", metadata={})
    as_2d = replace(ARCHITECTURES["transport-fno"], pde="reaction_diffusion")

    def change(info):
        info.update(pde="reaction_diffusion", parameters=MODEL_KINDS["fno"].parameter_count(13, as_2d))
        info["architecture"]["pde"] = "reaction_diffusion"
    _resign(tmp_path / "fno", change)
    with pytest.raises(OperatorError, match="model.safetensors is .* bytes, but model.json's architecture holds"):
        load_operator(tmp_path / "fno")


def test_the_neural_kernel_runs_the_transport_loop(models):
    """The plug-in in the closed loop: the stored kernels are the model's (B, N) of the running estimate."""
    loaded = load_operator(models / "tiny", device=CPU)
    scenario = {k: v for k, v in TINY.items() if k != "dataset"}
    run = tisim.simulate(scenario, kernel={"source": "neural", "model": str(models / "tiny"), "reference": True},
                         plant={"plants": 2}, output={"log_every": 10})
    assert run.summary["plants"] == 2 and not any(run.summary["diverged"])
    function = loaded.kernel_function()
    entry = -1
    beta_hat = run.logs.lambda_hat[entry]
    expected = plant_class("transport").kernel_error(
        function(beta_hat), tisim.solve_transport_kernel(beta_hat, "trapezoid"))
    np.testing.assert_allclose(run.logs.kernel_error[entry], expected, rtol=1e-5)
