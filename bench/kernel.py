"""Gain-kernel solve time: Taichi sweep vs the seed's Python loop and a row-vectorised numpy sweep.

    python bench/kernel.py [--quick] [--precision f64|f32] [--out bench/results/kernel.json]

All columns are measured in the same run, through the public Python calls (call
overhead included).  "full" is :func:`tisim.solve_kernel` (the whole (B, N, N)
triangle written to a numpy array); "k(1,y)" is :func:`tisim.solve_kernel_boundary`
(the same sweep on a three-row buffer, what the closed loop does).  The Python
loop is timed on one plant and is per plant whatever B (it is a loop over plants).
Cell updates: N (N - 1) / 2 per solve.
"""

from __future__ import annotations

import argparse

import numpy as np

import tisim
from tisim.experiments.timing import best_time, machine, print_table, write_json
from tisim.testing import reference

MEMORY_LIMIT_BYTES = 2.5e9  # skip (B, N) whose (B, N, N) output (plus numpy's copy) would not fit comfortably


def main() -> None:
    parser = argparse.ArgumentParser(description=__doc__.splitlines()[0])
    parser.add_argument("--quick", action="store_true", help="fewer sizes and shorter timing budgets")
    parser.add_argument("--precision", default="f64", choices=["f64", "f32"])
    parser.add_argument("--arch", default="cpu", choices=["cpu", "cuda", "auto"])
    parser.add_argument("--out", default="bench/results/kernel.json")
    args = parser.parse_args()
    runtime = tisim.init(arch=args.arch, precision=args.precision)
    sizes = [21, 101, 201] if args.quick else [21, 51, 101, 201, 401]
    batches = [1, 16, 256] if args.quick else [1, 16, 256, 4096]
    budget = 0.1 if args.quick else 0.3
    rows, records = [], []
    python_per_solve = {}
    for n in sizes:
        single = tisim.families.chebyshev(n, 9.0)
        python_per_solve[n] = best_time(lambda a=single: reference.kernel_python_loop(a), budget_s=budget, min_repeats=2)
        for batch in batches:
            if batch * n * n * 8 * 2 > MEMORY_LIMIT_BYTES:
                continue
            lam = tisim.families.chebyshev(n, np.linspace(8.5, 9.5, batch)) if batch > 1 else single
            full = best_time(lambda lam=lam: tisim.solve_kernel(lam), budget_s=budget) / batch
            boundary = best_time(lambda lam=lam: tisim.solve_kernel_boundary(lam), budget_s=budget) / batch
            numpy_time = None
            if batch * n <= 256 * 401:
                numpy_time = best_time(lambda lam=lam: reference.kernel_numpy(lam, "seed"), budget_s=budget,
                                       min_repeats=1) / batch
            cells = n * (n - 1) / 2
            record = {
                "nx": n, "batch": batch, "taichi_full_s": full, "taichi_boundary_s": boundary,
                "numpy_s": numpy_time, "python_loop_s": python_per_solve[n],
                "speedup_vs_python": python_per_solve[n] / full,
                "speedup_vs_numpy": (numpy_time / full) if numpy_time else None,
                "cells_per_s_full": cells / full, "cells_per_s_boundary": cells / boundary,
            }
            records.append(record)
            rows.append([n, batch, full * 1e6, boundary * 1e6, numpy_time * 1e6 if numpy_time else None,
                         python_per_solve[n] * 1e6, record["speedup_vs_python"], record["speedup_vs_numpy"],
                         record["cells_per_s_full"] / 1e9, record["cells_per_s_boundary"] / 1e9])
    print(f"Per-solve time in us ({args.precision}, Taichi arch {runtime.arch}); speedups of the full solve")
    print_table(["N", "B", "full us", "k(1,y) us", "numpy us", "python us", "x python", "x numpy",
                 "Gcell/s full", "Gcell/s k(1,y)"], rows)
    path = write_json(args.out, {"benchmark": "kernel", "precision": args.precision, "arch": runtime.arch,
                                 "machine": machine(), "results": records})
    print(f"wrote {path}")


if __name__ == "__main__":
    main()
