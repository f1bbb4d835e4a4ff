"""The device check's measurements (run by bench/device.sh): the loop, the batched solve, the operator.

    python bench/device.py --arch cuda --out DIR [--dry-run] [--tests-json FILE]

On the arch asked for (``cuda``; ``cpu`` for the CI-sized dry run, ``--dry-run``):

* the closed loop (fd kernel every step, N = 101, the SIMD path) at B = 1e3, 1e4, 1e5, f64 and
  f32: plant-steps/s and GFLOP/s at 7 flops per triangle cell (bench/closed_loop.py says why);
* the batched kernel solve, B = 1 ... 4096 (N = 101; the whole triangle, copied back to the host,
  and k(1, y) alone), f64 and f32;
* the DeepONet forward pass (torch f32, both architectures, untrained: the time does not depend
  on the weights) at the same B beside the Taichi sweep (:func:`tisim.experiments.timing.kernel_timing_table`).

Writes ``DIR/device.json`` and ``DIR/device.md`` (with the test stage's result when
``--tests-json`` names the file device.sh wrote).  Says so, in both, when Taichi fell back to
the CPU or torch has no CUDA.
"""

from __future__ import annotations

import argparse
import json
import shutil
import subprocess
import time
from pathlib import Path

import numpy as np

import tisim
from tisim.core import backend
from tisim.experiments.timing import best_time, kernel_timing_table, machine
from tisim.loop.closed_loop import ClosedLoop

FLOPS_PER_CELL = 7


def gpu_name() -> str | None:
    if shutil.which("nvidia-smi") is None:
        return None
    result = subprocess.run(["nvidia-smi", "--query-gpu=name,memory.total", "--format=csv,noheader"],
                            capture_output=True, text=True, check=False)
    return result.stdout.strip() or None


def loop_rows(arch: str, batches, steps_for, precisions=("f64", "f32"), nx: int = 101) -> list[dict]:
    rows = []
    for precision in precisions:
        runtime = tisim.init(arch=arch, precision=precision)
        for batch in batches:
            lam = tisim.families.chebyshev(nx, np.linspace(8.5, 9.5, batch))
            loop = ClosedLoop(tisim.Grid(nx, dt=1e-5), lam, scheme="seed", quadrature="seed", log_every=100,
                              field_plants=min(batch, 8))
            steps = steps_for(batch)
            start = time.perf_counter()
            loop.run(10)  # compile, warm up
            compile_s = time.perf_counter() - start
            wall = min(_timed(loop.run, steps) for _ in range(2))
            rate = batch * steps / wall
            rows.append({"precision": precision, "arch": runtime.arch, "nx": nx, "batch": batch, "steps": steps,
                         "wall_s": wall, "first_call_s": compile_s, "plant_steps_per_s": rate,
                         "gflops": rate * FLOPS_PER_CELL * nx * (nx - 1) / 2 / 1e9})
    return rows


def solve_rows(arch: str, batches, nx: int = 101, budget_s: float = 0.2) -> list[dict]:
    rows = []
    for precision in ("f64", "f32"):
        runtime = tisim.init(arch=arch, precision=precision)
        for batch in batches:
            lam = tisim.families.chebyshev(nx, np.linspace(8.5, 9.5, batch))
            full = best_time(lambda lam=lam: tisim.solve_kernel(lam), budget_s=budget_s)
            boundary = best_time(lambda lam=lam: tisim.solve_kernel_boundary(lam), budget_s=budget_s)
            rows.append({"precision": precision, "arch": runtime.arch, "nx": nx, "batch": batch,
                         "full_s": full, "boundary_s": boundary,
                         "full_gcell_s": batch * nx * (nx - 1) / 2 / full / 1e9})
    return rows


def operator_rows(arch: str, batches, budget_s: float = 0.2) -> list[dict]:
    tisim.init(arch=arch, precision="f32")
    return kernel_timing_table(spacings=(0.01,), batches=tuple(batches), budget_s=budget_s, python_max_nx=0)


def _timed(fn, *args) -> float:
    start = time.perf_counter()
    fn(*args)
    return time.perf_counter() - start


