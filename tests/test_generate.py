"""Dataset generation: determinism, resume after a kill, metadata, refusals, readers."""

import json
import os
import signal
import subprocess
import sys
import time
from pathlib import Path

import numpy as np
import pytest

import tisim
from tisim.data.chunks import _record_digest
from tisim.data.generate import generate, resolve_recipe
from tisim.data.store import DatasetError, KernelStore, pack_triangle, unpack_triangle
from tisim.data.torch_dataset import KernelTorchDataset
from tisim.loop.scenario import ScenarioError
from tisim.testing import reference

TINY = {
    "grid": {"nx": 21, "dt": 1e-4, "t_end": 0.02},
    "plant": {"lambda": {"family": "chebyshev", "amplitude": 25.0, "offset": 25.0}, "plants": 7,
              "g_range": [8.5, 9.5], "seed": 3},
    "dataset": {"sample_every": 20, "batch_plants": 2, "chunk_rows": 16},
}


def _files(path: Path) -> dict:
    return {str(f.relative_to(path)): f.read_bytes() for f in sorted(path.rglob("*")) if f.is_file()}


def test_deterministic_and_batch_independent(tmp_path):
    a = generate(TINY, tmp_path / "a.zarr")
    generate(TINY, tmp_path / "b.zarr")
    assert a.rows == 7 * 10 and a.batches == 4
    assert _files(tmp_path / "a.zarr") == _files(tmp_path / "b.zarr")
    other = {**TINY, "dataset": {**TINY["dataset"], "batch_plants": 3}}
    generate(other, tmp_path / "c.zarr")
    first, third = KernelStore(tmp_path / "a.zarr"), KernelStore(tmp_path / "c.zarr")
    np.testing.assert_array_equal(first.lambda_hat(), third.lambda_hat())
    np.testing.assert_array_equal(first.kernels_packed(), third.kernels_packed())
    # a chunk's bytes depend on its rows alone, not on who encoded it or where the batches ended
    assert _data_files(tmp_path / "a.zarr") == _data_files(tmp_path / "c.zarr")


def _data_files(path: Path) -> dict:
    """The store's files less the two that name the plan (the recipe in zarr.json, the batch ends)."""
    files = _files(path)
    del files["commit.json"], files["zarr.json"]
    return files


def test_aligned_batches_leave_the_writer_no_chunk_to_encode(tmp_path, monkeypatch):
    """With batches of whole chunks (2 plants x 10 rows = 20 rows a chunk) the tasks encode every chunk
    and the writer only the last, partial one; the bytes are those of a misaligned plan."""
    from tisim.data import store as store_module

    encoded_in_commit, commit = [], store_module.KernelStore.commit

    def counting_commit(self, runs):
        real = store_module.ChunkLayout.encode
        monkeypatch.setattr(store_module.ChunkLayout, "encode",
                            lambda layout, name, rows: encoded_in_commit.append((name, len(rows))) or real(layout, name, rows))
        try:
            return commit(self, runs)
        finally:
            monkeypatch.setattr(store_module.ChunkLayout, "encode", real)

    monkeypatch.setattr(store_module.KernelStore, "commit", counting_commit)
    aligned = {**TINY, "dataset": {**TINY["dataset"], "chunk_rows": 20}}
    report = generate(aligned, tmp_path / "aligned.zarr")
    assert report.batches == 4 and report.rows == 70
    assert sorted(encoded_in_commit) == sorted((name, 10) for name in ("lambda_hat", "kernel_tri", "lambda_true",
                                                                        "plant_id", "time"))
    encoded_in_commit.clear()
    monkeypatch.undo()
    generate({**aligned, "dataset": {**aligned["dataset"], "batch_plants": 3}}, tmp_path / "misaligned.zarr")
    assert _data_files(tmp_path / "aligned.zarr") == _data_files(tmp_path / "misaligned.zarr")


