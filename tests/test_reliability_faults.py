"""Environment faults as one true line (tisim.errors.describe), real where this machine allows: a file size
limit (RLIMIT_FSIZE), a full device (/dev/full), SIGTERM; the rest through the same classifier."""

import errno
import os
import signal
import subprocess
import sys
import textwrap
import time

import pytest
from click.testing import CliRunner

from tisim.cli import main
from tisim.core.files import atomic_write
from tisim.errors import ACTIVITIES, EnvironmentFault, describe, environment_fault

SHORT = ["--set", "grid.t_end=0.001"]
ENV = {**os.environ, "TISIM_ARCH": "cpu"}


def _error_lines(text: str) -> list[str]:
    return [line for line in text.splitlines() if line.startswith("Error:")]


#: (error, command, fragments that must be in the line, fragments that must not)
FAULTS = [
    (OSError(errno.ENOSPC, "No space left on device", "out/trajectory.npz"), "simulate",
     ["out/trajectory.npz", "no space left", "free some space", "results were not written"], ["finished work is kept"]),
    (OSError(errno.ENOSPC, "No space left on device", "d.zarr/commit.json"), "generate",
     ["d.zarr/commit.json", "finished work is kept"], []),
    (OSError(errno.EDQUOT, "Disk quota exceeded", "m/train_state.pt"), "train",
     ["m/train_state.pt", "quota", "finished work is kept"], []),
    (OSError(errno.EFBIG, "File too large", "out/summary.json"), "simulate",
     ["out/summary.json", "file too large", "ulimit -f"], ["finished work is kept"]),
    (OSError(errno.EACCES, "Permission denied", "data/seed.zarr/zarr.json"), "train",
     ["data/seed.zarr/zarr.json", "permission denied", "chmod"], ["damaged", "delete"]),
    (PermissionError(errno.EPERM, "Operation not permitted", "x"), None, ["x: permission denied"], []),
    (OSError(errno.EROFS, "Read-only file system", "/ro/out"), "simulate", ["/ro/out", "read-only"], []),
    (OSError(errno.EMFILE, "Too many open files"), "generate", ["too many open files", "ulimit -n"], []),
    (OSError(errno.EIO, "Input/output error", "f"), None, ["f: input/output error"], []),
    (RuntimeError("[enforce fail at inline_container.cc:626] . unexpected pos 64 vs 0"), "train",
     ["could not be written", "full disk", "ulimit -f", "finished work is kept"], ["internal error"]),
    (RuntimeError("PytorchStreamWriter failed writing file data/0: file write failed"), "simulate",
     ["could not be written"], ["finished work is kept"]),
]


@pytest.mark.parametrize("error, command, present, absent", FAULTS)
def test_each_fault_is_one_true_line_with_its_remedy(error, command, present, absent):
    line = describe(error, command)
    assert line is not None and "\n" not in line
    for fragment in present:
        assert fragment in line, (fragment, line)
    for fragment in absent:
        assert fragment not in line, (fragment, line)


def test_the_memory_remedy_is_each_commands_own():
    remedies = {command: describe(MemoryError(), command) for command in
                ("simulate", "generate", "train", "load model", "experiment sweep")}
    assert len(set(remedies.values())) == len(remedies)  # no remedy printed for every command
    assert "--plants" in remedies["simulate"] and "memory_budget_mb" in remedies["generate"]
    assert "--config" in remedies["train"] and "loading the model" in remedies["load model"]
    assert "--plants" not in remedies["generate"] + remedies["train"] + remedies["load model"]
    numpy_error = describe(MemoryError("Unable to allocate 80.0 GiB for an array with shape (10, 10)"), "simulate")
    assert "needed 80.0 GiB" in numpy_error


def test_a_model_load_inside_any_command_gets_the_model_remedy(tmp_path, monkeypatch):
    from tisim.neural import operator

    def no_memory(directory):
        raise MemoryError()

    monkeypatch.setattr(operator, "read_info", no_memory)
    with pytest.raises(MemoryError) as caught:
        operator.load_operator(tmp_path)
    assert "while loading the model" in describe(caught.value, "simulate")


def test_taichi_runtime_errors_are_named():
    from taichi.lang.exception import TaichiRuntimeError

    line = describe(TaichiRuntimeError("[cuda_driver.h] CUDA_ERROR_OUT_OF_MEMORY: out of memory"), "simulate")
    assert line.startswith("out of memory on the Taichi device") and "--plants" in line
    line = describe(TaichiRuntimeError("[llvm] some failure\nmore"), "simulate")
    assert "Taichi backend failed" in line and "--arch cpu" in line and "\n" not in line


