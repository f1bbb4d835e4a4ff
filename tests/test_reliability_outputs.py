"""Outputs the project owns (issue 30, kinds 1-3): a command replaces only files it wrote (the ledger of
tisim.core.outputs), refuses anything else before any work, writes every output atomically (recordings
and reports too), and a resume checks the digest of what it trusts."""

import json
import os
import subprocess
import sys
import textwrap

import numpy as np
import pytest
from click.testing import CliRunner

import tisim
from tisim.cli import main
from tisim.core.outputs import LEDGER, OutputFolder
from tisim.data import KernelStore
from tisim.data.generate import generate
from tisim.errors import InputError, TisimError

TINY_SIM = ["--set", "grid.t_end=0.0005", "--set", "grid.nx=21", "--set", "grid.dt=1e-4"]
TINY_RECIPE = {"grid": {"nx": 11, "dt": 2e-4, "t_end": 0.002}, "plant": {"plants": 2, "seed": 5},
               "dataset": {"sample_every": 5, "chunk_rows": 4}}


def _simulate(out, *extra):
    return CliRunner().invoke(main, ["simulate", "seed", *TINY_SIM, "--out", str(out), *extra])


@pytest.mark.parametrize("name", ["summary.json", "trajectory.npz"])
def test_simulate_refuses_a_file_it_did_not_write_before_any_work(tmp_path, name):
    out = tmp_path / "out"
    out.mkdir()
    (out / name).write_text("the user's own")
    result = _simulate(out)
    assert result.exit_code == 1 and f"already holds {name}, which tisim did not write there" in result.output
    assert (out / name).read_text() == "the user's own" and "plant(s)" not in result.output  # no run happened


def test_simulate_replaces_its_own_output_but_not_an_edited_one(tmp_path):
    out = tmp_path / "out"
    assert _simulate(out).exit_code == 0
    assert _simulate(out).exit_code == 0  # its own earlier output (the ledger proves it)
    assert set(json.loads((out / LEDGER).read_text())["files"]) == {"summary.json", "trajectory.npz"}
    (out / "summary.json").write_text((out / "summary.json").read_text() + " ")
    result = _simulate(out)
    assert result.exit_code == 1 and "(or which changed since)" in result.output
    (out / LEDGER).write_text("{damaged")  # a ledger that proves nothing: every file is the user's
    (out / "summary.json").unlink()
    assert "already holds trajectory.npz" in _simulate(out).output
    with pytest.raises(InputError, match="already holds trajectory.npz"):
        tisim.simulate("seed", grid={"t_end": 0.0005, "nx": 21, "dt": 1e-4}).save(out)


@pytest.mark.parametrize("target", ["out", "out/summary.json", "out/trajectory.npz"])
def test_a_recording_onto_the_out_folder_or_its_files_is_refused_before_the_run(tmp_path, target):
    result = _simulate(tmp_path / "out", "--record", str(tmp_path / target))
    assert result.exit_code == 1 and "is the --out folder or one of its files" in result.output
    assert not (tmp_path / "out" / "summary.json").exists()


@pytest.mark.parametrize("entries", [["a.partial"], ["lambda_hat/"], ["lambda_hat/", "x.partial"],
                                     ["zarr.json:{}"], ['zarr.json:{"attributes": {"format": "other/1"}}'],
                                     ["zarr.json:{", "kernel_tri/"]])
def test_generate_never_removes_a_folder_that_is_not_provably_its_own_creation(tmp_path, entries):
    out = tmp_path / "dl"
    out.mkdir()
    for entry in entries:
        name, _, text = entry.partition(":")
        (out / name.rstrip("/")).mkdir() if name.endswith("/") else (out / name).write_text(text or "x")
    before = sorted(p.name for p in out.iterdir())
    with pytest.raises(TisimError, match="is not a tisim dataset store"):
        generate(TINY_RECIPE, out)
    assert sorted(p.name for p in out.iterdir() if p.name != "writer.lock") == before


def test_an_unfinished_creation_of_its_own_is_still_resumed(tmp_path):
    out = tmp_path / "d.zarr"
    generate(TINY_RECIPE, out)
    whole = (out / "commit.json").read_bytes()
    (out / "commit.json").unlink()  # killed just before its commit record
    generate(TINY_RECIPE, out)
    assert (out / "commit.json").read_bytes() == whole and KernelStore(out).rows > 0


def test_the_ledger_refuses_links_and_folders_in_place_of_its_files(tmp_path):
    folder = OutputFolder(tmp_path)
    (tmp_path / "report.md").mkdir()
    os.symlink(tmp_path / "nowhere", tmp_path / "report.json")
    for name in ("report.md", "report.json"):
        with pytest.raises(InputError, match=f"already holds {name}"):
            folder.claim([name])
    folder.write_text("notes.md", "mine")
    assert folder.owns("notes.md") and not folder.owns("report.md")
    folder.claim(["notes.md", "missing.md"])


def test_margin_refuses_reports_it_did_not_write_before_any_work(tmp_path):
    from tisim.experiments.margin import run_margin

    out = tmp_path / "m"
    out.mkdir()
    (out / "report.md").write_text("notes")
    with pytest.raises(InputError, match="already holds report.md"):
        run_margin(None, out, plants=2, nx=21, log=lambda message: pytest.fail("work started"))
    assert (out / "report.md").read_text() == "notes"


SCRIPT = textwrap.dedent("""
    import resource, sys
    resource.setrlimit(resource.RLIMIT_FSIZE, (200_000, resource.RLIM_INFINITY))
    from tisim.cli import main
    sys.argv = ["tisim", "simulate", "transport", "--set", "grid.t_end=2.0", "--out", sys.argv[1], "--record", sys.argv[2]]
    main()
""")