def test_stored_kernels_and_metadata(tmp_path):
    generate(TINY, tmp_path / "d.zarr")
    store = KernelStore(tmp_path / "d.zarr")
    lambda_hat = store.lambda_hat()
    independent = reference.kernel_numpy(lambda_hat, "second_order")  # numpy's row sweep, not the Taichi solver
    kernels = store.kernels()
    assert np.abs(kernels - independent).max() <= 1e-13 * np.abs(independent).max()
    assert np.all(np.triu(kernels, 1) == 0)
    assert store.attrs["recipe"] == resolve_recipe(TINY)
    assert store.attrs["seed"] == 3 and store.attrs["scheme"] == "second_order"
    assert store.attrs["tisim_version"] == tisim.__version__
    ids, times = store.plant_ids(), store.times()
    assert ids.tolist() == [p for p in range(7) for _ in range(10)]
    np.testing.assert_allclose(times[:10], np.arange(10) * 20 * 1e-4)
    # lambda_hat(0) = 25 and the true lambda is the plant's chebyshev profile
    np.testing.assert_array_equal(lambda_hat[0], np.full(21, 25.0))
    g0 = tisim.families.uniform(np.random.default_rng([3, 0]), 8.5, 9.5, 1)[0]
    np.testing.assert_allclose(store.lambda_true([0])[0], tisim.families.chebyshev(21, g0))


def test_torch_dataset(tmp_path):
    torch = pytest.importorskip("torch")
    generate(TINY, tmp_path / "e.zarr")
    store = KernelStore(tmp_path / "e.zarr")
    data = KernelTorchDataset(store, np.arange(5, 40))
    assert len(data) == 35
    lam, k = data[3]
    assert lam.shape == (21,) and k.shape == (21, 21) and lam.dtype == torch.float32
    np.testing.assert_allclose(k.numpy(), store.kernels([8])[0].astype(np.float32))
    loader = torch.utils.data.DataLoader(data, batch_size=8, shuffle=False)
    batch_lam, batch_k = next(iter(loader))
    assert batch_lam.shape == (8, 21) and batch_k.shape == (8, 21, 21)
    all_lam, all_k = data.load()
    np.testing.assert_allclose(all_lam[3].numpy(), lam.numpy())


def test_pack_roundtrip():
    k = np.tril(np.random.default_rng(0).normal(size=(3, 6, 6)))
    np.testing.assert_array_equal(unpack_triangle(pack_triangle(k), 6), k)


