"""Dataset generation: wall time of the seed recipe, pairs per second at 1000 plants, bytes per pair.

    python bench/generate.py [--quick] [--out bench/results/generate.json]

The seed recipe (docs/math.md, section 5: 10 plants, 5000 pairs, N = 101) took the seed's code over
an hour on a GPU.  The 1000-plant run uses the same recipe with 1000 plants to T = 0.05
(a pair every 100 steps: 50 per plant).
"""

from __future__ import annotations

import argparse
import shutil
import tempfile
import time
from pathlib import Path

import tisim
from tisim.data.generate import generate
from tisim.experiments.timing import machine, print_table, write_json


def main() -> None:
    parser = argparse.ArgumentParser(description=__doc__.splitlines()[0])
    parser.add_argument("--quick", action="store_true", help="100 plants instead of 1000 for the throughput row")
    parser.add_argument("--out", default="bench/results/generate.json")
    args = parser.parse_args()
    tisim.init(arch="cpu", precision="f64")
    workdir = Path(tempfile.mkdtemp(prefix="tisim-bench-"))
    rows, records = [], []
    try:
        cases = [("seed recipe", "seed", None, {}),
                 ("many plants", "seed", 100 if args.quick else 1000, {"grid": {"t_end": 0.05}})]
        for label, recipe, plants, overrides in cases:
            start = time.perf_counter()
            report = generate(recipe, workdir / f"{label.replace(' ', '_')}.zarr", plants=plants, overrides=overrides)
            wall = time.perf_counter() - start
            per_pair = report.bytes_on_disk / report.rows
            records.append({"case": label, "plants": plants or 10, "pairs": report.rows, "wall_s": wall,
                            "pairs_per_s": report.rows / wall, "bytes_per_pair": per_pair,
                            "batches": report.batches})
            rows.append([label, plants or 10, report.rows, wall, report.rows / wall, per_pair / 1024])
    finally:
        shutil.rmtree(workdir, ignore_errors=True)
    print("Dataset generation (CPU, f64, N = 101, FD loop every step, zarr + blosc-zstd)")
    print_table(["case", "plants", "pairs", "wall s", "pairs/s", "KiB/pair"], rows)
    print(f"wrote {write_json(args.out, {'benchmark': 'generate', 'machine': machine(), 'results': records})}")


if __name__ == "__main__":
    main()
