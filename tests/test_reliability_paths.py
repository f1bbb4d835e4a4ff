"""Paths judged by what they are on disk (tisim.core.paths), at every path option: a table of cases per kind."""

import os

import pytest
from click.testing import CliRunner

from tisim.cli import main
from tisim.core.paths import Kind, classify, require
from tisim.errors import InputError

SHORT = ["--set", "grid.t_end=0.001"]


def _make(tmp_path, what: str):
    """A path of kind ``what`` under tmp_path."""
    path = tmp_path / what
    if what in ("folder", "m.v2", "sweep.2026", "tmp.Xy3kq9"):
        path.mkdir()
    elif what in ("file", "notes.txt"):
        path.write_text("x")
    elif what == "loop":
        os.symlink(path, path)
    elif what == "dangling":
        os.symlink(tmp_path / "nowhere", path)
    elif what == "fifo":
        os.mkfifo(path)
    elif what == "link-to-folder":
        (tmp_path / "target").mkdir()
        os.symlink(tmp_path / "target", path)
    elif what == "through-file":
        (tmp_path / "blocker").write_text("x")
        path = tmp_path / "blocker" / "below"
    elif what == "too-long":
        path = tmp_path / ("x" * 300)
    elif what == "device":
        path = type(tmp_path)("/dev/null")
    return path


KINDS = [("missing", Kind.MISSING), ("folder", Kind.FOLDER), ("m.v2", Kind.FOLDER), ("tmp.Xy3kq9", Kind.FOLDER),
         ("file", Kind.FILE), ("notes.txt", Kind.FILE), ("device", Kind.DEVICE), ("fifo", Kind.SPECIAL),
         ("loop", Kind.LOOP), ("dangling", Kind.DANGLING), ("link-to-folder", Kind.FOLDER),
         ("through-file", Kind.THROUGH_FILE), ("too-long", Kind.TOO_LONG)]


@pytest.mark.parametrize("what, kind", KINDS)
def test_classify_by_what_the_path_is(tmp_path, what, kind):
    assert classify(_make(tmp_path, what)) is kind


#: (path kind, expectation, None when accepted or a fragment of the true message)
REQUIRE = [
    ("missing", "output folder", None), ("folder", "output folder", None), ("m.v2", "output folder", None),
    ("sweep.2026", "output folder", None), ("tmp.Xy3kq9", "output folder", None),
    ("link-to-folder", "output folder", None), ("file", "output folder", "is a file, not a folder; give a folder"),
    ("notes.txt", "output folder", "is a file"), ("device", "output folder", "/dev/null is a device"),
    ("fifo", "output folder", "is a special file"), ("loop", "output folder", "is a symbolic link loop"),
    ("dangling", "output folder", "symbolic link to a missing target"),
    ("through-file", "output folder", "is a path through a file"),
    ("too-long", "output folder", "name too long"),
    ("missing", "output store", None), ("m.v2", "output store", None), ("file", "output store", "is a file"),
    ("device", "output store", "is a device"),
    ("missing", "output file", None), ("file", "output file", None), ("notes.txt", "output file", None),
    ("folder", "output file", "is a folder, not a file; give a file path"), ("m.v2", "output file", "is a folder"),
    ("device", "output file", "is a device"), ("loop", "output file", "symbolic link loop"),
    ("file", "input file", None), ("missing", "input file", "does not exist"),
    ("folder", "input file", "is a folder"), ("device", "input file", "is a device"),
    ("loop", "input file", "symbolic link loop"), ("dangling", "input file", "missing target"),
    ("folder", "input folder", None), ("m.v2", "input folder", None), ("file", "input folder", "is a file"),
    ("device", "input folder", "is a device"), ("missing", "input folder", "does not exist"),
    ("loop", "input folder", "symbolic link loop"),
]


@pytest.mark.parametrize("what, expects, message", REQUIRE)
def test_require_accepts_what_fits_and_says_what_does_not(tmp_path, what, expects, message):
    path = _make(tmp_path, what)
    if message is None:
        assert require(path, expects, "--opt") == path
    else:
        with pytest.raises(InputError, match=rf"^--opt .*{message}"):
            require(path, expects, "--opt")


