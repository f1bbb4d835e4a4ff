"""Start-up (issue 28): what a command imports, where Taichi's offline cache lives, the front end's memo
and compile_s apart from wall_s.  No wall-clock figure is asserted: bench/startup.py measures them."""

import json
import os
import subprocess
import sys
from pathlib import Path

import numpy as np
import pytest

import tisim
from tisim.core import compiling

ROOT = Path(__file__).resolve().parents[1]
HEAVY = ["torch", "rerun", "gymnasium"]


def _modules_after(arguments: list[str], tmp_path, **env) -> list[str]:
    """The modules of HEAVY (and taichi) imported by ``tisim ARGUMENTS`` run to its end in a fresh process."""
    code = ("import runpy, sys, json\nsys.argv = ['tisim', *json.loads(sys.argv[1])]\ntry:\n"
            " runpy.run_module('tisim.cli', run_name='__main__')\nexcept SystemExit as e:\n"
            " assert not e.code, e.code\n"
            f"print('\\nMODULES', json.dumps([m for m in {HEAVY + ['taichi']!r} if m in sys.modules]))")
    done = subprocess.run([sys.executable, "-c", code, json.dumps(arguments)], capture_output=True, text=True,
                          cwd=tmp_path, env={**os.environ, "PYTHONPATH": str(ROOT), "TISIM_ARCH": "cpu", **env},
                          timeout=600)
    assert done.returncode == 0, done.stderr[-2000:]
    return json.loads(done.stdout.rsplit("MODULES", 1)[1])


def test_help_kernel_and_an_fd_simulate_import_neither_torch_nor_rerun_nor_gymnasium(tmp_path):
    assert _modules_after(["--help"], tmp_path) == []  # not even Taichi
    assert _modules_after(["kernel", "seed", "--nx", "21"], tmp_path) == ["taichi"]
    assert _modules_after(["simulate", "seed", "--set", "grid.t_end=0.0002", "--out", str(tmp_path / "run")],
                          tmp_path) == ["taichi"]


def test_import_tisim_loads_no_taichi_and_its_names_on_first_use():
    code = ("import sys, tisim\nassert 'taichi' not in sys.modules\nassert callable(tisim.solve_kernel)\n"
            "assert 'taichi' in sys.modules and tisim.core.backend.runtime() is None\n"
            "assert tisim.loop.step is sys.modules['tisim.loop.step']\n"
            "try:\n tisim.no_such_name\nexcept AttributeError:\n pass\nelse:\n raise SystemExit('no error')\n"
            "assert {'simulate', 'families', 'init'} <= set(dir(tisim))")
    done = subprocess.run([sys.executable, "-c", code], capture_output=True, text=True, timeout=300,
                          env={**os.environ, "PYTHONPATH": str(ROOT)})
    assert done.returncode == 0, done.stderr[-2000:]


def test_the_offline_cache_is_on_in_tisims_own_folder(monkeypatch, tmp_path):
    import taichi as ti

    tisim.init(arch="cpu")
    config = ti.lang.impl.current_cfg()
    assert config.offline_cache and config.offline_cache_file_path == compiling.cache_directory()
    monkeypatch.delenv("TI_OFFLINE_CACHE_FILE_PATH", raising=False)
    monkeypatch.setenv("XDG_CACHE_HOME", str(tmp_path))
    assert compiling.cache_directory() == str(tmp_path / "tisim" / "taichi")
    monkeypatch.setenv("TI_OFFLINE_CACHE_FILE_PATH", str(tmp_path / "mine"))
    assert compiling.cache_directory() == str(tmp_path / "mine")


