"""The FNO and the model registry: shapes, gradients, every parameter used, the truncated DFT equals
rfft2, resolution transfer for both kinds, a bitwise save/load round trip through load_operator,
and the operators table's figures recomputed."""

from __future__ import annotations

import dataclasses
import json

import numpy as np
import pytest
import torch

from tisim.neural.base import pinned_threads
from tisim.neural.fno import FNO, FNOArchitecture, SpectralConv2d
from tisim.neural.operator import ARCHITECTURES, DeepONet, OperatorError, load_operator, save_operator
from tisim.neural.registry import architecture_from_dict, named_architecture

SMALL = FNOArchitecture(width=6, modes=4, layers=2)


@pytest.mark.parametrize("nx", [9, 21])
@pytest.mark.parametrize("normalisation", ["scalar", "pointwise"])
def test_shapes_backward_and_every_parameter_used(nx, normalisation):
    model = FNO(nx, FNOArchitecture(width=6, modes=4, layers=2, normalisation=normalisation))
    out = model(torch.randn(3, nx))
    assert out.shape == (3, nx, nx) and torch.all(torch.triu(out, 1) == 0)
    out.sum().backward()
    unused = [n for n, p in model.named_parameters() if p.grad is None or not torch.any(p.grad != 0)]
    assert not unused, unused


def test_truncated_dft_equals_rfft2():
    torch.manual_seed(0)
    layer = SpectralConv2d(3, 4)
    v = torch.randn(2, 3, 20, 17)
    weight = torch.view_as_complex(layer.weight)
    coefficients = torch.fft.rfft2(v, norm="ortho")
    full = torch.zeros(2, 3, 20, 9, dtype=coefficients.dtype)
    full[:, :, :4, :4] = torch.einsum("bixy,ioxy->boxy", coefficients[:, :, :4, :4], weight[:, :, :4])
    full[:, :, -4:, :4] = torch.einsum("bixy,ioxy->boxy", coefficients[:, :, -4:, :4], weight[:, :, 4:])
    reference = torch.fft.irfft2(full, s=(20, 17), norm="ortho")
    assert torch.allclose(layer(v), reference, atol=1e-6)


def _trained_like(model, nx, seed=0):
    """Normalisation buffers from random 'training data' (a per-point output scale), so they matter."""
    generator = torch.Generator().manual_seed(seed)
    triangle = nx * (nx + 1) // 2
    model.set_normalisation(torch.randn(30, nx, generator=generator) * 3 + 20,
                            torch.randn(30, triangle, generator=generator) * torch.linspace(0.1, 3, triangle) + 2)
    return model.eval()


def test_resolution_transfer_is_the_own_grid_forward_pass_there():
    fno = _trained_like(FNO(21, SMALL), 21)
    deeponet = _trained_like(DeepONet(21, ARCHITECTURES["accurate"]), 21)
    lam = torch.randn(2, 21) * 3 + 20
    with torch.no_grad():
        for model in (fno, deeponet):
            assert torch.equal(model.forward_grid(lam), model(lam))
            for n in (11, 41):
                out = model.forward_grid(torch.randn(2, n))
                assert out.shape == (2, n, n) and torch.isfinite(out).all() and torch.all(torch.triu(out, 1) == 0)
        # a DeepONet on the grid of 11 points (every other point of 21): its branch reads lambda_hat
        # interpolated to its 21 sensors, its trunk the points it also has on 21, so the kernel on 11
        # is the 21-point kernel of the interpolated lambda_hat, at every other point
        coarse = lam[:, ::2]
        fine = torch.nn.functional.interpolate(coarse[:, None], size=21, mode="linear", align_corners=True)[:, 0]
        expected = deeponet(fine)[:, ::2, ::2]
        assert torch.allclose(deeponet.forward_grid(coarse), expected, rtol=1e-5, atol=1e-5)


@pytest.mark.parametrize("kind", ["deeponet", "fno"])
def test_transfer_resamples_the_output_normalisation_bilinearly(kind):
    """With every weight zero the network's normalised output is 0 (the DeepONet's merge, the
    FNO's projection), so a kernel on another grid is the output mean resampled: checked against
    scipy's bilinear interpolation of the mean field, reflected across the diagonal."""
    from scipy.interpolate import RegularGridInterpolator

    model = _trained_like(FNO(13, SMALL) if kind == "fno" else DeepONet(13, ARCHITECTURES["accurate"]), 13)
    with torch.no_grad():
        for parameter in model.parameters():
            parameter.zero_()
        out = model.forward_grid(torch.randn(1, 25))[0].numpy()
    rows, cols = np.tril_indices(13)
    square = np.zeros((13, 13))
    square[rows, cols] = square[cols, rows] = model.output_mean.numpy()
    x = np.linspace(0, 1, 13)
    y = np.linspace(0, 1, 25)
    reference = RegularGridInterpolator((x, x), square)(np.stack(np.meshgrid(y, y, indexing="ij"), -1))
    np.testing.assert_allclose(out, np.tril(reference), rtol=1e-5, atol=1e-5)


