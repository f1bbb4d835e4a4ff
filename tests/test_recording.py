"""Rerun recordings read back, and the seed experiment's quick version end to end."""

import json
import shutil
import subprocess

import numpy as np
import pyarrow as pa
import pytest
import rerun as rr
from click.testing import CliRunner

import tisim
from tisim.cli import main
from tisim.viz.recording import record_simulation


def _series(path, entity):
    chunks = rr.chunk.RrdReader(str(path)).stream().filter(content=entity, is_static=False,
                                                           components="Scalars:scalars").to_chunks()
    tables = [c.to_record_batch().select(["sim_time", "Scalars:scalars"]) for c in chunks]
    table = pa.Table.from_batches(tables)
    times = np.asarray(table.column("sim_time").cast(pa.int64()).to_numpy()) * 1e-9
    values = np.concatenate([np.asarray(v) for v in table.column("Scalars:scalars").to_pylist()])
    return times, values


def _entities(path):
    return {str(c.entity_path) for c in rr.chunk.RrdReader(str(path)).stream().to_chunks()}


def test_recording_holds_the_entities_and_the_logged_norms(tmp_path):
    rr.set_strict_mode(True)
    run = tisim.simulate("seed", grid={"t_end": 0.02}, kernel={"reference": True}, output={"field_plants": 2},
                         plants=2)
    path = tmp_path / "run.rrd"
    facts = record_simulation(run, path, plants=[0, 1])
    assert facts["bytes"] > 0
    entities = _entities(path)
    for plant in ("plant_0", "plant_1"):
        for name in ("u", "u_spacetime", "lambda_hat", "lambda", "kernel_row", "kernel", "kernel_error",
                     "series/U", "series/u_l2", "series/lambda_err_l2", "series/lyapunov", "series/kernel_rel_l2"):
            assert f"/{plant}/{name}" in entities, (plant, name, sorted(entities))
    assert "/scenario" in entities
    times, values = _series(path, "/plant_1/series/u_l2")
    np.testing.assert_allclose(times, run.logs.time)
    np.testing.assert_allclose(values, run.logs.series("u_l2")[:, 1])
    assert values[-1] == pytest.approx(run.summary["final_u_l2"][1], rel=1e-12)
    rerun = shutil.which("rerun")
    if rerun:
        subprocess.run([rerun, "rrd", "verify", str(path)], check=True, capture_output=True)
    with pytest.raises(ValueError, match="field_plants"):
        record_simulation(run, tmp_path / "x.rrd", plants=[5])


def test_simulate_cli_records(tmp_path):
    out = tmp_path / "run"
    result = CliRunner().invoke(main, ["simulate", "seed", "--set", "grid.t_end=0.005", "--out", str(out),
                                       "--record", str(tmp_path / "r.rrd")])
    assert result.exit_code == 0, result.output
    assert "/plant_0/u" in _entities(tmp_path / "r.rrd")


def test_experiment_seed_quick(tmp_path):
    out = tmp_path / "seed"
    result = CliRunner().invoke(main, ["experiment", "seed", "--quick", "--out", str(out)])
    assert result.exit_code == 0, result.output
    report = json.loads((out / "report.json").read_text())
    for section, key in (("open_loop", "final_u_l2"), ("fd", "final_u_l2"), ("neural", "final_u_l2"),
                         ("neural", "kernel_rel_l2_mean"), ("neural", "kernel_rel_l2_max")):
        assert isinstance(report[section][key], float), (section, key)
    assert "timings" in report and report["timings"]["total_s"] > 0
    assert report["fd"]["u_l2_t05"] == pytest.approx(7.77e-4, rel=0.02)
    assert report["open_loop"]["growth_factor"] > 1
    for name in ("open", "fd", "neural"):
        assert (out / f"seed-{name}.rrd").stat().st_size > 0
    assert "| FD loop ||u|| at t = 0.5 |" in (out / "report.md").read_text()


def test_heatmaps_share_one_colour_scale_across_frames():
    from tisim.viz.recording import _colormap

    mask = np.tril(np.ones((4, 4), dtype=bool))
    frames = np.stack([np.full((4, 4), 0.5), np.full((4, 4), 1.0)])
    rgba = _colormap(frames, mask, signed=False)
    assert rgba.shape == (2, 4, 4, 4)
    assert (rgba[1][mask][:, 1] == 0).all()  # the largest error: full red
    assert (np.abs(rgba[0][mask][:, 1].astype(int) - 127) <= 1).all()  # half of it: half as red
    assert (rgba[..., 3][:, ~mask] == 0).all() and (rgba[..., 3][:, mask] == 255).all()
    signed = _colormap(np.stack([-frames[1], frames[0]]), mask, signed=True)
    assert (signed[0][mask][:, 2] == 255).all() and (signed[0][mask][:, 0] == 0).all()  # -max: full blue
