"""Rerun recordings read back: every quantity as the run logged it, a blueprint with only the
panels that have data, files the Rerun CLI verifies, and the ``tisim view`` command."""

import json
import math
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
from tisim.core.kernel import solve_kernel
from tisim.viz.heatmap import value_range
from tisim.viz.recording import record_simulation, triangle_mask
from tisim.viz.viewer import check_recording, viewer_command, web_url

RERUN = shutil.which("rerun") or str(Path(__file__).resolve().parents[1] / ".venv/bin/rerun")
SCALE = 1.1  # the test's "neural" kernel: the FD kernel times SCALE, so |k_hat - k_fd| = 0.1 |k_fd|


def _scaled_fd(lambda_hat):
    return SCALE * solve_kernel(lambda_hat, "seed")


pytestmark = pytest.mark.usefixtures("rerun_strict")


@pytest.fixture(scope="module")
def recordings(tmp_path_factory):
    """Three small runs and their recordings: open loop, fd (no reference), a 'neural' source with reference."""
    out = tmp_path_factory.mktemp("rec")
    grid = {"t_end": 0.02}
    runs = {
        "open": tisim.simulate("seed", kernel={"source": "open"}, grid=grid),
        "fd": tisim.simulate("seed", grid=grid),
        "neural": tisim.simulate("seed", plants=2, grid=grid, output={"field_plants": 2}, kernel_function=_scaled_fd,
                                 kernel={"source": "neural", "reference": True,
                                         "update_every": 10}),
    }
    facts = {name: record_simulation(run, out / f"{name}.rrd", plants=[0, 1] if name == "neural" else [0],
                                     heatmap_frames=8)
             for name, run in runs.items()}
    return {name: (run, out / f"{name}.rrd", facts[name]) for name, run in runs.items()}


def _chunks(path, entity, *, static=False):
    return rr.chunk.RrdReader(str(path)).stream().filter(content=entity, is_static=static).to_chunks()


def _temporal(path, entity, component):
    """(times in s, the column's cells) of a time-varying entity, in time order."""
    batches = [c.to_record_batch().select(["sim_time", component]) for c in _chunks(path, entity)]
    table = pa.Table.from_batches(batches).sort_by("sim_time")
    times = np.asarray(table.column("sim_time").cast(pa.int64()).to_numpy()) * 1e-9
    return times, table.column(component).combine_chunks()


def _static(path, entity, component):
    for chunk in _chunks(path, entity, static=True):
        batch = chunk.to_record_batch()
        if component in batch.schema.names:
            return batch.column(component)[0]
    raise AssertionError(f"{entity} has no static {component}")


def _bars(cells) -> np.ndarray:
    """BarChart:values cells (one 1D tensor each) as an (L, N) array."""
    return np.array([cell[0]["buffer"] for cell in cells.to_pylist()])


def _bytes(cells) -> np.ndarray:
    """Image buffer cells (lists of blobs) as one flat uint8 array."""
    while pa.types.is_list(cells.type) or pa.types.is_large_list(cells.type):
        cells = cells.flatten()
    return np.asarray(cells.to_numpy(zero_copy_only=False), dtype=np.uint8)


def _depth(cells, height, width) -> np.ndarray:
    """DepthImage:buffer cells (one float32 blob each) as (L, height, width)."""
    return np.frombuffer(_bytes(cells).tobytes(), dtype=np.float32).reshape(-1, height, width)


def _series(path, entity):
    times, cells = _temporal(path, entity, "Scalars:scalars")
    return times, np.concatenate([np.asarray(v) for v in cells.to_pylist()])


def _entities(path):
    return {str(c.entity_path) for c in rr.chunk.RrdReader(str(path)).stream().to_chunks()}


def _blueprint_origins(path):
    reader = rr.chunk.RrdReader(str(path))
    origins = []
    for chunk in reader.stream(store=reader.blueprints()[0]).to_chunks():
        batch = chunk.to_record_batch()
        if "ViewBlueprint:space_origin" in batch.schema.names:
            origins += [o[0] for o in batch.column("ViewBlueprint:space_origin").to_pylist()]
    return origins


def _oriented(kernels):
    """k[x, y] as the recording's images: columns x, rows y (top = 1), NaN off the triangle."""
    images = np.transpose(kernels, (0, 2, 1))[:, ::-1, :].astype(np.float32)
    images[:, ~triangle_mask(kernels.shape[-1])] = np.nan
    return images


