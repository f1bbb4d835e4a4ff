"""`tisim experiment transport --quick` through the command line: the report's figures checked against
what the run itself left (its logs, its store, its model files), not against tuned numbers."""

from __future__ import annotations

import json

import numpy as np
import pytest
from click.testing import CliRunner

import tisim
from tisim.cli import main
from tisim.core.metrics import rel_l2
from tisim.data.store import KernelStore
from tisim.neural.operator import load_operator


@pytest.fixture(scope="module")
def quick(tmp_path_factory):
    out = tmp_path_factory.mktemp("transport")
    result = CliRunner().invoke(main, ["experiment", "transport", "--quick", "--out", str(out), "--arch", "cpu"])
    assert result.exit_code == 0, result.output
    return out, json.loads((out / "report.json").read_text(), parse_constant=pytest.fail), result.output


def test_the_files_are_there_and_the_report_is_strict_json(quick):
    out, report, output = quick
    text = (out / "report.md").read_text()
    assert text in output and text.startswith("# tisim transport benchmark (quick)")
    for path in report["recordings"]:
        assert path.endswith(".rrd") and (out / path.split("/")[-1]).stat().st_size > 0
    assert (out / "neural" / "trajectory.npz").is_file() and (out / "margin" / "report.json").is_file()
    assert [f"{k}/7" in output for k in range(1, 8)] == [True] * 7
    assert "| deeponet (transport) |" in text and "| fno (transport-fno) |" in text


def test_the_open_loop_grows_and_the_fd_loop_regulates(quick):
    _, report, _ = quick
    open_loop, fd = report["open_loop"], report["fd"]
    assert open_loop["g"] == 3.0 and open_loop["growth_rate"] > 0 and open_loop["final_u_l2"] > open_loop["u_l2_t0"]
    assert fd["t_end"] == 30.0 and not fd["diverged"] and fd["regulated"]
    assert fd["final_u_l2"] < 1e-2 * fd["u_l2_t0"] and fd["u_l2_peak"] >= fd["u_l2_t0"]


def test_the_dataset_is_the_recipe_on_the_benchmark_loop(quick):
    _, report, _ = quick
    data = report["dataset"]
    store = KernelStore(data["path"])
    steps = round(data["t_end"] / 5e-4)
    assert data["pairs"] == store.rows == data["plants"] * (steps // data["sample_every"])
    assert data["sample_every"] == 20 and len(data["g_train"]) == data["plants"] == 3
    assert all(2.7 <= g <= 3.2 for g in data["g_train"])
    np.testing.assert_array_equal(store.lambda_hat()[0], np.ones(101))  # beta_hat(x, 0) = 1
    adaptation = store.attrs["recipe"]["adaptation"]  # the benchmark loop's, not the recipe's gain 0.5 and bound 10
    assert (adaptation["gain"], adaptation["lambda_bar"]) == (2.5, 2.5) == (report["fd"]["gain"], report["fd"]["lambda_bar"])


def test_the_operator_table_is_the_model_files(quick):
    """The test split's figures recomputed from the store and each model's own files."""
    _, report, _ = quick
    store = KernelStore(report["dataset"]["path"])
    for kind, op in report["operators"].items():
        rows = np.isin(store.plant_ids(), op["test_plants"])
        model = load_operator(op["model"], nx=101, pde="transport")
        assert model.kind == kind and op["epochs_done"] == 2
        k, k_hat = store.kernels()[rows], model.kernel_function()(store.lambda_hat()[rows])
        errors = rel_l2(k_hat, k)
        assert op["test"]["count"] == rows.sum()
        assert op["test"]["mean"] == pytest.approx(errors.mean(), rel=1e-4)
        assert op["test"]["max"] == pytest.approx(errors.max(), rel=1e-4)
        assert op["test"]["mse"] == pytest.approx(((k_hat - k) ** 2).mean(), rel=1e-3)


def test_the_neural_kernel_error_is_the_logged_estimates(quick):
    """The report's kernel error recomputed from the neural loop's logged beta_hat: the model against the
    trapezoid-rule solver, at every log time, on the unseen plant it names."""
    out, report, _ = quick
    neural = report["neural"]
    assert neural["g"] not in report["dataset"]["g_train"] and 2.7 <= neural["g"] <= 3.2
    logs = np.load(out / "neural" / "trajectory.npz")
    x = np.linspace(0.0, 1.0, 101)
    np.testing.assert_allclose(logs["lambda"][0], 5.0 * np.cos(neural["g"] * np.arccos(x)), atol=1e-12)
    path = logs["lambda_hat"][:, 0]
    model = load_operator(report["operators"]["deeponet"]["model"], nx=101, pde="transport").kernel_function()
    k_fd = np.stack([tisim.solve_transport_kernel(row) for row in path])
    errors = rel_l2(model(path), k_fd)
    assert neural["kernel_rel_l2_mean"] == pytest.approx(errors.mean(), rel=1e-9)
    assert neural["kernel_rel_l2_max"] == pytest.approx(errors.max(), rel=1e-9)
    assert logs["u_l2"][-1, 0] == pytest.approx(neural["final_u_l2"], rel=1e-12)
    assert neural["fd_same_plant"]["t_end"] == neural["t_end"]


def test_a_report_the_user_had_is_refused_before_any_work(tmp_path):
    (tmp_path / "report.md").write_text("my notes\n")
    result = CliRunner().invoke(main, ["experiment", "transport", "--quick", "--out", str(tmp_path), "--arch", "cpu"])
    assert result.exit_code == 1 and "already holds report.md" in result.output
    assert (tmp_path / "report.md").read_text() == "my notes\n" and not (tmp_path / "data").exists()