def test_a_missing_output_below_a_missing_folder_is_fine_and_nothing_is_created(tmp_path):
    path = tmp_path / "runs" / "2026.12" / "seed.zarr"
    assert require(path, "output store", "--out") == path
    assert not (tmp_path / "runs").exists()


def _one_error_line(result) -> str:
    lines = [line for line in result.stderr.splitlines() if line.startswith("Error:")]
    assert result.exit_code not in (0, None) and len(lines) == 1, (result.exit_code, result.stderr)
    assert "Traceback" not in result.stderr + result.stdout
    return lines[0]


#: every path option of the command line, with a path of the wrong kind: (args with {p}, option name)
OPTIONS = [
    (["simulate", "seed", "--out", "{p}"], "--out"),
    (["simulate", "seed", "--out", "{tmp}/o", "--record", "{p}"], "--record"),
    (["generate", "seed", "--out", "{p}"], "--out"),
    (["train", "--data", "{p}", "--out", "{tmp}/m"], "--data"),
    (["train", "--data", "{tmp}", "--out", "{p}"], "--out"),
    (["experiment", "seed", "--out", "{p}"], "--out"),
    (["experiment", "seed", "--out", "{tmp}/s", "--recordings", "{p}"], "--recordings"),
    (["experiment", "sweep", "--model", "{p}", "--out", "{tmp}/w"], "--model"),
    (["experiment", "sweep", "--model", "{tmp}", "--out", "{p}"], "--out"),
    (["experiment", "margin", "--model", "{p}", "--out", "{tmp}/w"], "--model"),
    (["experiment", "margin", "--model", "{tmp}", "--out", "{p}"], "--out"),
    (["view", "{p}"], "RECORDING"),
    (["simulate", "{p}", "--out", "{tmp}/o"], "{p}"),
]


@pytest.mark.parametrize("args, option", OPTIONS)
@pytest.mark.parametrize("what", ["device", "loop", "fifo"])
def test_every_path_option_says_what_the_path_is(tmp_path, args, option, what):
    path = _make(tmp_path, what)
    filled = [a.format(p=path, tmp=tmp_path) for a in args]
    line = _one_error_line(CliRunner().invoke(main, filled))
    assert option.format(p=path) in line and str(path) in line and Kind(classify(path)).value in line


@pytest.mark.parametrize("folder", ["runs/sweep.2026", "models/m.v2", "tmp.Xy3kq9"])
def test_dotted_output_folders_work_and_work_again(tmp_path, folder):
    out = tmp_path / folder
    for _ in range(2):  # the second run writes into the existing folder
        result = CliRunner().invoke(main, ["simulate", "seed", "--out", str(out)] + SHORT)
        assert result.exit_code == 0, result.stderr
    assert (out / "summary.json").exists()


def test_a_store_in_a_dotted_folder_is_generated_then_found_complete(tmp_path):
    out = tmp_path / "runs" / "2026.12" / "seed.zarr"
    args = ["generate", "seed", "--out", str(out), "--plants", "1", "--set", "grid.t_end=0.002",
            "--set", "dataset.sample_every=5"]
    for _ in range(2):
        result = CliRunner().invoke(main, args)
        assert result.exit_code == 0, result.stderr
    assert "0 new" in result.stdout


def test_a_training_run_in_a_dotted_folder_resumes(tmp_path):
    store = tmp_path / "data.v1" / "seed.zarr"
    result = CliRunner().invoke(main, ["generate", "seed", "--out", str(store), "--plants", "4",
                                       "--set", "grid.t_end=0.01", "--set", "dataset.sample_every=100"])
    assert result.exit_code == 0, result.stderr
    out = tmp_path / "models" / "m.v2"
    for epochs in (1, 2):  # the second run resumes from the first's checkpoint
        result = CliRunner().invoke(main, ["train", "--data", str(store), "--config", "tiny", "--out", str(out),
                                           "--epochs", str(epochs)])
        assert result.exit_code == 0, result.stderr
    assert result.stdout.startswith("2 epochs")