@pytest.mark.parametrize("error", [ValueError("x"), KeyError("k"), RuntimeError("a bug"), OSError("no errno")])
def test_what_is_not_an_environment_fault_is_not_classified(error):
    assert describe(error) is None and environment_fault(error) is None


@pytest.mark.parametrize("error", [
    PermissionError(errno.EACCES, "Permission denied"),
    OSError(errno.ENOSPC, "No space left on device"),
    MemoryError(),
])
def test_environment_fault_names_the_file_for_code_that_would_say_damaged(tmp_path, error):
    fault = environment_fault(error, tmp_path / "model.json")
    assert isinstance(fault, EnvironmentFault) and str(tmp_path / "model.json") in str(fault)
    assert "damaged" not in str(fault)
    wrapped = RuntimeError("a library's wrapper")
    wrapped.__cause__ = error
    assert isinstance(environment_fault(wrapped, tmp_path), EnvironmentFault)


# ---- real faults --------------------------------------------------------------------------------------------

def test_a_full_device_names_the_target_not_a_bare_errno(tmp_path):
    def onto_dev_full(tmp):
        with open("/dev/full", "wb") as full:  # the kernel's ENOSPC, with no file name attached
            full.write(b"x" * 100)

    with pytest.raises(OSError) as caught:
        atomic_write(tmp_path / "summary.json", onto_dev_full)
    assert caught.value.errno == errno.ENOSPC and caught.value.filename == str(tmp_path / "summary.json")
    assert describe(caught.value, "simulate").startswith(f"{tmp_path / 'summary.json'}: no space left")
    assert list(tmp_path.iterdir()) == []  # no temporary left


FSIZE = textwrap.dedent("""
    import resource, sys
    resource.setrlimit(resource.RLIMIT_FSIZE, (int(sys.argv[2]), resource.RLIM_INFINITY))
    from tisim.core.files import atomic_write
    from tisim.errors import describe
    import torch
    try:
        atomic_write(sys.argv[1], lambda tmp: torch.save({"w": torch.zeros(10**6)}, tmp))
    except Exception as error:
        print(type(error).__name__, describe(error, "train"))
""")


def test_a_file_size_limit_during_a_torch_save_is_named_as_such(tmp_path):
    target = tmp_path / "train_state.pt"
    result = subprocess.run([sys.executable, "-c", FSIZE, str(target), "100000"], capture_output=True, text=True,
                            env=ENV, timeout=120)
    line = result.stdout.strip()
    assert line.startswith("WriteError") and str(target) in line and "file too large" in line, result
    assert "enforce fail" not in line and not list(tmp_path.glob(".*.tmp"))


def _fsize_limit(limit):
    def apply():
        import resource

        resource.setrlimit(resource.RLIMIT_FSIZE, (limit, resource.RLIM_INFINITY))
    return apply


def test_ulimit_f_during_simulate_is_one_line_naming_the_file(tmp_path):
    out = tmp_path / "out"
    result = subprocess.run([sys.executable, "-m", "tisim.cli", "simulate", "seed", "--out", str(out)] + SHORT,
                            capture_output=True, text=True, env=ENV, timeout=300, preexec_fn=_fsize_limit(2000))
    lines = _error_lines(result.stderr)
    assert result.returncode == 1 and len(lines) == 1 and "Traceback" not in result.stderr, result.stderr
    assert str(out) in lines[0] and "file too large" in lines[0] and "ulimit -f" in lines[0]
    assert "finished work is kept" not in lines[0]


def test_a_full_disk_during_simulate_does_not_claim_work_was_kept(tmp_path, monkeypatch):
    real = os.replace

    def full(source, target, *args, **kwargs):
        if str(target).endswith(("trajectory.npz", "summary.json")):
            raise OSError(errno.ENOSPC, "No space left on device")
        return real(source, target, *args, **kwargs)

    monkeypatch.setattr(os, "replace", full)
    result = CliRunner().invoke(main, ["simulate", "seed", "--out", str(tmp_path / "o")] + SHORT)
    lines = _error_lines(result.stderr)
    assert result.exit_code == 1 and len(lines) == 1
    assert "no space left" in lines[0] and "trajectory.npz" in lines[0] and "finished work is kept" not in lines[0]