def test_curves_hold_the_logged_fields_at_every_log_time(recordings):
    run, path, _ = recordings["neural"]
    logs = run.logs
    for p in (0, 1):
        base = f"/plant_{p}"
        times, u = _temporal(path, f"{base}/u", "BarChart:values")
        np.testing.assert_allclose(times, logs.time)
        np.testing.assert_array_equal(_bars(u), logs.u[:, p])
        _, lambda_hat = _temporal(path, f"{base}/lambda/estimate", "BarChart:values")
        np.testing.assert_array_equal(_bars(lambda_hat), logs.lambda_hat[:, p])
        np.testing.assert_array_equal(_static(path, f"{base}/lambda/true", "BarChart:values").as_py()[0]["buffer"],
                                      run.lam[p])
        np.testing.assert_allclose(_static(path, f"{base}/u", "BarChart:abscissa").as_py()[0]["buffer"], run.x)
        # the kernel row at each log time is the source's kernel of that time's estimate
        fd = solve_kernel(logs.lambda_hat[:, p], "seed")
        _, row = _temporal(path, f"{base}/kernel_row/estimate", "BarChart:values")
        np.testing.assert_allclose(_bars(row), SCALE * fd[:, -1, :], rtol=1e-12)
        _, row_fd = _temporal(path, f"{base}/kernel_row/fd", "BarChart:values")
        np.testing.assert_allclose(_bars(row_fd), fd[:, -1, :], rtol=1e-12)


def test_heatmaps_are_the_values_with_one_range_over_the_run(recordings):
    run, path, _ = recordings["neural"]
    logs, n = run.logs, run.x.size
    # u over (t, x): one static image, rows x (top = 1), columns t, symmetric range
    u = logs.u[:, 1]
    spacetime = _depth(_static(path, "/plant_1/u_spacetime/image", "DepthImage:buffer").values, n, len(logs.time))
    np.testing.assert_array_equal(spacetime[0], u.T[::-1].astype(np.float32))
    lo, hi = _static(path, "/plant_1/u_spacetime/image", "DepthImage:depth_range").as_py()[0]
    assert lo == pytest.approx(-hi) and hi <= np.abs(u).max() and hi >= np.quantile(np.abs(u), 0.99)
    # the kernel and its error at 8 evenly spaced log times (heatmap_frames=8)
    times, cells = _temporal(path, "/plant_1/kernel/image", "DepthImage:buffer")
    frames = np.unique(np.linspace(0, len(logs.time) - 1, 8).round().astype(int))
    np.testing.assert_allclose(times, logs.time[frames])
    fd = solve_kernel(logs.lambda_hat[frames, 1], "seed")
    expected = _oriented(SCALE * fd)
    np.testing.assert_allclose(_depth(cells, n, n), expected, rtol=1e-6, equal_nan=True)
    lo, hi = _static(path, "/plant_1/kernel/image", "DepthImage:depth_range").as_py()[0]
    assert (lo, hi) == pytest.approx((np.nanmin(expected), np.nanmax(expected)), rel=1e-6)
    _, cells = _temporal(path, "/plant_1/kernel_error/image", "DepthImage:buffer")
    error = _oriented(np.abs((SCALE - 1) * fd))
    np.testing.assert_allclose(_depth(cells, n, n), error, rtol=1e-5, atol=1e-9, equal_nan=True)
    assert _static(path, "/plant_1/kernel_error/image", "DepthImage:depth_range").as_py()[0] == pytest.approx(
        [0.0, np.nanmax(error)], rel=1e-6)
    # the half off the triangle is covered by an opaque grey mask, the triangle left clear
    alpha = _bytes(_static(path, "/plant_1/kernel/mask", "Image:buffer").values).reshape(n, n, 4)[..., 3]
    np.testing.assert_array_equal(alpha == 0, triangle_mask(n))


def test_series_are_the_logged_scalars(recordings):
    run, path, _ = recordings["neural"]
    logs = run.logs
    for key in ("U", "u_l2", "lambda_err_l2", "lyapunov"):
        times, values = _series(path, f"/plant_1/series/{key}")
        np.testing.assert_allclose(times, logs.time)
        np.testing.assert_array_equal(values, logs.series(key)[:, 1])
    _, errors = _series(path, "/plant_0/series/kernel_rel_l2")
    np.testing.assert_array_equal(errors, logs.kernel_error[:, 0])
    np.testing.assert_allclose(errors, SCALE - 1, rtol=1e-9)  # k_hat = 1.1 k_fd everywhere
    _, final = _series(path, "/plant_0/series/u_l2")
    assert final[-1] == pytest.approx(run.summary["final_u_l2"][0], rel=1e-12)


