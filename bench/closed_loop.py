"""Plant-steps per second of the full adaptive loop (kernel swept every step) against the machine's roof.

    python bench/closed_loop.py [--quick] [--out bench/results/closed_loop.json]

The fd backend with update_every = 1 (the paper's setting) for B plants at once, N = 101, 201
and 401, f64 and f32, on both loop paths, timed alternately in the same process (best of
three): ``plant``, one plant per thread (the path before the SIMD work), and ``simd``, groups
of plants across vector lanes (:mod:`tisim.loop.simd`).

Roof: the flop rate of a numpy 2000 x 2000 matrix product in the same precision, measured in
the same process right before and right after each row (best of three each; the row uses their
mean, since the shared machines' load drifts within a run).  Each plant-step is counted
as 7 flops per triangle cell, N (N - 1) / 2 cells: the sweep's update
``k[i+1, j] = -k[i-1, j] + (k[i, j-1] + k[i, j+1]) f_j`` (an add, a multiply, a subtract), the
forward integral's ``t += k[i+1, j] u_j`` (a multiply and an add) and the adjoint share's
``A_j += k[i, j] w_i`` (a multiply and an add), all in the one pass over a row.  The O(N) work
per step (update law, FTCS step, control law, about 25 flops a node: 7% more at N = 101) is
not counted, so the fraction is a lower bound.  The roof is a matrix product's: fused
multiply-adds at full vector width, which the loop cannot use (fast_math is off, for the bits).

A numpy loop (:func:`tisim.testing.reference.closed_loop_numpy`, one plant) and the built-in
``seed`` scenario end to end (B = 1, 50000 steps; the seed's code took 297 s) close the run.
"""

from __future__ import annotations

import argparse
import os
import time

import numpy as np

import tisim
from tisim.experiments.timing import machine, print_table, write_json
from tisim.loop.closed_loop import ClosedLoop
from tisim.testing import reference

FLOPS_PER_CELL = 7


def matmul_rate(dtype, size: int = 2000, repeats: int = 5) -> float:
    """Flop rate (GFLOP/s) of numpy's size x size matrix product, best of ``repeats``."""
    rng = np.random.default_rng(0)
    a, b = rng.random((size, size)).astype(dtype), rng.random((size, size)).astype(dtype)
    best = float("inf")
    for _ in range(repeats):
        start = time.perf_counter()
        a @ b
        best = min(best, time.perf_counter() - start)
    return 2 * size**3 / best / 1e9


def time_loop(loop: ClosedLoop, path: str, steps: int) -> float:
    os.environ["TISIM_LOOP"] = path
    start = time.perf_counter()
    loop.run(steps)
    return time.perf_counter() - start


def measure(nx: int, batch: int, budget_s: float) -> dict:
    """Best-of-three plant-steps/s of both paths, timed alternately."""
    lam = tisim.families.chebyshev(nx, np.linspace(8.5, 9.5, batch))
    loop = ClosedLoop(tisim.Grid(nx, dt=min(1e-5, 0.4 / (nx - 1) ** 2)), lam, scheme="seed", quadrature="seed",
                      log_every=100, field_plants=min(batch, 8))
    rates = {}
    for path in ("plant", "simd"):
        time_loop(loop, path, 20)  # compile, warm up
        probe = max(20, int(2e6 / (batch * nx * nx)))
        rates[path] = batch * probe / time_loop(loop, path, probe)
    steps = {path: max(20, int(budget_s * rate / batch)) for path, rate in rates.items()}
    best = {path: float("inf") for path in rates}
    for _ in range(3):
        for path in rates:
            best[path] = min(best[path], time_loop(loop, path, steps[path]))
    return {path: batch * steps[path] / best[path] for path in rates}


def main() -> None:
    parser = argparse.ArgumentParser(description=__doc__.splitlines()[0])
    parser.add_argument("--quick", action="store_true", help="N = 101 only, B up to 100, shorter runs")
    parser.add_argument("--out", default="bench/results/closed_loop.json")
    args = parser.parse_args()
    previous = os.environ.get("TISIM_LOOP")
    sizes = [101] if args.quick else [101, 201, 401]
    batches = [1, 10, 100] if args.quick else [1, 10, 100, 1000]
    budget = 0.1 if args.quick else 0.4
    rows, records = [], []
    try:
        for precision in ("f64", "f32"):
            tisim.init(arch="cpu", precision=precision)
            dtype = np.float64 if precision == "f64" else np.float32
            for nx in sizes:
                flops = FLOPS_PER_CELL * nx * (nx - 1) / 2
                for batch in batches:
                    before = matmul_rate(dtype, repeats=3)
                    rate = measure(nx, batch, budget)
                    roof = (before + matmul_rate(dtype, repeats=3)) / 2
                    old, new = rate["plant"], rate["simd"]
                    records.append({"precision": precision, "nx": nx, "batch": batch, "roof_gflops": roof,
                                    "plant_steps_per_s": {"plant": old, "simd": new},
                                    "roof_fraction": {"plant": old * flops / 1e9 / roof,
                                                      "simd": new * flops / 1e9 / roof}})
                    rows.append([precision, nx, batch, old, new, new / old, f"{100 * old * flops / 1e9 / roof:.1f}%",
                                 f"{100 * new * flops / 1e9 / roof:.1f}%", new * flops / 1e9, roof])
    finally:
        if previous is None:
            os.environ.pop("TISIM_LOOP", None)
        else:
            os.environ["TISIM_LOOP"] = previous
    print(f"Full adaptive loop, fd kernel every step; {FLOPS_PER_CELL} flops per triangle cell per plant-step;"
          " roof = numpy 2000 x 2000 matrix product, same precision, same process")
    print_table(["prec", "N", "B", "plant path ps/s", "simd path ps/s", "x", "plant % roof", "simd % roof",
                 "simd GFLOP/s", "roof GFLOP/s"], rows)
    tisim.init(arch="cpu", precision="f64")
    steps, nx = (50 if args.quick else 200), 101
    start = time.perf_counter()
    reference.closed_loop_numpy(tisim.families.chebyshev(nx, 9.0), np.full(nx, 25.0), np.full(nx, 20.0), gain=50.0,
                                dt=1e-5, steps=steps)
    numpy_rate = steps / (time.perf_counter() - start)
    seed_wall = float("inf")
    for _ in range(2):
        seed_start = time.perf_counter()
        seed = tisim.simulate("seed")
        seed_wall = min(seed_wall, time.perf_counter() - seed_start)
    print(f"numpy loop (one plant, N = 101, f64): {numpy_rate:.3g} plant-steps/s")
    print(f"seed scenario (B = 1, 50000 steps): {seed_wall:.2f} s wall, {seed.summary['wall_s']:.2f} s in the loop"
          f" (the seed's code: 297 s); final ||u|| = {seed.summary['final_u_l2'][0]:.4g}")
    path = write_json(args.out, {"benchmark": "closed_loop", "machine": machine(), "flops_per_cell": FLOPS_PER_CELL,
                                 "results": records, "numpy_plant_steps_per_s": numpy_rate,
                                 "seed_scenario_wall_s": seed_wall, "seed_scenario_loop_s": seed.summary["wall_s"]})
    print(f"wrote {path}")


if __name__ == "__main__":
    main()
