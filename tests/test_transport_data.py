"""Transport datasets: the recipes, the store's kernels of one variable, resume to the same bytes, and the
refusal of a store of the other plant class."""

import json
import os
import subprocess
import sys
from pathlib import Path

import numpy as np
import pytest

import tisim
from tisim.data.generate import RECIPES, estimate_dataset, generate, resolve_recipe
from tisim.data.store import DatasetError, KernelStore
from tisim.data.torch_dataset import KernelTorchDataset
from tisim.loop.scenario import ScenarioError

#: a small transport recipe: 7 plants of the paper's family on N = 21, 10 pairs a plant, chunks of 16 rows
TINY = {
    "grid": {"nx": 21, "dt": 0.01, "t_end": 0.6},
    "plant": {"pde": "transport", "lambda": {"family": "chebyshev", "amplitude": 5.0, "offset": 0.0}, "plants": 7,
              "g_range": [2.7, 3.2], "seed": 3},
    "adaptation": {"gain": 0.5},
    "dataset": {"sample_every": 6, "batch_plants": 2, "chunk_rows": 16},
}
RD_TINY = {
    "grid": {"nx": 21, "dt": 1e-4, "t_end": 0.004},
    "plant": {"lambda": {"family": "chebyshev", "amplitude": 25.0, "offset": 25.0}, "plants": 2, "g_range": [8.5, 9.5]},
    "dataset": {"sample_every": 20},
}