def markdown(report: dict) -> str:
    lines = [f"# Device check ({report['date']})", "", f"- asked for arch `{report['arch']}`; Taichi ran on"
             f" `{report['taichi_arch']}`; GPU: {report['gpu'] or 'none found'}; torch CUDA: {report['torch_cuda']}",
             f"- machine: {report['machine']}"]
    if report["arch"] == "cuda" and report["taichi_arch"] != "cuda":
        lines.append("- **Taichi fell back to the CPU: these are not GPU numbers.**")
    tests = report.get("tests")
    if tests:
        lines.append(f"- tests (`{tests['command']}`): exit {tests['rc']} in {tests['seconds']} s: {tests['summary']}")
    lines += ["", "## Closed loop (fd every step, N = 101, SIMD path)", "",
              "| prec | B | steps | plant-steps/s | GFLOP/s | first call s |", "|---|---|---|---|---|---|"]
    lines += [f"| {r['precision']} | {r['batch']} | {r['steps']} | {r['plant_steps_per_s']:.3g} | {r['gflops']:.3g} |"
              f" {r['first_call_s']:.2f} |" for r in report["loop"]]
    lines += ["", "## Batched kernel solve (N = 101; full triangle copied to the host, and k(1, y))", "",
              "| prec | B | full us/kernel | k(1,y) us/kernel | Gcell/s full |", "|---|---|---|---|---|"]
    lines += [f"| {r['precision']} | {r['batch']} | {1e6 * r['full_s'] / r['batch']:.3g} |"
              f" {1e6 * r['boundary_s'] / r['batch']:.3g} | {r['full_gcell_s']:.3g} |" for r in report["solve"]]
    lines += ["", "## DeepONet forward (torch f32) beside the Taichi sweep (f32), per kernel, N = 101", "",
              "| B | torch device | taichi us | deeponet paper us | deeponet light us |", "|---|---|---|---|---|"]
    lines += [f"| {r['batch']} | {r['device']} | {1e6 * r['taichi_s']:.3g} | {1e6 * r['deeponet_paper_s']:.3g} |"
              f" {1e6 * r['deeponet_light_s']:.3g} |" for r in report["operator"]]
    return "\n".join(lines) + "\n"


def main() -> None:
    parser = argparse.ArgumentParser(description=__doc__.splitlines()[0])
    parser.add_argument("--arch", choices=("cuda", "cpu"), default="cuda")
    parser.add_argument("--out", default="bench/results/device")
    parser.add_argument("--dry-run", action="store_true", help="CI-sized: small batches, short runs")
    parser.add_argument("--tests-json", default=None, help="the test stage's result, written by device.sh")
    args = parser.parse_args()
    import torch

    if args.dry_run:  # the test suite's compiled kernels (offline cache): f64 only, one loop size
        loop_batches, precisions, solve_batches, budget = (16,), ("f64",), (1, 16), 0.02
        steps_for = lambda batch: 20  # noqa: E731
    else:
        loop_batches, precisions = (1000, 10000, 100000), ("f64", "f32")
        solve_batches, budget = (1, 4, 16, 64, 256, 1024, 4096), 0.2
        steps_for = lambda batch: max(20, int(5e6 / batch))  # noqa: E731
    report = {"date": time.strftime("%Y-%m-%d %H:%M"), "arch": args.arch, "dry_run": args.dry_run,
              "gpu": gpu_name(), "torch_cuda": torch.cuda.is_available(), "machine": machine(),
              "flops_per_cell": FLOPS_PER_CELL}
    if args.tests_json and Path(args.tests_json).exists():
        report["tests"] = json.loads(Path(args.tests_json).read_text())
    report["loop"] = loop_rows(args.arch, loop_batches, steps_for, precisions)
    report["solve"] = solve_rows(args.arch, solve_batches, budget_s=budget)
    report["operator"] = operator_rows(args.arch, solve_batches, budget_s=budget)
    report["taichi_arch"] = backend.runtime().arch
    out = Path(args.out)
    out.mkdir(parents=True, exist_ok=True)
    (out / "device.json").write_text(json.dumps(report, indent=2))
    (out / "device.md").write_text(markdown(report))
    print(markdown(report))
    print(f"wrote {out / 'device.json'} and {out / 'device.md'}")


if __name__ == "__main__":
    main()
