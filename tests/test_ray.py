"""Generation and sweeps on Ray: the same store bytes and the same per-plant figures as the local runs,
through a worker killed mid-task, a driver killed mid-run, and a real cluster process.

One Ray at a time (the machine has 2 cores): a local Ray in this process for the first class,
then a `ray start --head` process for the second, stopped by signalling that process's group.
"""

import json
import os
import signal
import socket
import subprocess
import sys
import time
from pathlib import Path

import numpy as np
import pytest

pytest.importorskip("ray")

from click.testing import CliRunner  # noqa: E402

from tisim.cli import main  # noqa: E402
from tisim.data.generate import generate  # noqa: E402
from tisim.distributed.ray_backend import RayExecutor, connect, split_plants  # noqa: E402

TINY = {
    "grid": {"nx": 21, "dt": 1e-4, "t_end": 0.02},
    "plant": {"lambda": {"family": "chebyshev", "amplitude": 25.0, "offset": 25.0}, "plants": 7,
              "g_range": [8.5, 9.5], "seed": 3},
    "dataset": {"sample_every": 20, "batch_plants": 3, "chunk_rows": 16},
}
BIN = Path(sys.executable).parent
ENV = {**os.environ, "TISIM_ARCH": "cpu"}


def _files(path: Path) -> dict:
    return {str(f.relative_to(path)): f.read_bytes() for f in sorted(path.rglob("*")) if f.is_file()}


def _free_port() -> int:
    with socket.socket() as s:
        s.bind(("127.0.0.1", 0))
        return s.getsockname()[1]


def test_ray_is_not_imported_until_asked_for():
    code = ("import sys, tisim, tisim.cli, tisim.data.generate, tisim.experiments.sweep, tisim.distributed.ray_backend;"
            " assert 'ray' not in sys.modules, 'ray imported'")
    subprocess.run([sys.executable, "-c", code], check=True, env=ENV)


def test_one_line_errors_without_ray_or_cluster(tmp_path, monkeypatch):
    port = _free_port()  # nothing listens there
    result = CliRunner().invoke(main, ["generate", "seed", "--out", str(tmp_path / "u.zarr"), "--ray", f"127.0.0.1:{port}"])
    assert result.exit_code == 1
    assert result.output.strip().splitlines()[-1].startswith(f"Error: cannot reach the Ray cluster at 127.0.0.1:{port} (")
    monkeypatch.setitem(sys.modules, "ray", None)  # import ray fails as where it is not installed
    result = CliRunner().invoke(main, ["experiment", "sweep", "--model", str(tmp_path), "--ray", "--out",
                                       str(tmp_path / "s")])
    assert result.output.strip().splitlines()[-1] == \
        "Error: --ray needs Ray; install the distributed extra: pip install 'tisim[distributed]'"


def test_shards_are_contiguous_and_never_one_plant_alone():
    shards = split_plants(np.arange(10, 17), 4)
    assert [s.tolist() for s in shards] == [[10, 11, 12], [13, 14], [15, 16]]
    assert [len(s) for s in split_plants(np.arange(3), 2)] == [3]
    assert [len(s) for s in split_plants(np.arange(1), 2)] == [1]
    # aligned: every shard but the last a multiple of align plants (whole store chunks), none of one plant
    assert [len(s) for s in split_plants(np.arange(200), 2, align=10)] == [100, 100]
    assert [len(s) for s in split_plants(np.arange(35), 4, align=10)] == [10, 10, 10, 5]
    assert [len(s) for s in split_plants(np.arange(21), 3, align=10)] == [10, 11]
    assert [len(s) for s in split_plants(np.arange(7), 4, align=10)] == [7]
    assert np.concatenate(split_plants(np.arange(35), 4, align=10)).tolist() == list(range(35))


@pytest.fixture(scope="class")
def local_ray():
    """ray.init(num_cpus=2, include_dashboard=False, log_to_driver=False) for the class, shut down after it."""
    with connect("local", num_cpus=2) as ray:
        yield ray
    assert not ray.is_initialized()


