"""Gain-kernel solve time: the call overhead and the batched solve (issue 20), then the Taichi sweep
against the seed's Python loop and a row-vectorised numpy sweep.

    python bench/kernel.py [--quick] [--before DIR] [--rounds 3] [--precision f64|f32] [--out bench/results/kernel.json]

The first table is what issue 20 asks of the solver, per kernel, through the public call
(``tisim.solve_kernel``, call overhead included): one N = 101 kernel per call, and B = 1 against
B = 256 at N = 201 and 401, for the square (B, N, N) output, the packed triangle
(``triangle=True``, the store's layout), a reused ``out=`` buffer and float32 output.
``--before DIR`` times the default call of another checkout (``git archive <rev> | tar -x -C DIR``)
in a subprocess, interleaved with this tree's rounds on the same machine state; each figure is the
best over ``--rounds`` rounds.  The load (``uptime``) is printed with the table.

The second table: "full" is :func:`tisim.solve_kernel` (the whole (B, N, N) triangle written to a numpy
array); "k(1,y)" is :func:`tisim.solve_kernel_boundary` (the same sweep on a three-row buffer, what the
closed loop does).  The Python loop is timed on one plant and is per plant whatever B (it is a loop
over plants).  Cell updates: N (N - 1) / 2 per solve.
"""

from __future__ import annotations

import argparse
import json
import os
import subprocess
import sys
from pathlib import Path

import numpy as np

import tisim
from tisim.experiments.timing import best_time, machine, print_table, write_json
from tisim.testing import reference

MEMORY_LIMIT_BYTES = 2.5e9  # skip (B, N) whose (B, N, N) output (plus numpy's copy) would not fit comfortably
CALL_CASES = [(101, 1), (201, 1), (201, 256), (401, 1), (401, 256)]
#: variant -> keyword arguments of solve_kernel ("out" marks a reused buffer of the variant's result)
VARIANTS = {"square": {}, "triangle": {"triangle": True}, "triangle, out=": {"triangle": True, "out": True},
            "triangle, f32, out=": {"triangle": True, "dtype": "float32", "out": True}}


def _profiles(n: int, batch: int) -> np.ndarray:
    return tisim.families.chebyshev(n, np.linspace(8.5, 9.5, batch)) if batch > 1 else tisim.families.chebyshev(n, 9.0)


def _call_times(variants: list[str], budget: float) -> dict:
    """Best per-kernel time (s) of each (N, B, variant) through the public call."""
    times = {}
    for n, batch in CALL_CASES:
        lam = _profiles(n, batch)
        for name in variants:
            options = dict(VARIANTS[name])
            if options.pop("out", False):
                options["out"] = tisim.solve_kernel(lam, **options)
            times[f"{n},{batch},{name}"] = best_time(lambda lam=lam, o=options: tisim.solve_kernel(lam, **o),
                                                     budget_s=budget, min_repeats=5) / batch
    return times


def _before(directory: str, budget: float) -> dict:
    """The default call's times in a checkout at ``directory`` (a subprocess importing tisim from there)."""
    env = {**os.environ, "PYTHONPATH": str(Path(directory).resolve()), "TISIM_ARCH": "cpu"}
    done = subprocess.run([sys.executable, __file__, "--worker", str(budget)], env=env, capture_output=True, text=True,
                          cwd=directory)
    if done.returncode:
        raise SystemExit(f"the --before run failed: {done.stderr.strip().splitlines()[-1:]}")
    return json.loads(done.stdout.strip().splitlines()[-1])


def _uptime() -> str:
    with open("/proc/loadavg") as handle:
        return "load average " + ", ".join(handle.read().split()[:3])


def _call_table(args) -> tuple[list, list]:
    after, before = {}, {}
    for _ in range(args.rounds):  # interleaved, best of the rounds: both see the same load
        if args.before:
            for key, value in _before(args.before, args.budget).items():
                before[key] = min(before.get(key, np.inf), value)
        for key, value in _call_times(list(VARIANTS), args.budget).items():
            after[key] = min(after.get(key, np.inf), value)
    rows, records = [], []
    for n, batch in CALL_CASES:
        for name in VARIANTS:
            key, single = f"{n},{batch},{name}", f"{n},1,{name}"
            was = before.get(f"{n},{batch},square") if name == "square" else None
            vs_single = after[key] / after[single] if batch > 1 else None
            records.append({"nx": n, "batch": batch, "variant": name, "after_s": after[key], "before_s": was,
                            "per_kernel_vs_batch_1": vs_single})
            rows.append([n, batch, name, was * 1e6 if was else "-", after[key] * 1e6,
                         f"{was / after[key]:.2f}" if was else "-", f"{vs_single:.2f}" if vs_single else "-"])
    return rows, records


def main() -> None:
    parser = argparse.ArgumentParser(description=__doc__.splitlines()[0])
    parser.add_argument("--quick", action="store_true", help="fewer sizes and shorter timing budgets")
    parser.add_argument("--before", help="a checkout of the code to compare with (its default call)")
    parser.add_argument("--rounds", type=int, default=3)
    parser.add_argument("--precision", default="f64", choices=["f64", "f32"])
    parser.add_argument("--arch", default="cpu", choices=["cpu", "cuda", "auto"])
    parser.add_argument("--out", default="bench/results/kernel.json")
    parser.add_argument("--worker", type=float, help=argparse.SUPPRESS)  # the --before subprocess: its budget
    args = parser.parse_args()
    if args.worker is not None:
        tisim.init(arch="cpu")
        print(json.dumps(_call_times(["square"], args.worker)))
        return
    runtime = tisim.init(arch=args.arch, precision=args.precision)
    args.budget = 0.1 if args.quick else 0.3
    call_rows, call_records = _call_table(args)
    print(f"Per-kernel time in us, through tisim.solve_kernel ({args.precision}, Taichi arch {runtime.arch}, "
          f"{os.cpu_count()} CPUs, {_uptime()}); before: {args.before or 'not run'}; best of {args.rounds} rounds")
    print_table(["N", "B", "output", "before us", "after us", "x", "B vs B=1"], call_rows)

    sizes = [21, 101, 201] if args.quick else [21, 51, 101, 201, 401]
    batches = [1, 16, 256] if args.quick else [1, 16, 256, 4096]
    budget = args.budget
    rows, records = [], []
    python_per_solve = {}
    for n in sizes:
        single = tisim.families.chebyshev(n, 9.0)
        python_per_solve[n] = best_time(lambda a=single: reference.kernel_python_loop(a), budget_s=budget, min_repeats=2)
        for batch in batches:
            if batch * n * n * 8 * 2 > MEMORY_LIMIT_BYTES:
                continue
            lam = _profiles(n, batch)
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
    print(f"\nPer-solve time in us ({args.precision}, Taichi arch {runtime.arch}, {_uptime()}); speedups of the full solve")
    print_table(["N", "B", "full us", "k(1,y) us", "numpy us", "python us", "x python", "x numpy",
                 "Gcell/s full", "Gcell/s k(1,y)"], rows)
    path = write_json(args.out, {"benchmark": "kernel", "precision": args.precision, "arch": runtime.arch,
                                 "machine": machine(), "load": _uptime(), "before": args.before,
                                 "calls": call_records, "results": records})
    print(f"wrote {path}")


if __name__ == "__main__":
    main()