def test_blueprint_shows_only_panels_with_data(recordings):
    expected_kernel = {"/plant_0/kernel_row", "/plant_0/kernel"}
    expected_error = {"/plant_0/kernel_error", "/plant_0/series/kernel_rel_l2"}
    for name, kernel, error in (("open", False, False), ("fd", True, False), ("neural", True, True)):
        _, path, _ = recordings[name]
        origins = set(_blueprint_origins(path))
        entities = _entities(path)
        for origin in origins:  # every panel has data
            assert any(e == origin or e.startswith(origin + "/") for e in entities), (name, origin)
        assert (expected_kernel <= origins) == kernel, (name, origins)
        assert (expected_error <= origins) == error, (name, origins)
        if not error:
            assert not any("kernel_error" in e or "kernel_rel_l2" in e for e in entities | origins), name
        if not kernel:
            assert not any("kernel" in e for e in entities | origins), name
    # two plants: a tab each, each with its own panels
    origins = _blueprint_origins(recordings["neural"][1])
    assert origins.count("/scenario") == 2 and "/plant_1/kernel_error" in origins


def test_rerun_verifies_every_recording(recordings):
    paths = [str(path) for _, path, _ in recordings.values()]
    result = subprocess.run([RERUN, "rrd", "verify", *paths], capture_output=True, text=True)
    assert result.returncode == 0, result.stderr
    assert f"{len(paths)} files verified without error" in result.stdout + result.stderr


