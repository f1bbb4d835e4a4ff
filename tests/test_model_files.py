"""Model directories (tisim-operator/3): a digest over model.json, sizes checked before reading, every
FNO field checked, older directories refused with the conversion (which works), renamed names,
and training that ends with the same weights when another process loads the CPU."""

from __future__ import annotations

import json
import os
import subprocess
import sys
import time

import numpy as np
import pytest
import torch
from click.testing import CliRunner

import tisim
from tisim.cli import main
from tisim.data.generate import generate
from tisim.neural.convert import convert_model
from tisim.neural.deeponet import DeepONet
from tisim.neural.fno import FNO, FNOArchitecture
from tisim.neural.operator import OperatorError, json_digest, load_operator, save_operator
from tisim.neural.registry import ARCHITECTURES, RENAMED
from tisim.neural.training import TrainingError, train

SMALL = FNOArchitecture(width=6, modes=4, layers=2)


def _saved(tmp_path, model, name="m"):
    torch.manual_seed(0)
    model.set_normalisation(torch.randn(20, model.nx) * 3 + 20, torch.rand(20, model.nx * (model.nx + 1) // 2) + 1)
    return save_operator(model.eval(), tmp_path / name, metadata={"config": "test"})


def _rewrite(directory, change, sign=True):
    info = json.loads((directory / "model.json").read_text())
    change(info)
    if sign:
        info["json_sha256"] = json_digest(info)
    (directory / "model.json").write_text(json.dumps(info))


def test_an_edited_field_is_refused_as_damaged(tmp_path):
    directory = _saved(tmp_path, DeepONet(11, ARCHITECTURES["tiny"]))
    _rewrite(directory, lambda info: info["architecture"].update(activation="relu"), sign=False)
    with pytest.raises(OperatorError, match=r"model.json: its fields do not match its json_sha256"):
        load_operator(directory)
    fno = _saved(tmp_path, FNO(11, SMALL), "f")
    _rewrite(fno, lambda info: info.update(lambda_hat_range={"min": [0] * 11, "max": [1] * 11}), sign=False)
    with pytest.raises(OperatorError, match="do not match its json_sha256"):
        load_operator(fno)


@pytest.mark.parametrize(("key", "value", "named"), [
    ("width", 0, "architecture.width must be a positive integer, got 0"),
    ("modes", 2.5, "architecture.modes must be a positive integer, got 2.5"),
    ("layers", True, "architecture.layers must be a positive integer"),
    ("activation", "swish", "architecture.activation must be one of"),
    ("pad_fraction", 1.5, "architecture.pad_fraction must be a number in"),
    ("pad_fraction", "0.1", "architecture.pad_fraction must be a number in"),
    ("normalisation", "none", "architecture.normalisation must be one of"),
    ("width", 10**5, r"the architecture \(nx = 11, width 100000.*needs about .* to load, more than half"),
    ("modes", 5, "parameters is .* but the architecture has"),
    ("branch", "mlp", "unknown key architecture.branch for kind 'fno'"),
])
def test_each_bad_fno_field_is_refused(tmp_path, key, value, named):
    directory = _saved(tmp_path, FNO(11, SMALL))
    _rewrite(directory, lambda info: info["architecture"].update({key: value}))
    with pytest.raises(OperatorError, match=f"model.json: {named}"):
        load_operator(directory)


def test_a_weights_file_of_the_wrong_size_or_kind_is_refused_before_it_is_read(tmp_path):
    directory = _saved(tmp_path, FNO(11, SMALL))
    weights = directory / "model.safetensors"
    weights.unlink()
    weights.symlink_to("/dev/zero")
    with pytest.raises(OperatorError, match="model.safetensors is not a regular file"):
        load_operator(directory)
    weights.unlink()
    weights.write_bytes(b"\0" * 10**6)
    with pytest.raises(OperatorError, match=r"model.safetensors is 1,000,000 bytes, but model.json's architecture"):
        load_operator(directory)
    (directory / "model.json").unlink()
    (directory / "model.json").symlink_to("/dev/zero")
    with pytest.raises(OperatorError, match="model.json is not a regular file"):
        load_operator(directory)
    weights.unlink()
    _saved(tmp_path, FNO(11, SMALL), "g")
    (tmp_path / "g" / "model.safetensors").unlink()
    with pytest.raises(OperatorError, match="no model.safetensors; the model directory is incomplete"):
        load_operator(tmp_path / "g")


def test_weights_of_another_normalisation_are_refused(tmp_path):
    """A model.json (consistently signed) that claims scalar normalisation for per-point weights."""
    directory = _saved(tmp_path, DeepONet(11, ARCHITECTURES["accurate"]))
    _rewrite(directory, lambda info: info["architecture"].update(normalisation="scalar"))
    with pytest.raises(OperatorError, match="model.safetensors is .* bytes, but model.json's architecture holds"):
        load_operator(directory)


def _as_version_2(directory, branch=None):
    """model.json as tisim-deeponet/2 wrote it: no kind, no json digest (the weights file unchanged)."""
    def change(info):
        info["format"] = "tisim-deeponet/2"
        del info["kind"], info["json_sha256"]
        if branch:
            info["architecture"]["branch"] = branch
        if info["architecture"]["kind"] == "deeponet":
            del info["architecture"]["kind"], info["architecture"]["normalisation"]
    _rewrite(directory, change, sign=False)


@pytest.mark.parametrize("kind", ["deeponet-conv", "deeponet-pointwise", "fno"])
def test_old_directories_are_refused_with_the_conversion_which_works(tmp_path, kind):
    if kind == "fno":
        model = FNO(13, SMALL)
    elif kind == "deeponet-conv":
        model = DeepONet(13, ARCHITECTURES["paper"].__class__(branch="conv", branch_widths=(8,), trunk_widths=(8,),
                                                                basis=4, activation="relu"))
    else:
        model = DeepONet(13, ARCHITECTURES["accurate"])
    directory = _saved(tmp_path, model)
    _as_version_2(directory, branch="seed" if kind == "deeponet-conv" else None)
    with pytest.raises(OperatorError, match=r"format 'tisim-deeponet/2' .* convert it with `python -m "
                                            r"tisim.neural.convert .*` or retrain it"):
        load_operator(directory)
    result = subprocess.run([sys.executable, "-m", "tisim.neural.convert", str(directory)], capture_output=True,
                            text=True, env={**os.environ, "PYTHONPATH": os.getcwd()})
    assert result.returncode == 0, result.stderr
    loaded = load_operator(directory, device=torch.device("cpu"))
    assert loaded.model.architecture == model.architecture and (directory / "model.v2.json").exists()
    lam = torch.randn(3, 13) * 3 + 20
    with torch.no_grad():
        assert torch.equal(loaded.model(lam), model(lam))
    with pytest.raises(OperatorError, match="already tisim-operator/3"):
        convert_model(directory)


def test_the_oldest_format_is_refused_with_retrain(tmp_path):
    directory = _saved(tmp_path, DeepONet(11, ARCHITECTURES["tiny"]))
    _rewrite(directory, lambda info: info.update(format="tisim-deeponet/1"), sign=False)
    with pytest.raises(OperatorError, match="'tisim-deeponet/1' has no weights digest; retrain"):
        load_operator(directory)
    with pytest.raises(OperatorError, match="cannot be converted .* retrain"):
        convert_model(directory)


def test_renamed_plan_and_architecture_say_the_new_name(tmp_path):
    assert RENAMED == {"seed": "paper"}
    with pytest.raises(TrainingError, match="configuration 'seed' is now called 'paper'"):
        train(tmp_path / "nowhere", "seed", tmp_path / "m")
    with pytest.raises(TrainingError, match="architecture 'seed' is now called 'paper'"):
        train(tmp_path / "nowhere", "light", tmp_path / "m", plan_overrides={"architecture": "seed"})
    store = tmp_path / "s.zarr"
    store.mkdir()
    for command in (["train", "--data", str(store), "--config", "seed", "--out", str(tmp_path / "m")],
                    ["experiment", "seed", "--config", "seed"]):
        result = CliRunner().invoke(main, command)
        assert result.exit_code == 2 and "'seed' is now called 'paper'" in result.output, result.output


TINY = {
    "grid": {"nx": 41, "dt": 1e-4, "t_end": 0.02},
    "plant": {"lambda": {"family": "chebyshev", "amplitude": 25.0, "offset": 25.0}, "plants": 4,
              "g_range": [8.5, 9.5], "seed": 5},
    "kernel": {"scheme": "seed", "quadrature": "seed"},
    "dataset": {"sample_every": 10, "batch_plants": 4, "chunk_rows": 64},
}


def test_training_gives_the_same_weights_with_the_cpu_busy(tmp_path):
    """The main job's plan (accurate: 600 random points a step, relative L2, cosine), a few epochs:
    once on a quiet process, once with a CPU-bound process beside it and two torch threads asked
    for by the caller (the plan pins its own count)."""
    tisim.init(arch="cpu")
    generate(TINY, tmp_path / "d.zarr")
    plan = {}  # batch 64 x 600 points: large enough that torch splits the loss's sums across threads
    train(tmp_path / "d.zarr", "accurate", tmp_path / "quiet", epochs=3, plan_overrides=plan)
    spinner = subprocess.Popen([sys.executable, "-c", "while True: pass"])
    before = torch.get_num_threads()
    try:
        torch.set_num_threads(2)
        time.sleep(0.2)
        train(tmp_path / "d.zarr", "accurate", tmp_path / "busy", epochs=3, plan_overrides=plan)
        assert torch.get_num_threads() == 2  # the caller's count is restored
    finally:
        torch.set_num_threads(before)
        spinner.kill()
        spinner.wait()
    digests = [json.loads((tmp_path / name / "model.json").read_text())["weights_sha256"] for name in ("quiet", "busy")]
    assert digests[0] == digests[1]
    info = json.loads((tmp_path / "quiet" / "model.json").read_text())
    assert info["plan"]["threads"] == 1 and info["metrics"]["cut_short"] is False
    # a different plan gives different weights: the digest is a real comparison
    train(tmp_path / "d.zarr", "accurate", tmp_path / "other", epochs=3, plan_overrides={**plan, "learning_rate": 1e-3})
    assert json.loads((tmp_path / "other" / "model.json").read_text())["weights_sha256"] != digests[0]
    assert np.isfinite(info["metrics"]["test"]["mean"])