def test_save_and_load_operator_round_trip_is_bitwise(tmp_path):
    model = _trained_like(FNO(13, SMALL), 13)
    save_operator(model, tmp_path, metadata={"config": "fno"})
    info = json.loads((tmp_path / "model.json").read_text())
    assert info["format"] == "tisim-operator/3" and info["kind"] == "fno" and info["architecture"]["kind"] == "fno"
    loaded = load_operator(tmp_path, device=torch.device("cpu"))
    assert loaded.kind == "fno" and loaded.nx == 13 and loaded.model.architecture == SMALL
    for (name, a), (_, b) in zip(model.state_dict().items(), loaded.model.state_dict().items(), strict=True):
        assert torch.equal(a, b), name
    lam = torch.randn(4, 13) * 3 + 20
    with torch.no_grad(), pinned_threads(1):  # the plug-in's one thread: a product's bits depend on the count
        expected = model(lam)
        assert torch.equal(expected, loaded.model(lam))
    function = loaded.kernel_function()
    np.testing.assert_array_equal(function(lam.numpy()), expected.double().numpy())
    function.chunk = 3  # a batch in chunks (4 = 3 + 1) writes every plant's rows
    out = np.full((4, 13, 13), 7.0)
    function.into(lam.numpy(), out)
    lower = np.tril(np.ones((13, 13), dtype=bool))
    np.testing.assert_allclose(out[:, lower], expected.double().numpy()[:, lower], rtol=1e-6, atol=1e-6)
    assert (out[:, ~lower] == 7.0).all()
    assert not list(tmp_path.glob("*.pt")) and not list(tmp_path.glob("*.pkl"))  # weights in safetensors only


def test_registry_refuses_unknown_kinds_and_fields():
    fields = {**dataclasses.asdict(SMALL)}
    assert architecture_from_dict(fields, 13) == SMALL
    with pytest.raises(OperatorError, match="unknown model kind 'transformer'"):
        architecture_from_dict({**fields, "kind": "transformer"}, 13)
    with pytest.raises(OperatorError, match="unknown key architecture.depth for kind 'fno'"):
        architecture_from_dict({**fields, "depth": 3}, 13)
    with pytest.raises(OperatorError, match="architecture 'seed' is now called 'paper'"):
        named_architecture("seed")


def test_operators_table_runs_both_kinds_across_grids(tmp_path):
    import tisim
    from tisim.data.store import KernelStore
    from tisim.experiments.operators import run_operators

    tisim.init(arch="cpu")
    for name, model in (("d", DeepONet(11, ARCHITECTURES["tiny"])), ("f", FNO(11, SMALL))):
        save_operator(_trained_like(model, 11), tmp_path / name, metadata={})
    report = run_operators({"d": tmp_path / "d", "f": tmp_path / "f"}, tmp_path / "out", grids=(7, 11, 21), plants=1,
                           t_end=0.004, log=lambda *_: None)
    assert len(report["rows"]) == 2 * 3 * 3
    # two rows recomputed in numpy from the test store and the model's own kernels on that grid
    for name, nx in (("f", 21), ("d", 7)):
        row = next(r for r in report["rows"] if r["model"] == name and r["nx"] == nx and r["family"] == "constant")
        store = KernelStore(tmp_path / "out" / "data" / f"constant-{nx}.zarr")
        model = load_operator(tmp_path / name, device=torch.device("cpu")).model
        with torch.no_grad():
            k_hat = model.forward_grid(torch.as_tensor(store.lambda_hat(), dtype=torch.float32)).double().numpy()
        rows, cols = np.tril_indices(nx)
        k = store.kernels_packed()
        errors = np.linalg.norm(k_hat[:, rows, cols] - k, axis=1) / np.linalg.norm(k, axis=1)
        assert row["count"] == len(errors) > 10 and np.ptp(errors) > 1e-4 * errors.max()  # errors that differ
        assert row["mean"] == pytest.approx(errors.mean(), rel=2e-6) and row["max"] == pytest.approx(errors.max(), rel=2e-6)
        assert row["median"] == pytest.approx(np.median(errors), rel=2e-6)
        assert row["sup"] == pytest.approx(np.abs(k_hat[:, rows, cols] - k).max(), rel=1e-4)
    assert "| f | 11 | 21 | constant |" in (
        tmp_path / "out" / "report.md").read_text()


def test_second_order_truth_stores_second_order_kernels(tmp_path):
    import tisim
    from tisim.experiments.operators import _test_store  # the table's own test data
    from tisim.testing import reference

    tisim.init(arch="cpu")
    store = _test_store(tmp_path, "chebyshev", 9, 1, 0.004, truth="second_order")
    lambda_hat = store.lambda_hat()
    rows, cols = np.tril_indices(9)
    for row in (0, len(lambda_hat) - 1):  # an independent numpy solver of the second-order scheme
        expected = reference.kernel_numpy(lambda_hat[row][None], "second_order")[0][rows, cols]
        np.testing.assert_allclose(store.kernels_packed()[row], expected, rtol=1e-10, atol=1e-12)
