"""Environment faults by name (issue 30, kind 4): a virtual-memory limit, a thread limit and a missing
HOME each end in one ``Error:`` line that says what to do (or, for HOME, just work), never an internal
error or an abort."""

import os
import subprocess
import sys
import textwrap

import pytest

from tisim.errors import describe, one_line

LIMITED = textwrap.dedent("""
    import resource, sys
    resource.setrlimit(resource.RLIMIT_AS, (int(sys.argv[1]), resource.RLIM_INFINITY))
    from tisim.cli import main
    sys.argv = ["tisim", *sys.argv[2:]]
    main()
""")


@pytest.mark.parametrize("command", [["kernel", "seed"], ["simulate", "seed", "--set", "grid.t_end=1e-4", "--out",
                                                            "{tmp}/o"]])
def test_a_virtual_memory_limit_is_said_with_its_remedy(tmp_path, command):
    args = [part.format(tmp=tmp_path) for part in command]
    done = subprocess.run([sys.executable, "-c", LIMITED, str(1_500_000 * 1024), *args], capture_output=True, text=True,
                          timeout=300, env={**os.environ, "TISIM_ARCH": "cpu"})
    errors = [line for line in done.stderr.splitlines() if line.startswith("Error:")]
    assert done.returncode == 1 and len(errors) == 1, done.stderr[-2000:]
    assert "ulimit -v" in errors[0] and "internal error" not in errors[0] and "address space" in errors[0]


@pytest.mark.parametrize("message", [
    "[taichi/system/threading.cpp:spawn@30] Failed to spawn thread: Resource temporarily unavailable",
    "can't start new thread", "pthread_create failed: Resource temporarily unavailable",
])
def test_a_thread_limit_is_an_environment_fault_not_a_bug(message):
    line = one_line(RuntimeError(message), "simulate")
    assert line == describe(RuntimeError(message), "simulate")
    assert "could not start a thread" in line and "ulimit -u" in line and "internal error" not in line


def test_an_address_space_message_from_any_library_is_named(monkeypatch):
    line = one_line(RuntimeError("[host_memory_pool.cpp:allocate_raw_memory@62] Virtual memory allocation"
                                 " (1073741824 B) failed."), "kernel")
    assert line.startswith("the process could not reserve address space of 1 GiB") and "ulimit -v" in line
    assert describe(RuntimeError("a bug of ours"), "kernel") is None


@pytest.mark.parametrize("home", [None, ""])
def test_without_home_the_commands_run(tmp_path, home):
    env = {key: value for key, value in os.environ.items() if key not in ("HOME", "XDG_CACHE_HOME")}
    if home is not None:
        env["HOME"] = home
    done = subprocess.run([sys.executable, "-m", "tisim.cli", "kernel", "seed"], capture_output=True, text=True,
                          timeout=300, env={**env, "TISIM_ARCH": "cpu"}, cwd=tmp_path)
    assert done.returncode == 0 and "terminate called" not in done.stderr, done.stderr[-2000:]
    assert '"k_1_1"' in done.stdout or "k_1_y" in done.stdout
