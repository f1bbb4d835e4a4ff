"""Dataset generation: wall time of the seed recipe, pairs per second at 1000 plants, bytes per pair.

    python bench/generate.py [--quick] [--ray] [--out bench/results/generate.json]

The seed recipe (docs/math.md, section 5: 10 plants, 5000 pairs, N = 101) took the seed's code over
an hour on a GPU.  The 1000-plant run uses the same recipe with 1000 plants to T = 0.05
(a pair every 100 steps: 50 per plant, 50000 pairs).  Each local case runs first on the loop path
of before the SIMD work (``TISIM_LOOP=plant``: one plant per thread) and then on today's (the SIMD
path from 2 plants on), in the same process: "plant path s" beside "wall s".

``--ray`` adds the 1000-plant run as Ray tasks on a local Ray of 1 and of 2 workers (one CPU and one
Taichi thread each), in the same run as the local path, the stores checked byte-identical; then
what W workers of a cluster would give by the measured per-worker rate and the driver's commit
rate (it compresses, hashes and writes every row itself: past W = commit rate / worker rate the
driver is the limit).
"""

from __future__ import annotations

import argparse
import os
import shutil
import tempfile
import time
from pathlib import Path

import tisim
from tisim.data.generate import generate
from tisim.experiments.timing import machine, print_table, write_json


def _files(path: Path) -> dict:
    return {str(f.relative_to(path)): f.read_bytes() for f in sorted(path.rglob("*")) if f.is_file()}


def _ray_rows(workdir: Path, plants: int, overrides: dict, local_store: Path) -> list[dict]:
    """The throughput case on a local Ray of 1, then 2 workers (each warmed up on a small run first)."""
    from tisim.distributed.ray_backend import RayExecutor, connect

    records = []
    for workers in (1, 2):
        with connect("local", num_cpus=workers):
            executor = RayExecutor(arch="cpu", precision="f64")
            generate("seed", workdir / f"warm-{workers}.zarr", plants=4 * workers, overrides=overrides,
                     executor=executor)  # workers started, Taichi initialised and its kernels compiled
            out = workdir / f"ray-{workers}.zarr"
            start = time.perf_counter()
            report = generate("seed", out, plants=plants, overrides=overrides, executor=executor)
            wall = time.perf_counter() - start
        records.append({"case": f"many plants, ray {workers} worker(s)", "plants": plants, "pairs": report.rows,
                        "wall_s": wall, "pairs_per_s": report.rows / wall, "commit_s": report.commit_s,
                        "bytes_per_pair": report.bytes_on_disk / report.rows, "batches": report.batches,
                        "identical_to_local": _files(out) == _files(local_store), "bytes_on_disk": report.bytes_on_disk})
    return records


def _cluster_projection(local: dict, ray: list[dict]) -> tuple[list[list], dict]:
    """Pairs/s for W workers: min(W x the 1-worker rate, the driver's commit rate)."""
    per_worker = ray[0]["pairs_per_s"]
    commit_s = sum(r["commit_s"] for r in ray) / len(ray)
    driver = ray[0]["pairs"] / commit_s  # pairs the driver commits per second of committing
    write_mb_s = ray[0]["bytes_on_disk"] / commit_s / 2**20
    rows = [[w, w * per_worker, min(w * per_worker, driver), "driver" if w * per_worker > driver else "workers"]
            for w in (1, 2, 4, 8, 16, 32, 64, 128)]
    facts = {"per_worker_pairs_per_s": per_worker, "driver_commit_pairs_per_s": driver,
             "driver_write_mib_per_s": write_mb_s, "driver_limit_workers": driver / per_worker,
             "two_worker_speedup": ray[1]["pairs_per_s"] / per_worker,
             "local_vs_one_worker": local["pairs_per_s"] / per_worker}
    return rows, facts


def main() -> None:
    parser = argparse.ArgumentParser(description=__doc__.splitlines()[0])
    parser.add_argument("--quick", action="store_true", help="100 plants instead of 1000 for the throughput row")
    parser.add_argument("--ray", action="store_true", help="add the throughput case on a local Ray of 1 and 2 workers")
    parser.add_argument("--out", default="bench/results/generate.json")
    args = parser.parse_args()
    tisim.init(arch="cpu", precision="f64")
    workdir = Path(tempfile.mkdtemp(prefix="tisim-bench-"))
    rows, records, projection, facts = [], [], None, None
    many = 100 if args.quick else 1000
    previous = os.environ.get("TISIM_LOOP")
    try:
        cases = [("seed recipe", "seed", None, {}), ("many plants", "seed", many, {"grid": {"t_end": 0.05}})]
        for label, recipe, plants, overrides in cases:
            walls = {}
            for path in ("plant", "auto"):
                os.environ["TISIM_LOOP"] = path
                out = workdir / (f"{label.replace(' ', '_')}.zarr" if path == "auto" else f"{path}.zarr")
                start = time.perf_counter()
                report = generate(recipe, out, plants=plants, overrides=overrides)
                walls[path] = time.perf_counter() - start
            shutil.rmtree(workdir / "plant.zarr", ignore_errors=True)
            wall = walls["auto"]
            per_pair = report.bytes_on_disk / report.rows
            records.append({"case": label, "plants": plants or 10, "pairs": report.rows, "wall_s": wall,
                            "plant_path_wall_s": walls["plant"], "pairs_per_s": report.rows / wall,
                            "bytes_per_pair": per_pair, "batches": report.batches, "commit_s": report.commit_s})
            rows.append([label, plants or 10, report.rows, walls["plant"], wall, walls["plant"] / wall,
                         report.rows / wall, per_pair / 1024, report.commit_s, "-"])
        os.environ["TISIM_LOOP"] = previous if previous is not None else "auto"
        if args.ray:
            ray = _ray_rows(workdir, many, cases[1][3], workdir / "many_plants.zarr")
            records += ray
            rows += [[r["case"], r["plants"], r["pairs"], "-", r["wall_s"], "-", r["pairs_per_s"],
                      r["bytes_per_pair"] / 1024, r["commit_s"], r["identical_to_local"]] for r in ray]
            projection, facts = _cluster_projection(records[1], ray)
    finally:
        shutil.rmtree(workdir, ignore_errors=True)
        if previous is None:
            os.environ.pop("TISIM_LOOP", None)
        else:
            os.environ["TISIM_LOOP"] = previous
    print("Dataset generation (CPU, f64, N = 101, FD loop every step, zarr + blosc-zstd)")
    print_table(["case", "plants", "pairs", "plant path s", "wall s", "x", "pairs/s", "KiB/pair", "commit s",
                 "same bytes"], rows)
    payload = {"benchmark": "generate", "machine": machine(), "results": records}
    if projection is not None:
        print(f"\nA cluster of W workers by the measured rates: {facts['per_worker_pairs_per_s']:.0f} pairs/s a worker,"
              f" the driver commits {facts['driver_commit_pairs_per_s']:.0f} pairs/s"
              f" ({facts['driver_write_mib_per_s']:.1f} MiB/s to the store): the driver is the limit past"
              f" W = {facts['driver_limit_workers']:.0f}")
        print_table(["workers W", "W x worker rate", "pairs/s", "limit"], projection)
        payload["cluster_projection"] = {"facts": facts, "rows": projection}
    print(f"wrote {write_json(args.out, payload)}")


if __name__ == "__main__":
    main()