def test_recipe_mismatch_and_corruption_refused(tmp_path):
    path = tmp_path / "f.zarr"
    generate(TINY, path)
    with pytest.raises(DatasetError, match="different recipe"):
        generate({**TINY, "plant": {**TINY["plant"], "seed": 4}}, path)
    with pytest.raises(DatasetError, match="not a tisim dataset"):
        KernelStore(tmp_path)
    commit = (path / "commit.json").read_text()
    (path / "commit.json").write_text("{not json")
    with pytest.raises(DatasetError, match="damaged"):
        KernelStore(path)
    (path / "commit.json").write_text(commit)
    chunk = next(p for p in (path / "kernel_tri").rglob("*") if p.is_file() and p.name != "zarr.json")
    chunk.write_bytes(b"garbage")
    store = KernelStore(path)
    with pytest.raises(DatasetError, match=r"kernel_tri rows \d+-\d+: chunk missing or damaged"):
        store.kernels()
    record = json.loads(commit)
    digests = {name: d + ["0" * 32] * (-(-999 // 16) - len(d)) for name, d in record["digests"].items()}
    edited = {**record, "rows": 999, "batch_rows": [*record["batch_rows"][:-1], 999], "digests": digests}
    (path / "commit.json").write_text(json.dumps(edited))
    with pytest.raises(DatasetError, match="does not match its own digest"):  # an edit by hand
        KernelStore(path)
    (path / "commit.json").write_text(json.dumps({**edited, "record_digest": _record_digest(edited)}))
    with pytest.raises(DatasetError, match="committed"):  # a consistent record, but the arrays are shorter
        KernelStore(path)


def test_bad_recipes_refused():
    with pytest.raises(ScenarioError, match="dataset.bogus"):
        resolve_recipe({"dataset": {"bogus": 1}})
    with pytest.raises(ScenarioError, match="samples_per_plant"):
        resolve_recipe({**TINY, "dataset": {"samples_per_plant": 10**6}})
    with pytest.raises(ScenarioError, match="kernel.source"):
        resolve_recipe({"kernel": {"source": "frozen"}})


def test_resume_after_kill_gives_the_same_bytes(tmp_path):
    recipe = tmp_path / "long.toml"
    recipe.write_text(
        "[grid]\nnx = 41\ndt = 1e-4\nt_end = 0.6\n"
        '[plant]\nlambda = { family = "chebyshev", amplitude = 25.0, offset = 25.0 }\nplants = 24\n'
        "g_range = [8.5, 9.5]\nseed = 5\n[dataset]\nsample_every = 600\nbatch_plants = 2\nchunk_rows = 8\n"
    )
    command = [sys.executable, "-m", "tisim.cli", "generate", str(recipe), "--out", str(tmp_path / "killed.zarr")]
    env = {**os.environ, "TISIM_ARCH": "cpu"}
    process = subprocess.Popen(command, env=env, stdout=subprocess.DEVNULL, stderr=subprocess.DEVNULL)
    commit = tmp_path / "killed.zarr" / "commit.json"
    deadline = time.time() + 120
    while time.time() < deadline:
        if commit.exists():
            try:
                if json.loads(commit.read_text())["batches"] >= 2:
                    break
            except (json.JSONDecodeError, KeyError):
                pass
        time.sleep(0.005)
    process.send_signal(signal.SIGKILL)
    process.wait()
    interrupted = json.loads(commit.read_text())["batches"]
    assert 2 <= interrupted < 12, f"the kill came at batch {interrupted}; the test needs it mid-run"
    subprocess.run(command, env=env, check=True, capture_output=True)
    generate(recipe, tmp_path / "whole.zarr")
    assert _files(tmp_path / "killed.zarr") == _files(tmp_path / "whole.zarr")


def _folder_bytes(path: Path) -> int:
    return sum(f.stat().st_size for f in path.rglob("*") if f.is_file())


def test_float32_kernels_store_at_most_half_the_kernel_bytes(tmp_path):
    generate(TINY, tmp_path / "f8.zarr")
    generate({**TINY, "dataset": {**TINY["dataset"], "kernel_dtype": "float32"}}, tmp_path / "f4.zarr")
    store = KernelStore(tmp_path / "f4.zarr")
    assert store.kernels_packed().dtype == np.float32
    wide = KernelStore(tmp_path / "f8.zarr").kernels_packed()
    np.testing.assert_array_equal(store.kernels_packed(), wide.astype(np.float32))  # the float64 kernels, rounded
    # half the raw bytes, and the rounding drops the low mantissa bits that compress worst
    assert _folder_bytes(tmp_path / "f4.zarr" / "kernel_tri") <= 0.5 * _folder_bytes(tmp_path / "f8.zarr" / "kernel_tri")
    np.testing.assert_array_equal(store.lambda_hat(), KernelStore(tmp_path / "f8.zarr").lambda_hat())
    with pytest.raises(ScenarioError, match="kernel_dtype"):
        resolve_recipe({**TINY, "dataset": {"kernel_dtype": "float16"}})


def test_every_codec_reads_back_the_same_rows(tmp_path):
    from tisim.data.store import CODECS

    stores = {}
    for codec in CODECS:
        generate({**TINY, "dataset": {**TINY["dataset"], "codec": codec}}, tmp_path / f"{codec}.zarr")
        stores[codec] = KernelStore(tmp_path / f"{codec}.zarr")
        assert json.loads((tmp_path / f"{codec}.zarr" / "kernel_tri" / "zarr.json").read_text())["codecs"][1][
            "configuration"]["cname"] == CODECS[codec][0]
    first = stores["lz4"]
    for store in stores.values():
        np.testing.assert_array_equal(store.kernels_packed(), first.kernels_packed())
        np.testing.assert_array_equal(store.plant_ids(), first.plant_ids())
    with pytest.raises(ScenarioError, match="dataset.codec"):
        resolve_recipe({**TINY, "dataset": {"codec": "gzip"}})


_KILLED_IN_COMMIT = """
import json, os, sys
calls, limit, real = [0], int(sys.argv[3]), os.replace
def replace(source, target):  # every file the writer replaces (chunks, zarr.json, commit.json) goes here
    calls[0] += 1
    if calls[0] == limit:
        os._exit(9)  # the writer dies mid-commit, a temporary file written and not renamed
    real(source, target)
os.replace = replace
from tisim.data.generate import generate
generate(json.loads(sys.argv[1]), sys.argv[2])
"""


@pytest.mark.parametrize("kill_at", [33, 43, 46, 53])  # see the order: chunks, zarr.json, commit.json
def test_a_writer_killed_mid_commit_loses_nothing(tmp_path, kill_at):
    """Killed between the chunk files of a commit (one of them rewriting the chunk the committed rows
    share), or between them and commit.json: the same command continues to the bytes of a whole run."""
    out = tmp_path / "killed.zarr"
    child = subprocess.run([sys.executable, "-c", _KILLED_IN_COMMIT, json.dumps(TINY), str(out), str(kill_at)],
                           env={**os.environ, "TISIM_ARCH": "cpu"}, capture_output=True, text=True)
    assert child.returncode == 9, child.stderr[-2000:]
    interrupted = json.loads((out / "commit.json").read_text())["batches"]
    assert 1 <= interrupted < 4, f"the kill came after batch {interrupted}; the test needs it mid-run"
    if kill_at in (33, 53):
        assert list(out.rglob("*.partial")), "the kill should leave a temporary chunk file"
    report = generate(TINY, out)
    assert report.new_batches == 4 - interrupted
    generate(TINY, tmp_path / "whole.zarr")
    assert not list(out.rglob("*.partial"))
    assert _files(out) == _files(tmp_path / "whole.zarr")


def test_the_writers_chunks_are_the_bytes_zarr_itself_writes(tmp_path):
    """The writer encodes chunks itself (in the workers): each file must be what zarr writes for the
    same rows with the same codecs, the last, partial chunk padded as zarr pads it."""
    import zarr

    generate(TINY, tmp_path / "ours.zarr")
    ours = zarr.open_group(str(tmp_path / "ours.zarr"), mode="r")
    theirs = zarr.open_group(str(tmp_path / "zarr.zarr"), mode="w")
    for name in ("lambda_hat", "kernel_tri", "lambda_true", "plant_id", "time"):
        array = ours[name]
        copy = theirs.create_array(name, shape=array.shape, chunks=array.chunks, dtype=array.dtype,
                                   compressors=array.compressors, fill_value=0)
        copy[...] = array[...]
        files = {str(f.relative_to(tmp_path / "ours.zarr" / name)): f.read_bytes()
                 for f in (tmp_path / "ours.zarr" / name).rglob("*") if f.is_file() and f.name != "zarr.json"}
        assert len(files) == -(-70 // 16)
        for key, data in files.items():
            assert (tmp_path / "zarr.zarr" / name / key).read_bytes() == data, f"{name}/{key}"


def test_the_schema_offers_exactly_the_stores_codecs():
    from tisim.core.options import DATASET
    from tisim.data.chunks import CODECS

    assert set(DATASET["dataset.codec"].choices) == set(CODECS)


def test_seed_varied_parts_run_their_own_loops(tmp_path):
    """The main job's recipe: each part's loop setting reaches its plants.  Early on lambda_hat moves
    at a rate proportional to the adaptation gain (the update law is linear in it, and u hardly
    depends on the plant yet).  u0 hardly matters this early: the update is normalised by
    1 + ||w_hat||^2, so a larger u0 moves it only once ||w_hat|| is of order 1, late in the run."""
    store = KernelStore(generate("seed-varied", tmp_path / "v.zarr", plants=5,
                                 overrides={"grid": {"t_end": 0.002},
                                            "dataset": {"sample_every": 50, "early_until": 0.001, "early_every": 10}}).path)
    ids, times = store.plant_ids(), store.times()
    last = times == times.max()
    moved = {int(p): float(np.abs(store.lambda_hat(np.flatnonzero(last & (ids == p)))[0] - 25.0).mean())
             for p in np.unique(ids)}
    # plant ids in part order: the seed's loop (2 plants at this scale), gain 35, gain 70, u0 14, u0 28
    assert sorted(moved) == [0, 1, 2, 3, 4, 5]
    assert moved[3] / moved[2] == pytest.approx(2.0, rel=0.05)
    for plant in (0, 1, 4, 5):  # gain 50
        assert moved[plant] / moved[2] == pytest.approx(50 / 35, rel=0.05)
    assert [part["plant"]["u0"] for part in resolve_recipe("seed-varied")["parts"]] == [20.0, 20.0, 20.0, 14.0, 28.0]
