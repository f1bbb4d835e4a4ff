"""Recordings of transport runs read back: the shared panels (u, beta_hat against beta, u over (t, x),
the series) under the class's names, and the kernel of one variable as curves over x: k_hat(x) as
the loop used it, the solver's kernel of the same beta_hat, their difference, k_hat over (t, x)."""

import shutil
import subprocess
from pathlib import Path

import numpy as np
import pyarrow as pa
import pytest
import rerun as rr
from click.testing import CliRunner

import tisim
from tisim.cli import main
from tisim.loop.plants import plant_class
from tisim.viz.recording import record_simulation

RERUN = shutil.which("rerun") or str(Path(__file__).resolve().parents[1] / ".venv/bin/rerun")
SCALE = 1.1  # the test's "neural" kernel: the solver's kernel times SCALE, so k_hat - k_fd = 0.1 k_fd
TRANSPORT = plant_class("transport")
GRID = {"t_end": 0.05}  # 100 steps of dt = 5e-4
OUTPUT = {"log_every": 10, "field_plants": 2}


def _scaled_solver(beta_hat):
    return SCALE * TRANSPORT.solve(beta_hat, "trapezoid")


pytestmark = pytest.mark.usefixtures("rerun_strict")


@pytest.fixture(scope="module")
def runs(tmp_path_factory):
    """Two short transport runs and their recordings: fd (its own reference) and a 'neural' source
    (two plants, a reference kernel)."""
    out = tmp_path_factory.mktemp("transport-rec")
    runs = {
        "fd": tisim.simulate("transport", grid=GRID, output=OUTPUT),
        "neural": tisim.simulate("transport", plants=2, grid=GRID, output=OUTPUT, kernel_function=_scaled_solver,
                                 kernel={"source": "neural", "reference": True,
                                         "update_every": 10}),
    }
    for name, run in runs.items():
        assert run.config["plant"]["pde"] == "transport"
        record_simulation(run, out / f"{name}.rrd", plants=[0, 1] if name == "neural" else [0])
    return {name: (run, out / f"{name}.rrd") for name, run in runs.items()}


def _used(run, p):
    """The kernels the loop's source used at plant ``p``'s logged estimates (the neural function maps a
    batch a plant to a row: one estimate per call)."""
    return np.stack([run.loop.source_kernels(row[None], np.array([p]))[0] for row in run.logs.lambda_hat[:, p]])


def _temporal(path, entity, component):
    """(times in s, cells) of a time-varying entity's component, in time order."""
    chunks = rr.chunk.RrdReader(str(path)).stream().filter(content=entity, is_static=False,
                                                           components=component).to_chunks()
    table = pa.Table.from_batches([c.to_record_batch().select(["sim_time", component]) for c in chunks])
    table = table.sort_by("sim_time")
    return table.column("sim_time").cast(pa.int64()).to_numpy() * 1e-9, table.column(component).combine_chunks()


def _curves(path, entity):
    """A bar chart's values at every log time: (times, (L, N))."""
    times, cells = _temporal(path, entity, "BarChart:values")
    return times, np.array([cell[0]["buffer"] for cell in cells.to_pylist()])


def _series(path, entity):
    times, cells = _temporal(path, entity, "Scalars:scalars")
    return times, np.concatenate([np.asarray(v) for v in cells.to_pylist()])


def _static(path, entity, component):
    for chunk in rr.chunk.RrdReader(str(path)).stream().filter(content=entity, is_static=True).to_chunks():
        batch = chunk.to_record_batch()
        if component in batch.schema.names:
            return batch.column(component)[0]
    raise AssertionError(f"{entity} has no static {component}")


def _image(path, entity, height, width):
    """A static DepthImage's pixels (height, width) and its colour range."""
    cells = _static(path, entity, "DepthImage:buffer").values
    while pa.types.is_list(cells.type) or pa.types.is_large_list(cells.type):
        cells = cells.flatten()
    pixels = np.frombuffer(np.asarray(cells.to_numpy(zero_copy_only=False), dtype=np.uint8).tobytes(), np.float32)
    return pixels.reshape(height, width), _static(path, entity, "DepthImage:depth_range").as_py()[0]


def _entities(path):
    return {str(c.entity_path) for c in rr.chunk.RrdReader(str(path)).stream().to_chunks()}


def _blueprint(path, component):
    reader = rr.chunk.RrdReader(str(path))
    values = []
    for chunk in reader.stream(store=reader.blueprints()[0]).to_chunks():
        batch = chunk.to_record_batch()
        if component in batch.schema.names:
            values += [v[0] for v in batch.column(component).to_pylist() if v]
    return values


def test_kernel_curves_are_the_loops_kernels_beside_the_solvers(runs):
    run, path = runs["neural"]
    logs = run.logs
    for p in (0, 1):
        beta_hat = logs.lambda_hat[:, p]
        used = _used(run, p)
        solver = TRANSPORT.solve(beta_hat, run.config["kernel"]["scheme"])
        assert used.shape == solver.shape == (len(logs.time), run.x.size)
        times, k_hat = _curves(path, f"/plant_{p}/kernel/estimate")
        np.testing.assert_allclose(times, logs.time)
        np.testing.assert_array_equal(k_hat, used)
        np.testing.assert_allclose(k_hat, SCALE * solver, rtol=1e-12)
        _, k_fd = _curves(path, f"/plant_{p}/kernel/fd")
        np.testing.assert_array_equal(k_fd, solver)
        _, error = _curves(path, f"/plant_{p}/kernel_error")
        np.testing.assert_allclose(error, used - solver, rtol=1e-12, atol=1e-12)
        np.testing.assert_allclose(_static(path, f"/plant_{p}/kernel/estimate", "BarChart:abscissa").as_py()[0]["buffer"],
                                   run.x)
    # the fd source is its own reference: its kernel is the solver's, with no reference or error curves
    run, path = runs["fd"]
    _, k_hat = _curves(path, "/plant_0/kernel/estimate")
    np.testing.assert_allclose(k_hat, TRANSPORT.solve(run.logs.lambda_hat[:, 0], "trapezoid"), rtol=1e-12, atol=1e-12)


