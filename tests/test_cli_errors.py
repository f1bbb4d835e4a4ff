"""User mistakes and environment faults through the command line: one line, non-zero exit, no traceback.

Each case names what is wrong (the key, file or option) in its message; none starts any work.
"""

import os
import subprocess
import sys

import pytest
from click.testing import CliRunner

from tisim.cli import main

SHORT = ["--set", "grid.t_end=0.001"]


def _cases(tmp_path):
    folder = tmp_path / "a_folder"
    folder.mkdir()
    text = tmp_path / "not_a_model.txt"
    text.write_text("hello")
    bad_toml = tmp_path / "bad.toml"
    bad_toml.write_text("[grid\nnx = 3")
    unknown = tmp_path / "unknown.toml"
    unknown.write_text("[grid]\nnxx = 101\n")
    blocker = tmp_path / "blocker"
    blocker.write_text("a file where a folder should be")
    return [
        (["simulate", str(folder), "--out", str(tmp_path / "o")], "a_folder"),
        (["simulate", str(bad_toml), "--out", str(tmp_path / "o")], "bad.toml"),
        (["simulate", str(unknown), "--out", str(tmp_path / "o")], "grid.nxx"),
        (["simulate", "nonesuch", "--out", str(tmp_path / "o")], "nonesuch"),
        (["simulate", "seed", "--out", str(tmp_path / "o"), "--set", "grid.dt=1"], "grid.dt"),
        (["simulate", "seed", "--out", str(tmp_path / "o"), "--set", "grid.t_end=1e6"], "steps"),
        (["simulate", "seed", "--out", str(tmp_path / "o"), "--set", "grid.t_end=20000",
          "--set", "output.log_every=1"], "memory"),
        (["simulate", "seed", "--out", str(tmp_path / "o"), "--set", "kernel.source=neural",
          "--set", f"kernel.model={text}"] + SHORT, "not_a_model.txt"),
        (["simulate", "seed", "--out", str(tmp_path / "o"), "--set", "kernel.source=neural",
          "--set", f"kernel.model={folder}"] + SHORT, "a_folder"),
        (["simulate", "seed", "--out", str(blocker / "sub")] + SHORT, "--out"),
        (["simulate", "seed", "--out", str(tmp_path / "o"), "--record", str(blocker / "r.rrd")] + SHORT, "--record"),
        (["simulate", "seed", "--out", str(tmp_path / "o"), "--record", str(tmp_path / "r.rrd"),
          "--record-plants", "3"] + SHORT, "--record-plants"),
        (["simulate", "seed", "--out", str(tmp_path / "o"), "--record", str(tmp_path / "r.rrd"),
          "--record-plants", "x"] + SHORT, "--record-plants"),
        (["simulate", "seed", "--out", str(tmp_path / "o"), "--plants", "0"], "--plants"),
        (["simulate", "seed", "--out", str(tmp_path / "o"), "--set", "nonsense"], "nonsense"),
        (["kernel", "abc"], "LAMBDA_SPEC"),
        (["kernel", "--nx", "2"], "--nx"),
        (["kernel", "1e10"], "overflows"),
        (["train", "--data", str(folder), "--out", str(tmp_path / "m")], "a_folder"),
        (["train", "--data", str(folder), "--out", str(tmp_path / "m"), "--epochs", "0"], "--epochs"),
        (["train", "--data", str(tmp_path / "missing"), "--out", str(tmp_path / "m")], "missing"),
        (["generate", "nonesuch", "--out", str(tmp_path / "d.zarr")], "nonesuch"),
        (["generate", "seed", "--out", str(blocker / "d.zarr")], "--out"),
        (["experiment", "sweep", "--model", str(folder), "--plants", "2", "--t-end", "0.001",
          "--out", str(tmp_path / "sw")], "a_folder"),
        (["experiment", "sweep", "--model", str(text)], "not_a_model.txt"),
    ]


def test_user_mistakes_give_one_line_errors(tmp_path):
    runner = CliRunner()
    failures = []
    for args, name in _cases(tmp_path):
        result = runner.invoke(main, args)
        stderr = result.stderr
        error_lines = [line for line in stderr.splitlines() if line.startswith("Error:")]
        ok = (result.exit_code not in (0, None) and isinstance(result.exception, SystemExit)
              and "Traceback" not in stderr + result.stdout and len(error_lines) == 1 and name in error_lines[0])
        if not ok:
            failures.append(f"{' '.join(args)} -> exit {result.exit_code}, {result.exception!r}: {stderr.strip()[-300:]}")
    assert not failures, "\n".join(failures)


def test_a_billion_plants_refused_at_once_with_an_estimate(tmp_path, monkeypatch):
    """Refused from the configuration: no plant is drawn and no loop built (a spy on both)."""
    import tisim.loop.simulate as simulate

    def no_work(*args, **kwargs):
        raise AssertionError("work started before the refusal")

    monkeypatch.setattr(simulate, "draw_plant", no_work)
    monkeypatch.setattr(simulate, "build_loop", no_work)
    result = CliRunner().invoke(main, ["simulate", "seed", "--plants", "1000000000", "--out", str(tmp_path / "o")])
    assert result.exit_code == 1 and "TiB of memory" in result.stderr and "--plants" in result.stderr


def test_debug_shows_the_traceback_and_a_real_process_prints_one_line(tmp_path):
    env = {**os.environ, "TISIM_ARCH": "cpu"}
    command = [sys.executable, "-m", "tisim.cli", "kernel", "1e10"]
    plain = subprocess.run(command, capture_output=True, text=True, env=env)
    assert plain.returncode == 1 and "Traceback" not in plain.stderr
    assert [line for line in plain.stderr.splitlines() if line.startswith("Error:")] != []
    debug = subprocess.run([sys.executable, "-m", "tisim.cli", "--debug", "kernel", "1e10"], capture_output=True,
                           text=True, env=env)
    assert debug.returncode != 0 and "Traceback" in debug.stderr and "NonFiniteError" in debug.stderr


@pytest.mark.parametrize("value", ["nan", "inf"])
def test_kernel_command_output_is_valid_json_or_an_error(value):
    result = CliRunner().invoke(main, ["kernel", value])
    assert result.exit_code != 0 and "NaN" not in result.stdout and "Traceback" not in result.stderr
