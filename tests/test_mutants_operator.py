"""Tests that kill survivors of `make mutate` (bench/mutation/REPORT.md) in the operator loader.

Each checks what the code's documentation promises, never a value copied from the code."""

import numpy as np
import torch

from tisim.neural.operator import ARCHITECTURES, DeepONet, NeuralKernels


def test_neural_kernels_run_on_one_torch_thread_on_the_cpu_and_restore_the_count():
    """NeuralKernels' forward passes run on one torch thread on the CPU (beside the Taichi loop's
    threads, more made the neural loop many times slower); the caller's thread count is restored."""
    model = DeepONet(11, ARCHITECTURES["tiny"]).eval()
    seen = []
    forward = model.forward_packed

    def spy(batch, **options):
        seen.append(torch.get_num_threads())
        return forward(batch, **options)

    model.forward_packed = spy
    before = torch.get_num_threads()
    torch.set_num_threads(2)
    try:
        kernels = NeuralKernels(model, torch.device("cpu"))(np.random.default_rng(0).uniform(0, 30, (3, 11)))
        assert torch.get_num_threads() == 2
    finally:
        torch.set_num_threads(before)
    assert seen and set(seen) == {1}
    assert kernels.shape == (3, 11, 11) and np.isfinite(kernels).all()


def test_a_model_json_digest_is_of_its_canonical_json():
    """The digest covers every field but json_sha256 itself, as canonical JSON: the same fields in
    another order (nested ones included) give the same digest; any changed value another."""
    from tisim.neural.operator import json_digest

    info = {"format": "x/1", "nx": 21, "architecture": {"width": 8, "depth": 2}, "normalisation": [1.0, 2.5]}
    reordered = {"normalisation": [1.0, 2.5], "architecture": {"depth": 2, "width": 8}, "nx": 21, "format": "x/1"}
    assert json_digest(reordered) == json_digest(info)
    assert json_digest({**info, "json_sha256": "anything"}) == json_digest(info)
    assert json_digest({**info, "nx": 22}) != json_digest(info)
    assert json_digest({**info, "architecture": {"width": 8, "depth": 3}}) != json_digest(info)
