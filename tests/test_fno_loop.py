"""An FNO in the loop: a small FNO trained here drives simulate (API, TOML file, CLI), the sweep
(API and CLI), the margin and the env's adaptive_neural controller through load_operator, and
each gives what the FNO rebuilt by hand from its safetensors gives."""

from __future__ import annotations

import json

import numpy as np
import pytest
import torch
from click.testing import CliRunner
from safetensors.torch import load_file

import tisim
from tisim.cli import main
from tisim.core.metrics import triangle_rel_l2
from tisim.data.generate import generate
from tisim.env import ReactionDiffusionVectorEnv
from tisim.experiments import margin
from tisim.experiments.sweep import run_sweep, sweep_families
from tisim.neural.fno import FNO, FNOArchitecture
from tisim.neural.operator import ROW_BLOCK
from tisim.neural.training import train

TINY = {
    "grid": {"nx": 21, "dt": 1e-4, "t_end": 0.03},
    "plant": {"lambda": {"family": "chebyshev", "amplitude": 25.0, "offset": 25.0}, "plants": 6,
              "g_range": [8.5, 9.5], "seed": 3},
    "kernel": {"scheme": "seed", "quadrature": "seed"},
    "dataset": {"sample_every": 10, "batch_plants": 6, "chunk_rows": 64},
}
SCENARIO = {"grid": {"nx": 21, "dt": 1e-4, "t_end": 0.01}, "plant": {"g_range": [8.5, 9.5], "seed": 4, "plants": 2}}


@pytest.fixture(scope="module")
def fno_model(tmp_path_factory):
    tisim.init(arch="cpu")
    root = tmp_path_factory.mktemp("fno-loop")
    generate(TINY, root / "tiny.zarr")
    train(root / "tiny.zarr", "fno-tiny", root / "model", epochs=2, seed=0)
    return root / "model"


def _by_hand(model_dir):
    """The FNO rebuilt from model.json's fields and the safetensors file, without load_operator."""
    info = json.loads((model_dir / "model.json").read_text())
    fields = {k: v for k, v in info["architecture"].items()}
    model = FNO(info["nx"], FNOArchitecture(**fields))
    model.load_state_dict(load_file(str(model_dir / "model.safetensors")))
    model.eval()

    def kernels(lambda_hat):  # in whole blocks of ROW_BLOCK rows, as the plug-in evaluates (same bits)
        lambda_hat = np.asarray(lambda_hat)
        short = -len(lambda_hat) % ROW_BLOCK
        padded = np.concatenate([lambda_hat, np.repeat(lambda_hat[-1:], short, axis=0)])
        with torch.no_grad():
            return model(torch.as_tensor(padded, dtype=torch.float32)).double().numpy()[:len(lambda_hat)]

    return kernels


