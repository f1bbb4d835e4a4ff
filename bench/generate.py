"""Dataset generation: the seed recipe's wall time (in process and from the CLI), 50000 pairs at N = 101,
the driver's commit rate alone, and the store codecs (bytes per pair against pairs per second).

    python bench/generate.py [--quick] [--before DIR] [--ray] [--out bench/results/generate.json]

``--before DIR`` runs the same cases on another checkout (``git archive <rev> | tar -x -C DIR``) in a
subprocess, on the same machine state, beside this tree's: "before" and "after" columns.

- seed recipe: ``generate("seed")`` in process (best of 3), and ``tisim generate seed`` from the shell
  (start-up included) with a cold Taichi offline cache (an empty ``TI_OFFLINE_CACHE_FILE_PATH``) and a
  warm one (the second run on the same cache).
- many plants: the seed recipe with 1000 plants to T = 0.05 (a pair every 100 steps, 50000 pairs).
- driver commit alone: the many-plants rows, batch by batch as the generator plans them, committed to
  a new store by the writer alone.  After: the batches are encoded first (what the workers do) and only
  :meth:`KernelStore.commit` is timed (check, write, rename, record).  Before: ``append_batch``, which
  compressed, hashed and wrote every row in the driver.  The cluster projection is
  min(W x worker rate, driver rate).
- codecs: each store codec and float32 kernels on the same rows (one thread): bytes a pair on disk,
  pairs/s encoded (a worker's cost) and decoded (a reader's).

``--ray`` adds the many-plants run as Ray tasks on a local Ray of 1 and of 2 workers, the stores checked
byte-identical to the local one; its 1-worker rate is the worker rate of the projection (without it,
the local run's rate per core).
"""

from __future__ import annotations

import argparse
import json
import os
import shutil
import subprocess
import sys
import tempfile
import time
from pathlib import Path

import numpy as np

import tisim
from tisim.data.generate import generate
from tisim.data.store import KernelStore
from tisim.experiments.timing import machine, print_table, write_json

MANY = {"grid": {"t_end": 0.05}}
ARRAYS = ("lambda_hat", "kernel_tri", "lambda_true", "plant_id", "time")


def _files(path: Path) -> dict:
    return {str(f.relative_to(path)): f.read_bytes() for f in sorted(path.rglob("*")) if f.is_file()}


def _load() -> str:
    with open("/proc/loadavg") as handle:
        return "load average " + ", ".join(handle.read().split()[:3])


def _timed_generate(out: Path, **kwargs) -> tuple[float, object]:
    shutil.rmtree(out, ignore_errors=True)
    start = time.perf_counter()
    report = generate("seed", out, **kwargs)
    return time.perf_counter() - start, report


def _batches(store: KernelStore, rows_per_batch: int):
    ids, times = store.plant_ids(), store.times()
    for lo in range(0, store.rows, rows_per_batch):
        index = slice(lo, min(lo + rows_per_batch, store.rows))
        yield {"lambda_hat": store.lambda_hat(index), "kernel_tri": store.kernels_packed(index),
               "lambda_true": store.lambda_true(index), "plant_id": ids[index], "time": times[index]}


def _driver_rate(source: Path, out: Path, rows_per_batch: int) -> dict:
    """Commit the rows of ``source`` again, batch by batch, into a new store at ``out``; time the driver's part."""
    import tisim.data.store as store_module

    reader = KernelStore(source)
    batches = list(_batches(reader, rows_per_batch))
    shutil.rmtree(out, ignore_errors=True)
    store = KernelStore.create(out, nx=reader.nx, attrs={}, chunk_rows=reader.chunk_rows)
    encode = getattr(store_module, "encode_rows", None)  # absent before: the driver encoded everything
    driver, start_row = 0.0, 0
    for batch in batches:
        if encode is not None:
            run = encode(store.layout(), batch, start_row)  # a worker's part, not timed
            started = time.perf_counter()
            store.commit([run])
        else:
            started = time.perf_counter()
            store.append_batch(batch)
        driver += time.perf_counter() - started
        start_row += len(batch["plant_id"])
    return {"pairs": reader.rows, "driver_s": driver, "pairs_per_s": reader.rows / driver,
            "mib_per_s": store.nbytes_on_disk() / driver / 2**20}


def _cli_seed(workdir: Path, env: dict) -> dict:
    """``tisim generate seed`` wall time from the shell: a cold offline cache, then warm (best of 2)."""
    cache = workdir / "ticache"
    shutil.rmtree(cache, ignore_errors=True)
    walls = []
    for _ in range(3):
        out = workdir / "cli-seed.zarr"
        shutil.rmtree(out, ignore_errors=True)
        start = time.perf_counter()
        subprocess.run([sys.executable, "-m", "tisim.cli", "generate", "seed", "--out", str(out)], check=True,
                       env={**env, "TI_OFFLINE_CACHE_FILE_PATH": str(cache), "TISIM_ARCH": "cpu"},
                       capture_output=True)
        walls.append(time.perf_counter() - start)
    import_start = time.perf_counter()
    subprocess.run([sys.executable, "-c", "import tisim, tisim.cli, tisim.data.generate"], check=True, env=env,
                   capture_output=True)
    return {"cold_s": walls[0], "warm_s": min(walls[1:]), "import_s": time.perf_counter() - import_start}