@pytest.mark.parametrize("command, kept", [("simulate", False), ("generate", True)])
def test_memory_errors_through_the_cli_get_the_commands_remedy(tmp_path, monkeypatch, command, kept):
    import tisim.data.generate
    import tisim.loop.simulate

    def no_memory(*args, **kwargs):
        raise MemoryError()

    monkeypatch.setattr(tisim.loop.simulate, "check_memory", no_memory)
    monkeypatch.setattr(tisim.data.generate, "check_dataset_size", no_memory)
    args = {"simulate": ["simulate", "seed", "--out", str(tmp_path / "o")],
            "generate": ["generate", "seed", "--out", str(tmp_path / "d.zarr")]}[command]
    lines = _error_lines(CliRunner().invoke(main, args).stderr)
    assert len(lines) == 1 and lines[0] == f"Error: {describe(MemoryError(), command)}"
    assert ACTIVITIES[command][0] in lines[0]


@pytest.mark.parametrize("command", [
    ["simulate", "seed", "--out", "{tmp}/o", "--plants", "20000", "--set", "grid.t_end=2"],
    ["generate", "seed", "--out", "{tmp}/d.zarr", "--plants", "20", "--set", "dataset.batch_plants=1"],
])
def test_sigterm_is_handled_like_ctrl_c(tmp_path, command):
    args = [a.format(tmp=tmp_path) for a in command]
    process = subprocess.Popen([sys.executable, "-m", "tisim.cli", *args], stdout=subprocess.PIPE,
                               stderr=subprocess.PIPE, text=True, env=ENV)
    for line in process.stderr:  # past start-up (the handler is set), into the work
        if line.startswith(("[Taichi]", "planned")):
            break
    time.sleep(2.0)
    process.send_signal(signal.SIGTERM)
    _, stderr = process.communicate(timeout=120)
    lines = _error_lines(stderr)
    assert process.returncode == 143 and len(lines) == 1 and "Traceback" not in stderr, stderr
    assert lines[0].startswith("Error: terminated (SIGTERM)")
    kept = "finished work is kept" in lines[0]
    assert kept == (args[0] == "generate")
    assert not [p for p in tmp_path.rglob(".*.tmp")]  # no temporary left behind


# ---- a file unreadable for permissions is a permission problem, never "damaged" -----------------------------

def _denied(*args, **kwargs):
    raise PermissionError(errno.EACCES, "Permission denied")


def _open_store(tmp_path, monkeypatch):
    import zarr

    from tisim.data.store import KernelStore

    for name in ("zarr.json", "commit.json"):
        (tmp_path / name).write_text("{}")
    monkeypatch.setattr(zarr, "open_group", _denied)
    KernelStore(tmp_path)


def _open_model(tmp_path, monkeypatch):
    from pathlib import Path

    from tisim.neural.operator import load_operator

    (tmp_path / "model.json").write_text("{}")
    real = Path.open  # the loader reads model.json through Path.open, bounded by its size
    monkeypatch.setattr(Path, "open", lambda self, *a, **k: _denied() if self.name == "model.json"
                        else real(self, *a, **k))
    load_operator(tmp_path)


def _open_checkpoint(tmp_path, monkeypatch):
    import types

    import torch

    from tisim.neural.checkpoint import Checkpoint

    (tmp_path / "train_state.pt").write_bytes(b"x")
    monkeypatch.setattr(torch, "load", _denied)
    Checkpoint(tmp_path / "train_state.pt", fingerprint="f", config="c").restore(types.SimpleNamespace(device="cpu"))


def _open_scenario(tmp_path, monkeypatch):
    from pathlib import Path

    from tisim.loop.scenario import resolve

    (tmp_path / "s.toml").write_text("[grid]\nnx = 11\n")
    monkeypatch.setattr(Path, "read_text", _denied)
    resolve(str(tmp_path / "s.toml"))


@pytest.mark.parametrize("reader", [_open_store, _open_model, _open_checkpoint, _open_scenario])
def test_an_unreadable_file_is_reported_as_a_permission_problem(tmp_path, monkeypatch, reader):
    from tisim.errors import TisimError

    with pytest.raises(TisimError) as caught:
        reader(tmp_path, monkeypatch)
    message = str(caught.value).lower()
    assert "permission denied" in message and str(tmp_path) in str(caught.value), message
    assert "damaged" not in message and "delete" not in message and "regenerate" not in message
