"""Nothing silent, nothing lost (issue 10, data and model files): damaged stores and model files
refused, one writer per store, sizes refused before any work, non-finite rows never written."""

import hashlib
import json
import os
import signal
import subprocess
import sys
from pathlib import Path

import numpy as np
import pytest

from tisim.core.files import LockError
from tisim.data.generate import generate
from tisim.data.store import FORMAT, DatasetError, KernelStore, triangle_size
from tisim.errors import SizeError, TisimError

TINY = {
    "grid": {"nx": 21, "dt": 1e-4, "t_end": 0.02},
    "plant": {"lambda": {"family": "chebyshev", "amplitude": 25.0, "offset": 25.0}, "plants": 7,
              "g_range": [8.5, 9.5], "seed": 3},
    "dataset": {"sample_every": 20, "batch_plants": 2, "chunk_rows": 16},
}
ENV = {**os.environ, "TISIM_ARCH": "cpu"}


def _files(path: Path) -> dict:
    return {str(f.relative_to(path)): f.read_bytes() for f in sorted(path.rglob("*")) if f.is_file()}


@pytest.fixture(scope="module")
def tiny_store(tmp_path_factory):
    path = tmp_path_factory.mktemp("integrity") / "tiny.zarr"
    generate(TINY, path)
    return path


@pytest.fixture
def store_copy(tiny_store, tmp_path):
    import shutil

    return Path(shutil.copytree(tiny_store, tmp_path / "copy.zarr"))


def test_errors_are_tisim_errors():
    from tisim.neural.operator import OperatorError

    assert issubclass(DatasetError, TisimError) and issubclass(OperatorError, TisimError)
    assert issubclass(LockError, TisimError) and issubclass(SizeError, TisimError)


def test_a_deleted_chunk_is_refused_on_read_and_by_generate(store_copy):
    assert KernelStore(store_copy).rows == 70
    (store_copy / "kernel_tri" / "c" / "1" / "0").unlink()  # rows 16-31 would read back as zeros
    store = KernelStore(store_copy)
    message = r"copy.zarr: kernel_tri rows 16-31: chunk missing or damaged \(chunk file kernel_tri/c/1/0 missing\)"
    with pytest.raises(DatasetError, match=message):
        store.kernels()
    with pytest.raises(DatasetError, match=message):
        store.kernels_packed([3, 20])
    np.testing.assert_array_equal(store.kernels_packed([3, 40]).shape, (2, triangle_size(21)))  # others read
    with pytest.raises(DatasetError, match=message):
        store.verify()
    with pytest.raises(DatasetError, match=message):  # not called complete ("0 new")
        generate(TINY, store_copy)
    assert not (store_copy / "writer.lock").exists()