def rd_store(path: Path, nx: int = 5) -> Path:
    """A reaction-diffusion store written directly (6 rows of 2 plants), without running a loop."""
    rows = np.arange(6.0)[:, None]
    store = KernelStore.create(path, nx=nx, attrs={}, chunk_rows=4)
    store.append_batch({"lambda_hat": rows + np.zeros((6, nx)), "kernel_tri": rows + np.ones((6, nx * (nx + 1) // 2)),
                        "lambda_true": np.zeros((6, nx)), "plant_id": np.arange(6) // 3, "time": np.arange(6.0)})
    return path


def _files(path: Path) -> dict:
    return {str(f.relative_to(path)): f.read_bytes() for f in sorted(path.rglob("*")) if f.is_file()}


def test_the_transport_recipe_is_the_adaptive_papers_dataset():
    config = resolve_recipe("transport")
    grid, plant, adaptation, dataset = (config[k] for k in ("grid", "plant", "adaptation", "dataset"))
    assert (grid["nx"], grid["dt"], grid["t_end"]) == (101, 5e-4, 10.0)
    assert plant["pde"] == "transport" and plant["plants"] == 10 and plant["g_range"] == [2.7, 3.2]
    assert plant["lambda"] == {"family": "chebyshev", "g": 3.0, "amplitude": 5.0, "offset": 0.0}  # 5 cos(g arccos x)
    assert plant["u0"] == 1.0 and adaptation["lambda_hat0"] == 1.0 and adaptation["gain"] == 0.5
    assert config["kernel"]["source"] == "fd"
    assert dataset["sample_every"] == 20 and dataset["samples_per_plant"] == 1000
    plan = estimate_dataset(config)
    assert plan["pairs"] == 10000 and plan["bytes_raw"] == 10000 * (8 * 3 * 101 + 16)  # kernels of N values


def test_the_broad_recipe_is_one_class_of_other_families_and_a_mixed_one_is_refused():
    config = resolve_recipe("transport-broad")
    assert config["plant"]["pde"] == "transport" and {p["plant"]["pde"] for p in config["parts"]} == {"transport"}
    families = {p["plant"]["lambda"]["family"] for p in config["parts"]}
    assert families == {"chebyshev", "constant", "random_smooth"}
    g_ranges = [p["plant"]["g_range"] for p in config["parts"] if p["plant"]["lambda"]["family"] == "chebyshev"]
    assert any(low < 2.7 and high > 3.2 for low, high in g_ranges)  # gammas beyond the paper's
    assert 15000 <= estimate_dataset(config)["pairs"] <= 25000
    bounds = [abs(p["plant"]["lambda"].get("bound", 0)) for p in config["parts"]]
    assert max(bounds) == 10.0
    assert resolve_recipe("seed-varied")["plant"]["pde"] == "reaction_diffusion"
    mixed = {"parts": [RECIPES["transport"], RECIPES["seed"]], "dataset": {"sample_every": 100}}
    with pytest.raises(ScenarioError, match=r"share one plant class .*\['reaction_diffusion', 'transport'\]"):
        resolve_recipe(mixed)


def test_a_transport_store_holds_the_fd_kernels_of_one_variable(tmp_path):
    report = generate(TINY, tmp_path / "t.zarr")
    assert report.rows == 70 and report.batches == 4 and report.skipped_diverged_rows == 0
    store = KernelStore(tmp_path / "t.zarr")
    assert (store.pde, store.kernel_layout, store.kernel_size) == ("transport", "line", 21)
    assert store.attrs["recipe"]["plant"]["pde"] == "transport" and store.attrs["pde"] == "transport"
    assert (tmp_path / "t.zarr" / "kernel").is_dir() and not (tmp_path / "t.zarr" / "kernel_tri").exists()
    lam, kernels = store.lambda_hat(), store.kernels()
    assert kernels.shape == (70, 21) and np.array_equal(kernels, store.kernels_packed())
    assert np.abs(lam - 1.0).max() > 1e-3  # the estimate moved from beta_hat = 1
    np.testing.assert_array_equal(kernels, tisim.solve_transport_kernel(lam, "trapezoid"))
    np.testing.assert_allclose(store.times()[:10], np.arange(10) * 0.06, rtol=1e-12)
    beta, k = KernelTorchDataset(store)[13]
    assert beta.shape == (21,) and k.shape == (21,)
    np.testing.assert_array_equal(KernelTorchDataset(store).load()[1].numpy(), kernels.astype(np.float32))
    store.verify()


_KILLED = """
import json, os, sys
commits, real = [0], os.replace
def replace(source, target):  # die at the first chunk file of the second batch: a .partial left behind
    if str(target).endswith("commit.json"):
        commits[0] += 1
    elif commits[0] == 2:
        os._exit(9)
    real(source, target)
os.replace = replace
from tisim.data.generate import generate
generate(json.loads(sys.argv[1]), sys.argv[2])
"""


def test_a_killed_transport_generation_resumes_to_the_same_bytes(tmp_path):
    out = tmp_path / "killed.zarr"
    child = subprocess.run([sys.executable, "-c", _KILLED, json.dumps(TINY), str(out)],
                           env={**os.environ, "TISIM_ARCH": "cpu"}, capture_output=True, text=True)
    assert child.returncode == 9, child.stderr[-2000:]
    assert json.loads((out / "commit.json").read_text())["batches"] == 1
    assert list(out.rglob("*.partial")), "the kill should leave a temporary chunk file"
    report = generate(TINY, out)
    assert report.new_batches == 3 and not list(out.rglob("*.partial"))
    generate(TINY, tmp_path / "whole.zarr")
    assert _files(out) == _files(tmp_path / "whole.zarr")
    other = {**TINY, "dataset": {**TINY["dataset"], "batch_plants": 3}}  # another plan, the same rows
    generate(other, tmp_path / "three.zarr")
    np.testing.assert_array_equal(KernelStore(tmp_path / "three.zarr").kernels(), KernelStore(out).kernels())


def test_a_store_of_one_class_is_refused_for_the_other(tmp_path):
    generate(TINY, tmp_path / "t.zarr")
    with pytest.raises(DatasetError, match=r"t.zarr is a dataset store of the transport plant class, but this recipe "
                                           r"is reaction_diffusion \(plant.pde\); choose another --out or remove it"):
        generate(RD_TINY, tmp_path / "t.zarr")
    with pytest.raises(DatasetError, match=r"t.zarr is a dataset store of the transport plant class, not "
                                           r"reaction_diffusion; generate one with a reaction_diffusion recipe"):
        KernelStore(tmp_path / "t.zarr", pde="reaction_diffusion")
    assert KernelStore(tmp_path / "t.zarr", pde="transport").rows == 70
    rd_store(tmp_path / "rd.zarr")
    with pytest.raises(DatasetError, match="this recipe is transport"):
        generate(TINY, tmp_path / "rd.zarr")
    rd = KernelStore(tmp_path / "rd.zarr", pde="reaction_diffusion")
    assert (rd.pde, rd.kernel_layout, rd.kernels().shape) == ("reaction_diffusion", "triangle", (6, 5, 5))


def test_a_store_without_the_class_attributes_is_reaction_diffusion_and_a_contradiction_is_damage(tmp_path):
    """Stores written before the transport class have no pde or kernel_layout: they read as they did."""
    rd_store(tmp_path / "old.zarr")
    meta_path = tmp_path / "old.zarr" / "zarr.json"
    meta = json.loads(meta_path.read_text())
    assert meta["attributes"]["pde"] == "reaction_diffusion" and meta["attributes"]["kernel_layout"] == "triangle"
    expected = KernelStore(tmp_path / "old.zarr").kernels()
    del meta["attributes"]["pde"], meta["attributes"]["kernel_layout"]
    meta_path.write_text(json.dumps(meta))
    store = KernelStore(tmp_path / "old.zarr", pde="reaction_diffusion")
    assert store.pde == "reaction_diffusion" and np.array_equal(store.kernels(), expected)
    meta["attributes"]["pde"] = "transport"  # a transport class over triangle arrays
    meta_path.write_text(json.dumps(meta))
    with pytest.raises(DatasetError, match=r"attributes pde 'transport' and kernel_layout 'triangle' do not fit"):
        KernelStore(tmp_path / "old.zarr")


def test_a_non_finite_transport_kernel_is_refused_and_nothing_written(tmp_path):
    store = KernelStore.create(tmp_path / "t.zarr", nx=5, attrs={}, chunk_rows=4, pde="transport")
    batch = {"lambda_hat": np.ones((6, 5)), "kernel": np.ones((6, 5)), "lambda_true": np.ones((6, 5)),
             "plant_id": np.repeat([6, 7], 3), "time": np.arange(6.0)}
    batch["kernel"][4, 2] = np.inf
    with pytest.raises(DatasetError, match=r"kernel of plant\(s\) 7 is not finite .* not written"):
        store.append_batch(batch)
    with pytest.raises(DatasetError, match=r"batch array kernel has shape \(6, 21\), expected \(6, \*\(5,\)\)"):
        store.append_batch({**batch, "kernel": np.ones((6, 21))})
    assert KernelStore(tmp_path / "t.zarr").rows == 0


def test_an_unfinished_transport_creation_is_discarded(tmp_path):
    """A creation killed before its commit record (zarr.json and the arrays, no commit.json) is ours to
    remove, the transport arrays included; a folder holding anything else is not."""
    generate(TINY, tmp_path / "t.zarr")
    (tmp_path / "t.zarr" / "commit.json").unlink()
    assert KernelStore.discard_unfinished(tmp_path / "t.zarr") and not any((tmp_path / "t.zarr").iterdir())
    (tmp_path / "other").mkdir()
    (tmp_path / "other" / "notes.txt").write_text("mine")
    assert not KernelStore.discard_unfinished(tmp_path / "other")


def test_the_transport_recipe_runs_its_loop_at_scale(tmp_path):
    """Two of the recipe's plants for 200 steps: the paper's grid and loop, u0 = 1 at t = 0."""
    report = generate("transport", tmp_path / "p.zarr", plants=2, overrides={"grid": {"t_end": 0.1}})
    store = KernelStore(report.path)
    assert store.rows == 2 * 10 and store.nx == 101 and store.kernels().shape == (20, 101)
    np.testing.assert_array_equal(store.lambda_hat()[0], np.ones(101))  # beta_hat(x, 0) = 1
    np.testing.assert_allclose(store.kernels()[0], tisim.solve_transport_kernel(np.ones(101)))
    assert sorted(set(store.plant_ids().tolist())) == [0, 1]