def test_fields_and_series_are_the_logs_under_the_coefficients_name(runs):
    run, path = runs["neural"]
    logs = run.logs
    for p in (0, 1):
        base = f"/plant_{p}"
        _, u = _curves(path, f"{base}/u")
        np.testing.assert_array_equal(u, logs.u[:, p])
        _, beta_hat = _curves(path, f"{base}/beta/estimate")
        np.testing.assert_array_equal(beta_hat, logs.lambda_hat[:, p])
        np.testing.assert_array_equal(_static(path, f"{base}/beta/true", "BarChart:values").as_py()[0]["buffer"],
                                      run.lam[p])
        for entity, scalar in (("U", "U"), ("u_l2", "u_l2"), ("beta_err_l2", "lambda_err_l2"),
                               ("lyapunov", "lyapunov")):
            times, values = _series(path, f"{base}/series/{entity}")
            np.testing.assert_allclose(times, logs.time)
            np.testing.assert_array_equal(values, logs.series(scalar)[:, p])
        _, errors = _series(path, f"{base}/series/kernel_rel_l2")
        np.testing.assert_array_equal(errors, logs.kernel_error[:, p])
        np.testing.assert_allclose(errors, SCALE - 1, rtol=1e-9)  # k_hat = 1.1 k_fd everywhere
    _, u_l2 = _series(path, "/plant_1/series/u_l2")
    assert u_l2[-1] == pytest.approx(run.summary["final_u_l2"][1], rel=1e-12)


def test_spacetime_images_hold_u_and_k_hat_over_t_and_x(runs):
    run, path = runs["neural"]
    logs, n, count = run.logs, run.x.size, len(run.logs.time)
    u = logs.u[:, 0]
    pixels, (lo, hi) = _image(path, "/plant_0/u_spacetime/image", n, count)
    np.testing.assert_array_equal(pixels, u.T[::-1].astype(np.float32))  # rows x (top = 1), columns t
    assert lo == pytest.approx(-hi) and 0 < hi <= np.abs(u).max()
    kernels = _used(run, 0)
    pixels, (lo, hi) = _image(path, "/plant_0/kernel_spacetime/image", n, count)
    np.testing.assert_array_equal(pixels, kernels.T[::-1].astype(np.float32))
    assert lo == pytest.approx(-hi) and 0 < hi <= np.abs(kernels).max()


def test_panels_are_the_classes_and_hold_data(runs):
    for name, error in (("fd", False), ("neural", True)):
        run, path = runs[name]
        entities, origins = _entities(path), set(_blueprint(path, "ViewBlueprint:space_origin"))
        for origin in origins:  # every panel has data
            assert any(e == origin or e.startswith(origin + "/") for e in entities), (name, origin)
        shared = {"/plant_0/u", "/plant_0/beta", "/plant_0/u_spacetime", "/plant_0/kernel",
                  "/plant_0/kernel_spacetime", "/plant_0/series/beta_err_l2", "/scenario"}
        assert shared <= origins, (name, shared - origins)
        assert ({"/plant_0/kernel_error", "/plant_0/series/kernel_rel_l2"} <= origins) == error, name
        assert ("/plant_0/kernel/fd" in entities) == error, name
        # no reaction-diffusion names: no lambda entities, no triangle row or images
        assert not any("lambda" in e or "kernel_row" in e or e.startswith("/plant_0/kernel/image")
                       for e in entities | origins), name
        names = " ".join(_blueprint(path, "ViewBlueprint:display_name"))
        assert "β_hat(x) estimate (blue) vs β(x) true (red)" in names and "λ" not in names, names
        assert "U(t) = ∫ k̂(1 − y) u(y, t) dy" in names and "½ log(1 + ∫ eˣ ŵ² dx) + ‖β − β_hat‖² / 2γ" in names


def test_rerun_verifies_the_recordings(runs):
    paths = [str(path) for _, path in runs.values()]
    result = subprocess.run([RERUN, "rrd", "verify", *paths], capture_output=True, text=True)
    assert result.returncode == 0, result.stderr
    assert f"{len(paths)} files verified without error" in result.stdout + result.stderr


def test_simulate_cli_records_a_transport_run(tmp_path):
    out, rrd = tmp_path / "run", tmp_path / "r.rrd"
    result = CliRunner().invoke(main, ["simulate", "transport", "--set", "grid.t_end=0.01", "--set",
                                       "output.log_every=5", "--out", str(out), "--record", str(rrd)])
    assert result.exit_code == 0, result.output
    trajectory = np.load(out / "trajectory.npz")
    times, values = _series(rrd, "/plant_0/series/u_l2")
    np.testing.assert_allclose(times, trajectory["time"])
    np.testing.assert_array_equal(values, trajectory["u_l2"][:, 0])
    _, k_hat = _curves(rrd, "/plant_0/kernel/estimate")
    assert k_hat.shape == (len(times), 101)