def _flip_until_silent(chunk: Path, read) -> None:
    """Flip one byte of a compressed chunk where zarr itself decodes it without an error to other values."""
    original = chunk.read_bytes()
    before = read()
    for offset in range(len(original) // 2, len(original)):
        damaged = bytearray(original)
        damaged[offset] ^= 0x10
        chunk.write_bytes(bytes(damaged))
        try:
            if not np.array_equal(read(), before):
                return
        except Exception:
            pass
    pytest.fail("no silent byte flip found")


def test_a_flipped_byte_in_a_compressed_chunk_is_refused(store_copy):
    import zarr

    raw = zarr.open_array(str(store_copy / "lambda_hat"), mode="r")
    _flip_until_silent(store_copy / "lambda_hat" / "c" / "2" / "0", lambda: raw[32:48])  # plain zarr: wrong, no error
    with pytest.raises(DatasetError, match=r"lambda_hat rows 32-47: chunk missing or damaged \(checksum mismatch\)"):
        KernelStore(store_copy).lambda_hat([40])


def test_a_damaged_store_read_prints_no_asyncio_noise(store_copy):
    for chunk in sorted(p for p in (store_copy / "kernel_tri" / "c").rglob("*") if p.is_file())[::2]:
        chunk.write_bytes(b"garbage")
    code = ("import sys\nfrom tisim.data.store import KernelStore\ntry:\n    KernelStore(sys.argv[1]).kernels()\n"
            "except Exception as error:\n    print(f'Error: {error}', file=sys.stderr); sys.exit(1)\n")
    done = subprocess.run([sys.executable, "-c", code, str(store_copy)], env=ENV, capture_output=True, text=True)
    assert done.returncode == 1
    lines = [line for line in done.stderr.splitlines() if line.strip()]
    assert len(lines) == 1 and "kernel_tri rows 0-15: chunk missing or damaged" in lines[0], done.stderr


def test_old_format_and_damaged_commit_record_refused(store_copy):
    meta = json.loads((store_copy / "zarr.json").read_text())
    commit = json.loads((store_copy / "commit.json").read_text())
    (store_copy / "commit.json").write_text(json.dumps({**commit, "digests": {}}))
    with pytest.raises(DatasetError, match="commit.json is damaged"):
        KernelStore(store_copy)
    meta["attributes"]["format"] = "tisim-kernel-dataset/1"
    (store_copy / "zarr.json").write_text(json.dumps(meta))
    with pytest.raises(DatasetError, match="old format 'tisim-kernel-dataset/1'.*regenerate"):
        KernelStore(store_copy)
    with pytest.raises(DatasetError, match="is a file"):
        KernelStore(store_copy / "commit.json")


@pytest.mark.parametrize("edit", [{"batches": 2}, {"rows": 40}, {"batches": 2, "rows": 32, "batch_rows": [16, 32]},
                                  {"digests": "edited below"}])
def test_an_edited_commit_record_is_refused_before_anything_is_written(store_copy, edit):
    """Issue 22: "batches" set lower in a complete store's commit.json made the next generate store
    plants twice with the integrity check passing.  Every field of the record is covered."""
    commit = json.loads((store_copy / "commit.json").read_text())
    if edit.get("digests"):
        digests = {**commit["digests"], "time": [*commit["digests"]["time"][:-1], "0" * 32]}
        edit = {"digests": digests}
    (store_copy / "commit.json").write_text(json.dumps({**commit, **edit}))
    before = _files(store_copy)
    with pytest.raises(DatasetError, match=r"commit.json (does not match its own digest|is damaged)") as refused:
        generate(TINY, store_copy)
    assert "\n" not in str(refused.value)
    assert _files(store_copy) == before
    with pytest.raises(DatasetError, match="commit.json"):
        KernelStore(store_copy)


def test_a_chunk_damaged_on_its_way_from_the_worker_is_refused(tmp_path):
    """The writer checks each worker-encoded chunk's crc32 before it commits: a changed byte is refused,
    nothing is committed, and the store reads as before."""
    from tisim.data.store import encode_rows

    store = KernelStore.create(tmp_path / "s.zarr", nx=5, attrs={}, chunk_rows=4)
    batch = {"lambda_hat": np.ones((8, 5)), "kernel_tri": np.ones((8, 15)), "lambda_true": np.ones((8, 5)),
             "plant_id": np.repeat([0, 1], 4), "time": np.arange(8.0)}
    store.append_batch(batch)
    run = encode_rows(store.layout(), {**batch, "plant_id": np.repeat([2, 3], 4)}, store.rows)
    data, crc, digest = run.chunks["kernel_tri"][1]
    run.chunks["kernel_tri"][1] = (data[:-1] + bytes([data[-1] ^ 1]), crc, digest)
    with pytest.raises(DatasetError, match=r"kernel_tri chunk 3 arrived damaged from its worker \(crc32 mismatch\)"):
        store.commit([run])
    again = KernelStore(tmp_path / "s.zarr", mode="a")
    assert again.rows == 8 and again.batches == 1
    again.truncate_to_commit()
    again.verify()
    np.testing.assert_array_equal(again.plant_ids(), batch["plant_id"])


def test_non_finite_rows_are_never_written(tmp_path):
    store = KernelStore.create(tmp_path / "s.zarr", nx=5, attrs={}, chunk_rows=4)
    batch = {"lambda_hat": np.ones((6, 5)), "kernel_tri": np.ones((6, 15)), "lambda_true": np.ones((6, 5)),
             "plant_id": np.repeat([4, 5], 3), "time": np.arange(6.0)}
    store.append_batch(batch)
    bad = {**batch, "plant_id": np.repeat([6, 7], 3), "kernel_tri": np.ones((6, 15))}
    bad["kernel_tri"][4, 2] = np.nan
    with pytest.raises(DatasetError, match=r"kernel_tri of plant\(s\) 7 is not finite .* not written"):
        store.append_batch(bad)
    f32 = KernelStore.create(tmp_path / "f.zarr", nx=5, attrs={}, chunk_rows=4, kernel_dtype="float32")
    with pytest.raises(DatasetError, match=r"plant\(s\) 4, 5"):  # finite in float64, inf in the store's float32
        f32.append_batch({**batch, "kernel_tri": np.full((6, 15), 1e300)})
    again = KernelStore(tmp_path / "s.zarr")
    assert again.rows == 6 and again.batches == 1
    again.verify()
    np.testing.assert_array_equal(again.plant_ids(), batch["plant_id"])


_HOLDER = """
import json, sys, time
from tisim.data.generate import generate
def hold(*progress):
    print("committed", flush=True)
    time.sleep(120)
generate(json.loads(sys.argv[1]), sys.argv[2], progress=hold)
"""


def test_second_writer_refused_and_a_killed_writers_lock_taken_over(tmp_path):
    out = tmp_path / "locked.zarr"
    holder = subprocess.Popen([sys.executable, "-c", _HOLDER, json.dumps(TINY), str(out)], env=ENV,
                              stdout=subprocess.PIPE, stderr=subprocess.DEVNULL, text=True)
    try:
        assert holder.stdout.readline().strip() == "committed"  # one batch in, the lock held
        with pytest.raises(LockError, match=rf"dataset store {out} is being written by another process "
                                            rf"\(pid {holder.pid} "):
            generate(TINY, out)
    finally:
        holder.send_signal(signal.SIGKILL)
        holder.wait()
    assert json.loads((out / "writer.lock").read_text())["pid"] == holder.pid  # left behind by the killed writer
    assert json.loads((out / "commit.json").read_text())["batches"] == 1
    report = generate(TINY, out)  # the stale lock is taken over, the run continues
    assert report.new_batches == 3 and not (out / "writer.lock").exists()
    generate(TINY, tmp_path / "whole.zarr")
    assert _files(out) == _files(tmp_path / "whole.zarr")


def test_unfinished_creation_recreated_and_foreign_folder_refused(tmp_path):
    out = tmp_path / "new.zarr"
    KernelStore.create(out, nx=21, attrs={}, chunk_rows=16)
    (out / "commit.json").unlink()  # killed before its commit record
    generate(TINY, out)
    KernelStore(out).verify()
    mine = tmp_path / "mine"
    mine.mkdir()
    (mine / "notes.txt").write_text("keep me")
    with pytest.raises(DatasetError, match="is not a tisim dataset store"):
        generate(TINY, mine)
    assert [p.name for p in mine.iterdir()] == ["notes.txt"]
    with pytest.raises(DatasetError, match="is a file"):
        generate(TINY, mine / "notes.txt")


def _no_work(*args, **kwargs):
    raise AssertionError("work started before the refusal")


def test_a_billion_plants_refused_at_once_with_an_estimate(tmp_path, monkeypatch):
    import tisim.data.generate as generating
    import tisim.loop.simulate as simulate

    monkeypatch.setattr(simulate, "draw_plant", _no_work)  # a spy: no plant drawn, no store made
    monkeypatch.setattr(generating.KernelStore, "create", _no_work)
    with pytest.raises(SizeError, match=r"1,000,000,000 plants x 10 samples = 10,000,000,000 pairs \(.* TiB "
                                        r"uncompressed\) needs about .* TiB on disk, but .* free; lower --plants"):
        generate(TINY, tmp_path / "huge.zarr", plants=10**9)
    assert not (tmp_path / "huge.zarr").exists()


def test_a_batch_larger_than_memory_refused(tmp_path, monkeypatch):
    import tisim.core.resources as resources

    monkeypatch.setattr(resources, "available_memory_bytes", lambda: 64 * 1024)
    monkeypatch.setattr(resources, "UNCHECKED_BELOW_BYTES", 0)  # this tiny batch is checked too
    with pytest.raises(SizeError, match=r"a batch of 2 plants needs about .* of memory.*dataset.batch_plants"):
        generate(TINY, tmp_path / "m.zarr")
    assert not (tmp_path / "m.zarr").exists()


# -- model files ----------------------------------------------------------------------------


@pytest.fixture
def model_dir(tmp_path):
    torch = pytest.importorskip("torch")
    from tisim.neural.operator import ARCHITECTURES, DeepONet, save_operator

    torch.manual_seed(0)
    return save_operator(DeepONet(21, ARCHITECTURES["tiny"]), tmp_path / "model",
                         metadata={"metrics": {"test": float("nan")}})


def test_model_round_trip_records_format_and_digest(model_dir):
    from tisim.neural.operator import FORMAT as MODEL_FORMAT
    from tisim.neural.operator import load_operator

    info = json.loads((model_dir / "model.json").read_text())
    assert info["format"] == MODEL_FORMAT and info["metrics"]["test"] is None  # NaN is not JSON
    assert info["weights_sha256"] == hashlib.sha256((model_dir / "model.safetensors").read_bytes()).hexdigest()
    assert load_operator(model_dir).model.nx == 21
    assert FORMAT.startswith("tisim-kernel-dataset/")


def test_a_flipped_exponent_bit_in_the_weights_is_refused(model_dir):
    from tisim.neural.operator import OperatorError, load_operator

    path = model_dir / "model.safetensors"
    data = bytearray(path.read_bytes())
    start = 8 + int.from_bytes(data[:8], "little")  # after the header: the first float32's top byte
    data[start + 3] ^= 0x40
    path.write_bytes(bytes(data))
    with pytest.raises(OperatorError, match="model.safetensors cannot be loaded: its sha256 does not match"):
        load_operator(model_dir)


def test_non_finite_weights_refused(model_dir):
    import torch
    from safetensors.torch import load_file, save

    from tisim.neural.operator import OperatorError, load_operator

    state = load_file(str(model_dir / "model.safetensors"))
    state["trunk.0.weight"][0, 0] = float("inf")
    data = save(state)
    (model_dir / "model.safetensors").write_bytes(data)
    info = json.loads((model_dir / "model.json").read_text())
    (model_dir / "model.json").write_text(json.dumps(_signed({**info, "weights_sha256": hashlib.sha256(data).hexdigest()})))
    with pytest.raises(OperatorError, match="weight trunk.0.weight is not finite"):
        load_operator(model_dir)
    from tisim.neural.operator import ARCHITECTURES, DeepONet, save_operator

    model = DeepONet(21, ARCHITECTURES["tiny"])
    with torch.no_grad():
        model.bias.fill_(float("nan"))
    with pytest.raises(OperatorError, match="weight bias is not finite.*not saved"):
        save_operator(model, model_dir.parent / "nan", metadata={})
    assert not (model_dir.parent / "nan").exists()


def _signed(info: dict) -> dict:
    """model.json with its json_sha256 recomputed: a writer that wrote a bad field consistently."""
    from tisim.neural.operator import json_digest

    return {**info, "json_sha256": json_digest(info)}


def _set(info: dict, key: str, value):
    info = json.loads(json.dumps(info))
    target, *path = key.split(".")
    if path:
        info[target] = {k: v for k, v in info[target].items() if k != path[0] or value is not ...}
        if value is not ...:
            info[target][path[0]] = value
    elif value is ...:
        del info[target]
    else:
        info[target] = value
    return info


@pytest.mark.parametrize(("key", "value", "named"), [
    ("format", "tisim-deeponet/9", "unknown format"),
    ("format", "tisim-deeponet/1", "format 'tisim-deeponet/1' has no weights digest"),
    ("format", ..., "unknown format None"),
    ("architecture.activation", "swish", "architecture.activation must be one of"),
    ("architecture.branch", "transformer", "architecture.branch must be one of"),
    ("architecture.branch", "seed", "architecture.branch 'seed' is now called 'conv'"),
    ("architecture.normalisation", "per-point", "architecture.normalisation must be one of"),
    ("kind", "fno", "unknown key architecture.basis for kind 'fno'|architecture.kind 'deeponet' is not"),
    ("kind", "transformer", "unknown model kind 'transformer'"),
    ("kind", ..., "key kind missing"),
    ("json_sha256", ..., "key json_sha256 missing"),
    ("nx", 101.7, "nx must be an integer >= 3, got 101.7"),
    ("nx", 2, "nx must be an integer >= 3"),
    ("nx", "21", "nx must be an integer"),
    ("nx", ..., "key nx missing"),
    ("architecture.branch_widths", [0], "architecture.branch_widths must be a positive integer, got 0"),
    ("architecture.branch_widths", [-1], "architecture.branch_widths must be a positive integer, got -1"),
    ("architecture.branch_widths", ["a"], "architecture.branch_widths must be a positive integer, got 'a'"),
    ("architecture.trunk_widths", 32, "architecture.trunk_widths must be a list"),
    ("architecture.basis", 1e9, "architecture.basis must be a positive integer, got 1000000000.0"),
    ("architecture.basis", True, "architecture.basis must be a positive integer"),
    ("architecture.basis", 17, "parameters is .* but the architecture has"),
    ("architecture.activation", ..., "key architecture.activation missing"),
    ("architecture.depth", 3, "unknown key architecture.depth"),
    ("architecture", "tiny", "architecture must be an object"),
    ("weights_sha256", ..., "key weights_sha256 missing"),
    ("weights_sha256", 5, "weights_sha256 must be a sha256"),
])
def test_each_bad_model_json_field_refused(model_dir, key, value, named):
    from tisim.neural.operator import OperatorError, load_operator

    info = json.loads((model_dir / "model.json").read_text())
    changed = _set(info, key, value)
    (model_dir / "model.json").write_text(json.dumps(changed if key == "json_sha256" else _signed(changed)))
    with pytest.raises(OperatorError, match=f"model.json: {named}"):
        load_operator(model_dir)


def test_a_model_too_large_for_memory_refused_before_building(model_dir, monkeypatch):
    import tisim.neural.operator as operator
    from tisim.neural.operator import OperatorError, load_operator

    info = json.loads((model_dir / "model.json").read_text())
    info["architecture"]["basis"] = 10**9
    (model_dir / "model.json").write_text(json.dumps(_signed(info)))
    monkeypatch.setattr(operator, "_read_weights", _no_work)  # a spy: no weight read, no model built
    with pytest.raises(OperatorError, match=r"basis 1000000000.*parameters and needs about .* to load, more than "
                                            r"half of the .* available"):
        load_operator(model_dir)


def test_not_a_model_directory_refused(tmp_path, model_dir):
    from tisim.neural.operator import OperatorError, load_operator

    with pytest.raises(OperatorError, match="no model.json; not a tisim model directory"):
        load_operator(tmp_path / "empty" if (tmp_path / "empty").mkdir() is None else None)
    with pytest.raises(OperatorError, match="model.json is a file; a model is a directory"):
        load_operator(model_dir / "model.json")
    with pytest.raises(OperatorError, match="nowhere: no such model directory"):
        load_operator(tmp_path / "nowhere")
    (model_dir / "model.json").write_text("{")
    with pytest.raises(OperatorError, match="model.json is damaged"):
        load_operator(model_dir)


@pytest.mark.parametrize(("name", "nx"), [("tiny", 21), ("light", 21), ("paper", 31)])
def test_parameter_estimate_is_exact(name, nx):
    pytest.importorskip("torch")
    from tisim.neural.operator import ARCHITECTURES, DeepONet, parameter_count

    model = DeepONet(nx, ARCHITECTURES[name])
    assert parameter_count(nx, ARCHITECTURES[name]) == sum(p.numel() for p in model.parameters())