@pytest.fixture(scope="module")
def tiny_model(tmp_path_factory):
    from tisim.neural.training import train

    root = tmp_path_factory.mktemp("model")
    recipe = {**TINY, "grid": {**TINY["grid"], "t_end": 0.05}, "plant": {**TINY["plant"], "plants": 10},
              "dataset": {"sample_every": 10, "batch_plants": 10, "chunk_rows": 64}}
    generate(recipe, root / "tiny.zarr")
    train(root / "tiny.zarr", "tiny", root / "model", epochs=4, seed=0)
    return root / "model"


@pytest.mark.usefixtures("local_ray")
class TestLocalRay:
    def test_store_is_byte_identical_to_the_local_one(self, tmp_path):
        generate(TINY, tmp_path / "local.zarr")
        report = generate(TINY, tmp_path / "ray.zarr", executor=RayExecutor(arch="cpu", task_plants=2))
        assert report.rows == 70 and report.batches == 3 and report.commit_s > 0
        assert _files(tmp_path / "ray.zarr") == _files(tmp_path / "local.zarr")
        assert not (tmp_path / "ray.zarr" / "writer.lock").exists()

    def test_a_worker_killed_mid_task_is_retried_and_the_store_unaffected(self, tmp_path, monkeypatch):
        marker = tmp_path / "killed-once"
        monkeypatch.setenv("TISIM_TEST_KILL_ONCE", str(marker))
        generate(TINY, tmp_path / "ray.zarr", executor=RayExecutor(arch="cpu"))
        assert marker.exists(), "no worker was killed"
        monkeypatch.delenv("TISIM_TEST_KILL_ONCE")
        generate(TINY, tmp_path / "local.zarr")
        assert _files(tmp_path / "ray.zarr") == _files(tmp_path / "local.zarr")

    def test_a_task_error_reaches_the_driver_as_itself(self):
        from tisim.data.batches import run_batch

        with pytest.raises(KeyError, match="dataset"):  # raised in the worker, not retried
            list(RayExecutor(arch="cpu").map(run_batch, {}, [np.arange(2)]))

    def test_sweep_gives_the_same_table_figures_and_recordings(self, tiny_model, tmp_path):
        from tisim.experiments.sweep import run_sweep

        args = {"plants": 8, "t_end": 0.005, "neural_update_every": 5, "log": lambda m: None}
        local = run_sweep(tiny_model, tmp_path / "local", **args)
        ray = run_sweep(tiny_model, tmp_path / "ray", executor=RayExecutor(arch="cpu", task_plants=2), **args)

        def figures(report):
            return {k: {f: v for f, v in e.items() if f not in ("wall_s", "plant_steps_per_s")}
                    for k, e in report["results"].items()}

        assert figures(ray) == figures(local) and len(local["results"]) == 6
        for name in sorted(p.name for p in (tmp_path / "local").glob("plants-*.npz")):
            a, b = np.load(tmp_path / "local" / name), np.load(tmp_path / "ray" / name)
            assert len(a["plant"]) == 4
            for key in a.files:  # per-plant final norms (and the rest) bit for bit
                np.testing.assert_array_equal(a[key], b[key], err_msg=f"{name}: {key}")

        def table(folder):
            return [line.rsplit("|", 2)[0] for line in (folder / "report.md").read_text().splitlines()]  # less wall s

        assert table(tmp_path / "ray") == table(tmp_path / "local")
        for family in ("chebyshev", "random_smooth"):
            name = f"sweep-{family}-worst.rrd"
            compare = subprocess.run([str(BIN / "rerun"), "rrd", "compare", "--unordered", str(tmp_path / "local" / name),
                                      str(tmp_path / "ray" / name)], capture_output=True, text=True)
            assert compare.returncode == 0, compare.stdout[-2000:] + compare.stderr[-2000:]


