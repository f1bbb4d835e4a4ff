"""The FNO and the model registry: shapes, gradients, every parameter used, the truncated DFT equals
rfft2, resolution transfer, and a bitwise save/load round trip through safetensors."""

from __future__ import annotations

import json

import pytest
import torch
from safetensors.torch import load_file

from tisim.neural.fno import FNO, FNOArchitecture, SpectralConv2d
from tisim.neural.operator import ARCHITECTURES, Architecture, DeepONet, OperatorError, save_operator
from tisim.neural.registry import architecture_from_dict, build_model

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


def test_resolution_transfer_runs_on_other_grids_and_matches_on_its_own():
    model = FNO(21, SMALL).eval()
    lam = torch.randn(2, 21)
    with torch.no_grad():
        assert torch.allclose(model.forward_grid(lam), model(lam), atol=1e-6)
        for n in (11, 41):
            out = model.forward_grid(torch.randn(2, n))
            assert out.shape == (2, n, n) and torch.isfinite(out).all()
    from tisim.experiments.operators import deeponet_on_grid

    deeponet = DeepONet(21, ARCHITECTURES["accurate"])
    deeponet.set_normalisation(torch.randn(30, 21) * 3 + 20, torch.randn(30, 231) * torch.linspace(0.1, 3, 231))
    with torch.no_grad():
        deeponet.eval()
        assert torch.allclose(deeponet_on_grid(deeponet, lam, 21), deeponet.forward_packed(lam), atol=1e-5)
        # on the grid of 11 points (every other point of 21) the trunk sees the same points
        rows, cols = torch.tril_indices(21, 21)
        on_11 = deeponet_on_grid(deeponet, lam[:, ::2], 11)
        coarse = torch.zeros(2, 21, 21)
        coarse[:, rows, cols] = deeponet_on_grid(deeponet, lam[:, ::2].repeat_interleave(2, 1)[:, :21], 21)
        assert on_11.shape == (2, 66) and torch.isfinite(on_11).all()


def test_save_and_rebuild_is_bitwise(tmp_path):
    model = FNO(13, SMALL)
    model.set_normalisation(torch.randn(40, 13) * 5 + 20, torch.randn(40, 13 * 14 // 2))
    save_operator(model, tmp_path, metadata={"config": "fno"})
    info = json.loads((tmp_path / "model.json").read_text())
    assert info["architecture"]["kind"] == "fno"
    rebuilt = build_model(info["nx"], info["architecture"])  # what load_operator does for any kind
    rebuilt.load_state_dict(load_file(str(tmp_path / "model.safetensors")))
    for (name, a), (_, b) in zip(model.state_dict().items(), rebuilt.state_dict().items(), strict=True):
        assert torch.equal(a, b), name
    lam = torch.randn(4, 13)
    with torch.no_grad():
        assert torch.equal(model.eval()(lam), rebuilt.eval()(lam))
    assert not list(tmp_path.glob("*.pt")) and not list(tmp_path.glob("*.pkl"))  # weights in safetensors only


def test_registry_reads_old_checkpoints_and_refuses_unknown_kinds():
    old = {"branch": "mlp", "branch_widths": [32], "trunk_widths": [32], "basis": 16, "activation": "tanh"}
    assert architecture_from_dict(old) == Architecture(branch_widths=(32,), trunk_widths=(32,), basis=16,
                                                       activation="tanh")
    with pytest.raises(OperatorError, match="unknown model kind"):
        architecture_from_dict({"kind": "transformer"})
    with pytest.raises(OperatorError, match="unknown fno architecture fields"):
        architecture_from_dict({"kind": "fno", "depth": 3})


def test_operators_table_runs_both_kinds_across_grids(tmp_path):
    import tisim
    from tisim.experiments.operators import run_operators

    tisim.init(arch="cpu")
    for name, model in (("d", DeepONet(11, ARCHITECTURES["tiny"])), ("f", FNO(11, SMALL))):
        save_operator(model, tmp_path / name, metadata={})
    report = run_operators({"d": tmp_path / "d", "f": tmp_path / "f"}, tmp_path / "out", grids=(7, 11, 21), plants=1,
                           t_end=0.004, log=lambda *_: None)
    assert len(report["rows"]) == 2 * 3 * 3
    assert all(r["mean"] >= 0 and r["us_per_kernel_b256"] > 0 for r in report["rows"])
    assert "| f | 11 | 21 | constant |" in (tmp_path / "out" / "report.md").read_text()


def test_pointwise_model_loads_into_a_scalar_built_deeponet_exactly():
    model = DeepONet(11, ARCHITECTURES["accurate"])
    model.set_normalisation(torch.randn(30, 11) * 3 + 5, torch.randn(30, 66) * torch.linspace(0.1, 3, 66))
    rebuilt = DeepONet(11, Architecture())  # a loader that ignores architecture.normalisation
    rebuilt.load_state_dict(model.state_dict())
    lam = torch.randn(4, 11)
    with torch.no_grad():
        assert torch.equal(model.eval()(lam), rebuilt.eval()(lam))