def _cases(workdir: Path, many: int, repeats: int) -> dict:
    """The cases of this tree (also run as the --before subprocess on another tree)."""
    tisim.init(arch="cpu", precision="f64")
    _timed_generate(workdir / "warm.zarr", plants=2, overrides=MANY)  # Taichi started, kernels compiled
    seed = min(_timed_generate(workdir / "seed.zarr")[0] for _ in range(repeats))
    many_wall, report = _timed_generate(workdir / "many.zarr", plants=many, overrides=MANY)
    rows_per_batch = int(np.ceil(report.rows / report.batches))
    driver = max((_driver_rate(workdir / "many.zarr", workdir / "driver.zarr", rows_per_batch) for _ in range(2)),
                 key=lambda r: r["pairs_per_s"])
    env = {**os.environ}
    return {"seed_wall_s": seed, "seed_cli": _cli_seed(workdir, env), "many_wall_s": many_wall,
            "many_pairs": report.rows, "many_batches": report.batches, "many_commit_s": report.commit_s,
            "many_bytes_per_pair": report.bytes_on_disk / report.rows, "driver": driver,
            "store": str(workdir / "many.zarr")}


def _codec_table(source: Path) -> list[dict]:
    """Bytes a pair and encode/decode pairs/s of each codec (and float32 kernels) on the same rows, one thread."""
    from numcodecs import Blosc

    from tisim.data.store import CODECS

    reader = KernelStore(source)
    count = min(reader.rows, 5000)
    rows = {name: getattr(reader, method)(slice(0, count)) for name, method in
            (("lambda_hat", "lambda_hat"), ("kernel_tri", "kernels_packed"), ("lambda_true", "lambda_true"))}
    rows["plant_id"], rows["time"] = reader.plant_ids()[:count], reader.times()[:count]
    chunk = reader.chunk_rows
    records = []
    for codec, (cname, clevel) in CODECS.items():
        for kernel_dtype in ("float64", "float32"):
            encoded, encode_s, decode_s = 0, 0.0, 0.0
            for name, values in rows.items():
                values = values.astype(np.float32) if name == "kernel_tri" and kernel_dtype == "float32" else values
                blosc = Blosc(cname=cname, clevel=clevel, shuffle=Blosc.SHUFFLE, typesize=values.dtype.itemsize)
                for lo in range(0, count, chunk):
                    part = np.ascontiguousarray(values[lo:lo + chunk])
                    best_e = best_d = np.inf
                    for _ in range(3):
                        started = time.perf_counter()
                        data = blosc.encode(part)
                        middle = time.perf_counter()
                        blosc.decode(data)
                        best_e, best_d = min(best_e, middle - started), min(best_d, time.perf_counter() - middle)
                    encoded, encode_s, decode_s = encoded + len(data), encode_s + best_e, decode_s + best_d
            records.append({"codec": codec, "kernel_dtype": kernel_dtype, "bytes_per_pair": encoded / count,
                            "encode_pairs_per_s": count / encode_s, "decode_pairs_per_s": count / decode_s})
    return records


def _ray_rows(workdir: Path, plants: int, local_store: Path) -> list[dict]:
    """The many-plants case on a local Ray of 1, then 2 workers (each warmed up on a small run first)."""
    from tisim.distributed.ray_backend import RayExecutor, connect

    records = []
    for workers in (1, 2):
        with connect("local", num_cpus=workers):
            executor = RayExecutor(arch="cpu", precision="f64")
            generate("seed", workdir / f"warm-{workers}.zarr", plants=4 * workers, overrides=MANY, executor=executor)
            out = workdir / f"ray-{workers}.zarr"
            start = time.perf_counter()
            report = generate("seed", out, plants=plants, overrides=MANY, executor=executor)
            wall = time.perf_counter() - start
        records.append({"workers": workers, "pairs": report.rows, "wall_s": wall, "pairs_per_s": report.rows / wall,
                        "commit_s": report.commit_s, "identical_to_local": _files(out) == _files(local_store)})
    return records