def test_tisims_cache_folder_holds_a_gibibyte_unless_the_environment_chooses(reinit, monkeypatch, tmp_path):
    """Taichi's 100 MB cap, past which it deletes the least recently used quarter at exit, holds about 200
    compiled kernels: tisim's own folder gets 1 GiB; a folder or cap the environment names is Taichi's.
    (``reinit`` first: its restore runs after the environment's, in the suite's own cache folder.)"""
    import taichi as ti

    monkeypatch.delenv("TI_OFFLINE_CACHE_FILE_PATH", raising=False)
    monkeypatch.delenv("TI_OFFLINE_CACHE_MAX_SIZE_OF_FILES", raising=False)
    monkeypatch.setenv("XDG_CACHE_HOME", str(tmp_path))
    assert compiling.CACHE_MAX_BYTES == 2**30
    assert compiling.cache_settings() == {"offline_cache_file_path": str(tmp_path / "tisim" / "taichi"),
                                          "offline_cache_max_size_of_files": 2**30}
    reinit(arch="cpu")
    config = ti.lang.impl.current_cfg()
    assert (config.offline_cache_file_path, config.offline_cache_max_size_of_files) == \
        (str(tmp_path / "tisim" / "taichi"), 2**30)
    monkeypatch.setenv("TI_OFFLINE_CACHE_MAX_SIZE_OF_FILES", "5000000")  # the user's cap: Taichi reads it
    assert compiling.cache_settings() == {"offline_cache_file_path": str(tmp_path / "tisim" / "taichi")}
    reinit(arch="cpu")
    assert ti.lang.impl.current_cfg().offline_cache_max_size_of_files == 5000000
    monkeypatch.setenv("TI_OFFLINE_CACHE_FILE_PATH", str(tmp_path / "mine"))  # the user's folder: Taichi's
    assert compiling.cache_settings() == {}
    reinit(arch="cpu")
    config = ti.lang.impl.current_cfg()
    assert (config.offline_cache_file_path, config.offline_cache_max_size_of_files) == (str(tmp_path / "mine"), 5000000)


def test_a_run_reports_its_compiling_apart_and_a_repeat_compiles_nothing():
    tisim.init(arch="cpu")
    scenario = {"grid": {"nx": 31, "dt": 1e-4, "t_end": 0.01}, "kernel": {"scheme": "seed"}}
    runs = [tisim.simulate(scenario, output={"log_every": 10}) for _ in range(2)]
    for run in runs:
        assert run.summary["compile_s"] >= 0 and run.summary["wall_s"] >= 0
        assert run.summary["plant_steps_per_s"] == pytest.approx(run.summary["steps"] / run.summary["wall_s"])
    assert runs[1].summary["compile_s"] == 0.0  # the chunk kernel of this process already
    np.testing.assert_array_equal(runs[0].logs.final_u, runs[1].logs.final_u)


def test_the_front_end_memo_changes_no_bit(tmp_path):
    """Taichi's front end with and without tisim's memo (TISIM_TAICHI_FRONT_END_CACHE=0), each in a fresh
    process with its own empty offline cache: the same summary figures, bit for bit."""
    finals = []
    for flag in ("1", "0"):
        env = {**os.environ, "PYTHONPATH": str(ROOT), "TISIM_ARCH": "cpu", "TISIM_TAICHI_FRONT_END_CACHE": flag,
               "TI_OFFLINE_CACHE_FILE_PATH": str(tmp_path / f"cache{flag}")}
        code = ("import json, sys, tisim\nfrom tisim.core import compiling\nr = tisim.simulate('seed', grid={'t_end':"
                " 0.002})\nprint(json.dumps([compiling.front_end_cached(), r.summary['final_u_l2'],"
                " r.logs.final_u.tolist(), r.logs.scalars.tolist()]))")
        done = subprocess.run([sys.executable, "-c", code], capture_output=True, text=True, timeout=600, env=env,
                              cwd=tmp_path)
        assert done.returncode == 0, done.stderr[-2000:]
        finals.append(json.loads(done.stdout.strip().splitlines()[-1]))
    assert finals[0][0] is True and finals[1][0] is False
    assert finals[0][1:] == finals[1][1:]