def test_recording_holds_each_kernel_frame_once_as_float32_triangles(recordings, tmp_path):
    """A recording costs what it shows: each kernel frame adds the two float32 triangles (k_hat and
    |k_hat - k_fd|) of each plant and no more (the greyed half compresses away).  Its time, a share of
    the seed run, is in that run's report (timings.recording_s), not in a unit test."""
    run, path, facts = recordings["neural"]  # heatmap_frames=8 of 21 log times, two plants
    fewer = record_simulation(run, tmp_path / "one-frame.rrd", plants=[0, 1], heatmap_frames=1)
    n = run.x.size
    triangles = 2 * 2 * (n * (n + 1) // 2) * np.dtype(np.float32).itemsize  # per frame: 2 plants x 2 images
    assert facts["bytes"] - fewer["bytes"] == pytest.approx((8 - 1) * triangles, rel=0.05)
    assert facts["bytes"] == path.stat().st_size and fewer["bytes"] == (tmp_path / "one-frame.rrd").stat().st_size


def test_bad_requests_are_one_line_errors(recordings, tmp_path):
    run, _, _ = recordings["fd"]
    with pytest.raises(ValueError, match="field_plants"):
        record_simulation(run, tmp_path / "x.rrd", plants=[5])
    with pytest.raises(ValueError, match="heatmap_frames"):
        record_simulation(run, tmp_path / "x.rrd", heatmap_frames=0)


def test_value_range():
    values = np.array([[-3.0, 1.0], [np.nan, 2.0]])
    assert value_range(values, symmetric=True) == (-3.0, 3.0)
    assert value_range(values) == (-3.0, 2.0)
    assert value_range(np.abs(values), zero=True) == (0.0, 3.0)
    assert value_range(np.zeros(4)) == (-0.5, 0.5) and value_range(np.zeros(4), symmetric=True) == (-1.0, 1.0)
    spike = np.concatenate([np.ones(999), [1000.0]])
    assert value_range(spike, symmetric=True, quantile=0.99)[1] == pytest.approx(1.0)


def test_view_rejects_what_is_not_a_recording(tmp_path):
    text = tmp_path / "notes.rrd"
    text.write_text("hello")
    for target, message in ((tmp_path / "missing.rrd", "no such file"), (tmp_path, "not a file"),
                            (text, "not a Rerun recording")):
        result = CliRunner().invoke(main, ["view", str(target)])
        assert result.exit_code == 1
        lines = result.output.strip().splitlines()
        assert len(lines) == 1 and lines[0].startswith("Error: ") and message in lines[0], result.output
        assert result.exception is None or isinstance(result.exception, SystemExit)


@pytest.mark.parametrize("keep", ["100 bytes", "half", "all but the last 100 bytes"])
def test_view_refuses_a_truncated_recording_before_starting_the_viewer(recordings, tmp_path, monkeypatch, keep):
    """Rerun's own verification: 100 bytes (the magic, no whole message), half a file (no footer), all but
    the last 100 bytes (a damaged footer); the viewer is never started."""
    data = recordings["fd"][1].read_bytes()
    cut = tmp_path / "cut.rrd"
    cut.write_bytes(data[:{"100 bytes": 100, "half": len(data) // 2, "all but the last 100 bytes": -100}[keep]])
    monkeypatch.setattr(subprocess, "call", lambda command: pytest.fail("the viewer was started"))
    result = CliRunner().invoke(main, ["view", str(cut)])
    lines = result.output.strip().splitlines()
    assert result.exit_code == 1 and len(lines) == 1 and "damaged or truncated Rerun recording" in lines[0], result.output
    for port in ("0", "-1"):
        result = CliRunner().invoke(main, ["view", str(recordings["fd"][1]), "--web", "--web-port", port])
        assert result.exit_code == 2 and "--web-port" in result.output


def test_view_runs_the_viewer(recordings, monkeypatch):
    _, path, _ = recordings["fd"]
    assert check_recording(path) == path
    calls = []
    monkeypatch.setattr(subprocess, "call", lambda command: calls.append(command) or 0)
    result = CliRunner().invoke(main, ["view", str(path), "--web", "--web-port", "9111", "--grpc-port", "9222"])
    assert result.exit_code == 0, result.output
    assert web_url(9111, 9222) in result.output
    assert web_url(9111, 9222) == "http://127.0.0.1:9111/?url=rerun%2Bhttp%3A%2F%2F127.0.0.1%3A9222%2Fproxy"
    assert calls == [viewer_command(path, web=True, web_port=9111, grpc_port=9222)]
    assert calls[0][-7:] == ["--serve-web", "--bind", "127.0.0.1", "--web-viewer-port", "9111", "--port", "9222"]
    assert CliRunner().invoke(main, ["view", str(path)]).exit_code == 0
    assert calls[1][1:] == ["-m", "rerun", str(path)]
    monkeypatch.setattr(subprocess, "call", lambda command: 3)
    result = CliRunner().invoke(main, ["view", str(path)])
    assert result.exit_code == 1 and "status 3" in result.output


def test_simulate_cli_records(tmp_path):
    out = tmp_path / "run"
    result = CliRunner().invoke(main, ["simulate", "seed", "--set", "grid.t_end=0.005", "--out", str(out),
                                       "--record", str(tmp_path / "r.rrd")])
    assert result.exit_code == 0, result.output
    trajectory = np.load(out / "trajectory.npz")
    times, values = _series(tmp_path / "r.rrd", "/plant_0/series/u_l2")
    np.testing.assert_allclose(times, trajectory["time"])
    np.testing.assert_array_equal(values, trajectory["u_l2"][:, 0])


def test_experiment_seed_quick(tmp_path):
    out = tmp_path / "seed"
    result = CliRunner().invoke(main, ["experiment", "seed", "--quick", "--out", str(out)])
    assert result.exit_code == 0, result.output
    report = json.loads((out / "report.json").read_text())
    # the FD figures are deterministic: the digits the README and report.md print (docs/math.md: 7.77e-4, 1.24e-3, 28.13)
    fd = report["fd"]
    assert [format(fd[key], ".4g") for key in ("u_l2_t05", "u_max_t05", "lambda_err_t05")] == ["0.0007763", "0.001235", "28.13"]
    assert report["open_loop"]["growth_factor"] > 1
    neural = report["neural"]
    assert 0 < neural["kernel_rel_l2_mean"] <= neural["kernel_rel_l2_max"] and math.isfinite(neural["final_u_l2"])
    for name, section in (("open", "open_loop"), ("fd", "fd"), ("neural", "neural")):
        _, u_l2 = _series(out / f"seed-{name}.rrd", "/plant_0/series/u_l2")
        assert u_l2[-1] == pytest.approx(report[section]["final_u_l2"], rel=1e-12), name
    _, errors = _series(out / "seed-neural.rrd", "/plant_0/series/kernel_rel_l2")
    assert np.nanmax(errors) == pytest.approx(neural["kernel_rel_l2_max"], rel=1e-12)
    assert "| FD loop ||u|| at t = 0.5 | 0.0007763 | 7.77e-4 |" in (out / "report.md").read_text()