def main() -> None:
    parser = argparse.ArgumentParser(description=__doc__.splitlines()[0])
    parser.add_argument("--quick", action="store_true", help="100 plants instead of 1000 for the throughput rows")
    parser.add_argument("--before", help="a checkout of the code to compare with")
    parser.add_argument("--ray", action="store_true", help="add the many-plants case on a local Ray of 1 and 2 workers")
    parser.add_argument("--out", default="bench/results/generate.json")
    parser.add_argument("--worker", help=argparse.SUPPRESS)  # the --before subprocess: its work folder
    args = parser.parse_args()
    many = 100 if args.quick else 1000
    if args.worker:
        print(json.dumps(_cases(Path(args.worker), many, 3)))
        return
    workdir = Path(tempfile.mkdtemp(prefix="tisim-bench-"))
    try:
        before = None
        if args.before:
            (workdir / "before").mkdir()
            env = {**os.environ, "PYTHONPATH": str(Path(args.before).resolve()), "TISIM_ARCH": "cpu"}
            done = subprocess.run([sys.executable, str(Path(__file__).resolve()), "--worker", str(workdir / "before")]
                                  + (["--quick"] if args.quick else []), env=env, cwd=args.before,
                                  capture_output=True, text=True)
            if done.returncode:
                raise SystemExit(f"the --before run failed: {done.stderr.strip().splitlines()[-3:]}")
            before = json.loads(done.stdout.strip().splitlines()[-1])
        (workdir / "after").mkdir()
        after = _cases(workdir / "after", many, 3)
        codecs = _codec_table(Path(after["store"]))
        ray = _ray_rows(workdir, many, Path(after["store"])) if args.ray else None
    finally:
        shutil.rmtree(workdir, ignore_errors=True)

    def pair(key, sub=None):
        def value(record):
            return record[key] if sub is None else record[key][sub]

        return [value(before) if before else "-", value(after),
                f"{value(before) / value(after):.2f}" if before else "-"]

    print(f"Dataset generation (CPU, f64, N = 101, {os.cpu_count()} CPUs, {_load()}); before: {args.before or 'not run'}")
    rows = [["seed recipe, in process (s)", *pair("seed_wall_s")],
            ["seed recipe, CLI, cold Taichi cache (s)", *pair("seed_cli", "cold_s")],
            ["seed recipe, CLI, warm Taichi cache (s)", *pair("seed_cli", "warm_s")],
            ["python -c 'import tisim ...' (s)", *pair("seed_cli", "import_s")],
            [f"{after['many_pairs']} pairs, {many} plants, local (s)", *pair("many_wall_s")],
            ["  of which the driver's commits (s)", *pair("many_commit_s")],
            ["  bytes a pair on disk (KiB)", *(v / 1024 if isinstance(v, float) else v
                                              for v in pair("many_bytes_per_pair")[:2]), pair("many_bytes_per_pair")[2]]]
    driver_before = before["driver"]["pairs_per_s"] if before else None
    rows.append(["driver commit alone (pairs/s)", driver_before or "-", after["driver"]["pairs_per_s"],
                 f"{after['driver']['pairs_per_s'] / driver_before:.2f}" if before else "-"])
    print_table(["case", "before", "after", "before / after (rates: after / before)"], rows)

    print(f"\nStore codecs on {min(after['many_pairs'], 5000)} pairs of the many-plants store (blosc, byte shuffle, one "
          f"thread; {_load()})")
    print_table(["codec", "kernels", "KiB/pair", "encode pairs/s", "decode pairs/s"],
                [[c["codec"], c["kernel_dtype"], c["bytes_per_pair"] / 1024, c["encode_pairs_per_s"],
                  c["decode_pairs_per_s"]] for c in codecs])

    per_worker = ray[0]["pairs_per_s"] if ray else after["many_pairs"] / after["many_wall_s"] / (os.cpu_count() or 1)
    driver = after["driver"]["pairs_per_s"]
    projection = [[w, w * per_worker, min(w * per_worker, driver), "driver" if w * per_worker > driver else "workers"]
                  for w in (1, 2, 4, 8, 16, 32, 64, 128)]
    if ray:
        print_table(["ray workers", "pairs", "wall s", "pairs/s", "commit s", "same bytes as local"],
                    [[r["workers"], r["pairs"], r["wall_s"], r["pairs_per_s"], r["commit_s"], r["identical_to_local"]]
                     for r in ray])
    print(f"\nA cluster of W workers: {per_worker:.0f} pairs/s a worker ({'ray, 1 worker' if ray else 'local, per core'}),"
          f" the driver commits {driver:.0f} pairs/s: the driver is the limit past W = {driver / per_worker:.0f}"
          + (f" (before: W = {driver_before / per_worker:.0f})" if before else ""))
    print_table(["workers W", "W x worker rate", "pairs/s", "limit"], projection)
    payload = {"benchmark": "generate", "machine": machine(), "load": _load(), "before_tree": args.before,
               "before": before, "after": after, "codecs": codecs, "ray": ray,
               "projection": {"per_worker_pairs_per_s": per_worker, "driver_pairs_per_s": driver,
                              "driver_limit_workers": driver / per_worker, "rows": projection}}
    print(f"wrote {write_json(args.out, payload)}")


if __name__ == "__main__":
    main()