def test_simulate_api_runs_the_fno_and_logs_its_error(fno_model):
    assert json.loads((fno_model / "model.json").read_text())["kind"] == "fno"
    kernel = {"source": "neural", "model": str(fno_model), "reference": True}
    run = tisim.simulate(SCENARIO, kernel=kernel, output={"log_every": 20})
    by_hand, scheme = _by_hand(fno_model), tisim.loop.scenario.resolve(SCENARIO)["kernel"]["scheme"]
    for entry in (0, len(run.logs.time) // 2, -1):  # the logged error is this FNO's against FD
        lambda_hat = run.logs.lambda_hat[entry]
        expected = triangle_rel_l2(by_hand(lambda_hat), tisim.solve_kernel(lambda_hat, scheme))
        np.testing.assert_allclose(run.logs.kernel_error[entry], expected, rtol=1e-5)
    # the same loop with the hand-built FNO as the plug-in: the same bits
    plain = tisim.simulate(SCENARIO, kernel={**kernel, "model": None}, output={"log_every": 20}, kernel_function=by_hand)
    np.testing.assert_array_equal(run.logs.final_u, plain.logs.final_u)
    np.testing.assert_array_equal(run.logs.scalars, plain.logs.scalars)
    assert run.summary["kernel_rel_l2_max"] > 0  # an FNO trained for seconds is not the FD kernel


def test_simulate_from_a_toml_file_and_the_cli(fno_model, tmp_path):
    scenario = tmp_path / "fno.toml"
    scenario.write_text(f'''[grid]
nx = 21
dt = 1e-4
t_end = 0.01

[plant]
plants = 2
g_range = [8.5, 9.5]
seed = 4

[kernel]
source = "neural"
model = "{fno_model}"
''')
    result = CliRunner().invoke(main, ["simulate", str(scenario), "--out", str(tmp_path / "out"), "--arch", "cpu"])
    assert result.exit_code == 0, result.output
    saved = json.loads((tmp_path / "out" / "summary.json").read_text())
    api = tisim.simulate(str(scenario))
    assert saved["final_u_l2"] == pytest.approx(api.summary["final_u_l2"], rel=1e-12)
    fd = tisim.simulate(SCENARIO)  # the FNO's loop is its own, not the FD loop
    assert not np.allclose(api.summary["final_u_l2"], fd.summary["final_u_l2"], rtol=1e-9)


def test_sweep_with_the_fno_api_and_cli(fno_model, tmp_path):
    report = run_sweep(fno_model, tmp_path / "sweep", plants=4, t_end=0.005, neural_update_every=5, log=lambda m: None)
    assert report["nx"] == 21
    neural = report["results"]["chebyshev/neural"]
    kernel = {"source": "neural", "scheme": "seed", "quadrature": "seed", "reference": True,
              "model": str(fno_model), "update_every": 5}
    run = tisim.simulate("seed", grid={"t_end": 0.005, "nx": 21}, kernel=kernel,
                         output={"log_every": 1000, "field_plants": 2}, **sweep_families(4)["chebyshev"])
    assert neural["kernel_rel_l2_max"] == pytest.approx(float(np.nanmax(run.logs.kernel_error)), rel=1e-6)
    result = CliRunner().invoke(main, ["experiment", "sweep", "--model", str(fno_model), "--plants", "2",
                                       "--t-end", "0.002", "--out", str(tmp_path / "cli"), "--arch", "cpu"])
    assert result.exit_code == 0, result.output
    assert "chebyshev/neural" in (tmp_path / "cli" / "report.md").read_text()


def test_margin_with_the_fno(fno_model, tmp_path):
    report = margin.run_margin(fno_model, tmp_path / "m", plants=2, rounds=0, nx=21, dt=1e-4, shapes=("model",),
                               log=lambda m: None)
    # the model's error along the FD path, recomputed with the hand-built FNO
    config = tisim.loop.scenario.resolve(margin.margin_scenario("chebyshev", 1, nx=21, dt=1e-4))
    run = tisim.simulate(config)
    path = run.logs.lambda_hat[:, 0]
    path = path[np.isfinite(path).all(axis=1)]
    k_fd = tisim.solve_kernel(path, "seed")
    relative = np.abs(np.tril(_by_hand(fno_model)(path) - k_fd)).max(axis=(1, 2)) / np.abs(k_fd).max(axis=(1, 2))
    assert report["families"]["chebyshev"]["model_sup_eps"]["max"] == pytest.approx(relative.max(), rel=1e-5)


def test_env_adaptive_neural_with_the_fno(fno_model):
    scenario = {"grid": {"nx": 21, "dt": 1e-4, "t_end": 0.005}, "plant": {"g_range": [8.5, 9.5], "seed": 3}}
    env = ReactionDiffusionVectorEnv(2, scenario=scenario, frame_skip=10, controller="adaptive_neural",
                                     model=str(fno_model))
    by_hand = ReactionDiffusionVectorEnv(2, scenario=scenario, frame_skip=10, controller="adaptive_neural",
                                         kernel_function=_by_hand(fno_model))
    for e in (env, by_hand):
        e.reset(seed=7)
    for _ in range(4):
        a = env.step(np.zeros((2, 1)))[0]
        b = by_hand.step(np.zeros((2, 1)))[0]
        np.testing.assert_array_equal(a, b)
    np.testing.assert_array_equal(env.lambda_hat, by_hand.lambda_hat)


def test_the_range_flag_has_a_tolerance_of_the_models_input_std(fno_model):
    """The loop flags a plant whose estimate leaves the training range by more than RANGE_TOLERANCE
    of the model's input std, not by the 1e-4 an unseen plant's first steps give."""
    from tisim.loop.closed_loop import ClosedLoop
    from tisim.neural.operator import RANGE_TOLERANCE, load_operator

    loaded = load_operator(fno_model, nx=21)
    std = float(loaded.model.input_std)
    lam = tisim.families.chebyshev(21, np.array([9.0]))
    grid = tisim.Grid(21, dt=1e-4)
    path = ClosedLoop(grid, lam, log_every=1, field_plants=1).run(200).lambda_hat[:, 0]

    def flagged(below_max: float) -> bool:  # the recorded range ends below_max under the path's maximum
        loaded.info = {**loaded.info, "lambda_hat_range": {"min": path.min(axis=0).tolist(),
                                                           "max": np.maximum(path.max(axis=0) - below_max,
                                                                              path.min(axis=0)).tolist()}}
        return bool(ClosedLoop(grid, lam, source="neural", kernel_function=tisim.solve_kernel, log_every=10,
                               lambda_hat_range=loaded.flagged_range()).run(200).out_of_range[0])

    assert not flagged(1e-4)
    assert not flagged(0.9 * RANGE_TOLERANCE * std)
    assert flagged(1.1 * RANGE_TOLERANCE * std)