LONG = ("[grid]\nnx = 41\ndt = 1e-4\nt_end = 0.6\n"
        '[plant]\nlambda = { family = "chebyshev", amplitude = 25.0, offset = 25.0 }\nplants = 24\n'
        "g_range = [8.5, 9.5]\nseed = 5\n[dataset]\nsample_every = 600\nbatch_plants = 2\nchunk_rows = 8\n")


@pytest.fixture(scope="class")
def cluster():
    """A Ray head node as its own process (group), as on a cluster; stopped by signalling that group."""
    port = _free_port()
    head = subprocess.Popen([str(BIN / "ray"), "start", "--head", "--block", "--num-cpus", "2", "--port", str(port),
                             "--include-dashboard=false", "--disable-usage-stats", "--node-ip-address=127.0.0.1"],
                            stdout=subprocess.DEVNULL, stderr=subprocess.DEVNULL, start_new_session=True, env=ENV)
    try:
        deadline = time.time() + 60
        while True:
            try:
                socket.create_connection(("127.0.0.1", port), timeout=1).close()
                break
            except OSError:
                assert head.poll() is None and time.time() < deadline, "ray start --head did not come up"
                time.sleep(0.2)
        yield f"127.0.0.1:{port}"
    finally:
        head.send_signal(signal.SIGTERM)  # `ray start --block` stops the node's processes
        try:
            head.wait(30)
        except subprocess.TimeoutExpired:
            pass
        try:
            os.killpg(head.pid, signal.SIGKILL)  # whatever of that group is left; no other Ray is touched
        except ProcessLookupError:
            pass
        head.wait()


class TestCluster:
    def test_generate_on_a_running_cluster(self, cluster, tmp_path):
        command = [str(BIN / "tisim"), "generate", "seed", "--plants", "4", "--set", "grid.nx=21", "--set",
                   "grid.t_end=0.01", "--set", "dataset.batch_plants=2", "--set", "dataset.chunk_rows=16"]
        ran = subprocess.run(command + ["--out", str(tmp_path / "ray.zarr"), "--ray", cluster], env=ENV,
                             capture_output=True, text=True)
        assert ran.returncode == 0, ran.stderr
        assert f"ray: 2 worker(s) at {cluster}" in ran.stderr
        generate("seed", tmp_path / "local.zarr", plants=4, overrides={
            "grid": {"nx": 21, "t_end": 0.01}, "dataset": {"batch_plants": 2, "chunk_rows": 16}})
        assert _files(tmp_path / "ray.zarr") == _files(tmp_path / "local.zarr")

    def test_a_killed_driver_is_resumed_by_the_same_command(self, cluster, tmp_path):
        recipe = tmp_path / "long.toml"
        recipe.write_text(LONG)
        command = [str(BIN / "tisim"), "generate", str(recipe), "--out", str(tmp_path / "killed.zarr"), "--ray", cluster]
        driver = subprocess.Popen(command, env=ENV, stdout=subprocess.DEVNULL, stderr=subprocess.DEVNULL)
        commit = tmp_path / "killed.zarr" / "commit.json"
        deadline = time.time() + 120
        while time.time() < deadline and driver.poll() is None:
            try:
                if json.loads(commit.read_text())["batches"] >= 1:
                    break
            except (OSError, ValueError, KeyError):
                pass
            time.sleep(0.005)
        driver.send_signal(signal.SIGKILL)
        driver.wait()
        interrupted = json.loads(commit.read_text())["batches"]
        assert 1 <= interrupted < 12, f"the kill came at batch {interrupted}; the test needs it mid-run"
        assert json.loads((tmp_path / "killed.zarr" / "writer.lock").read_text())["pid"] == driver.pid  # the driver's
        again = subprocess.run(command, env=ENV, capture_output=True, text=True)
        assert again.returncode == 0, again.stderr
        assert f"(12 batches, {12 - interrupted} new)" in again.stdout
        generate(recipe, tmp_path / "whole.zarr")
        assert _files(tmp_path / "killed.zarr") == _files(tmp_path / "whole.zarr")