def test_a_recording_that_hits_the_file_size_limit_keeps_the_old_one_and_names_the_file(tmp_path):
    path = tmp_path / "r.rrd"
    path.write_bytes(b"RRF2 the previous good recording")
    done = subprocess.run([sys.executable, "-c", SCRIPT, str(tmp_path / "out"), str(path)], capture_output=True,
                          text=True, timeout=300)
    errors = [line for line in done.stderr.splitlines() if line.startswith("Error:")]
    assert done.returncode == 1 and len(errors) == 1 and str(path) in errors[0] and "ulimit -f" in errors[0], done.stderr
    assert path.read_bytes() == b"RRF2 the previous good recording"
    assert not [p for p in tmp_path.iterdir() if p.name.endswith(".partial")]


def test_sweep_results_of_another_model_are_not_reused(tmp_path, monkeypatch):
    """sweep.json records the model's digest: a model retrained in place does not inherit the old results."""
    from tisim.experiments import sweep

    class Ran(Exception):
        pass

    def first_run(sections, executor):
        raise Ran(sections["kernel"]["source"])

    monkeypatch.setattr("tisim.neural.operator.model_digest", lambda model: "b" * 64)  # retrained: another digest
    monkeypatch.setattr("tisim.neural.operator.load_operator",
                        lambda model, device=None: type("M", (), {"model": type("N", (), {"nx": 21})()})())
    monkeypatch.setattr(sweep, "_run", first_run)
    out = tmp_path / "s"
    earlier = {"plants": 2, "t_end": 0.01, "model": "m", "model_digest": "a" * 64, "nx": 21, "neural_update_every": 10,
               "results": {"chebyshev/fd": {}}}
    OutputFolder(out).write_text("sweep.json", json.dumps(earlier))
    with pytest.raises(Ran, match="fd"):  # chebyshev/fd runs again: the old result was not taken as done
        sweep.run_sweep("m", out, plants=2, t_end=0.01, log=lambda message: None)
    OutputFolder(out).write_text("sweep.json", json.dumps({**earlier, "model_digest": "b" * 64}))
    with pytest.raises(Ran, match="neural"):  # the same model: its finished run is kept
        sweep.run_sweep("m", out, plants=2, t_end=0.01, log=lambda message: None)


def test_the_ledger_digest_is_the_files(tmp_path):
    folder = OutputFolder(tmp_path)
    folder.write("a.npz", lambda temporary: np.savez(open(temporary, "wb"), x=np.arange(3)))
    entry = json.loads((tmp_path / LEDGER).read_text())["files"]["a.npz"]
    import hashlib

    assert entry["sha256"] == hashlib.sha256((tmp_path / "a.npz").read_bytes()).hexdigest()
    assert entry["bytes"] == (tmp_path / "a.npz").stat().st_size


def test_a_store_of_one_precision_is_not_resumed_in_the_other(tmp_path, reinit):
    f64 = tmp_path / "f64.zarr"
    generate(TINY_RECIPE, f64)
    assert "precision" not in KernelStore(f64).attrs  # an f64 store keeps the attributes it always had
    reinit(arch="cpu", precision="f32")
    with pytest.raises(TisimError, match="was generated in f64 but this run is f32"):
        generate(TINY_RECIPE, f64)
    f32 = tmp_path / "f32.zarr"
    generate(TINY_RECIPE, f32)
    assert KernelStore(f32).attrs["precision"] == "f32"
    assert KernelStore(f32).fingerprint() != KernelStore(f64).fingerprint()
    reinit(arch="cpu", precision="f64")
    with pytest.raises(TisimError, match="was generated in f32 but this run is f64"):
        generate(TINY_RECIPE, f32)


def test_a_store_whose_nx_disagrees_with_its_arrays_is_damaged(tmp_path):
    out = tmp_path / "d.zarr"
    generate(TINY_RECIPE, out)
    meta = json.loads((out / "zarr.json").read_text())
    for nx in (12, 10, 2):
        meta["attributes"]["nx"] = nx
        (out / "zarr.json").write_text(json.dumps(meta))
        with pytest.raises(TisimError, match=f"which does not fit the store's nx = {nx}; the store is damaged"):
            KernelStore(out)


@pytest.fixture(scope="module")
def trained(tmp_path_factory):
    from tisim.neural.training import train

    root = tmp_path_factory.mktemp("ckpt")
    generate({**TINY_RECIPE, "grid": {"nx": 15, "dt": 2e-4, "t_end": 0.004}, "plant": {"plants": 4, "seed": 5}},
             root / "d.zarr")
    train(root / "d.zarr", "tiny", root / "m", epochs=2, seed=0)
    return root


@pytest.mark.parametrize("where", [0.3, 0.6, 0.9])
def test_one_flipped_bit_in_the_training_state_is_refused_on_resume(trained, tmp_path, where):
    """The state's own sha256: a flip anywhere in the stored tensors (not only in the zip's metadata) is
    refused, where a plain torch.load would resume with other weights."""
    import shutil

    from tisim.neural.training import TrainingError, train

    model = tmp_path / "m"
    shutil.copytree(trained / "m", model)
    state = model / "train_state.pt"
    data = bytearray(state.read_bytes())
    data[int(len(data) * where)] ^= 0x10
    state.write_bytes(bytes(data))
    with pytest.raises(TrainingError, match="train_state.pt (does not match its own sha256|is damaged)"):
        train(trained / "d.zarr", "tiny", model, epochs=3, seed=0)
