"""Plant-steps per second of the full adaptive loop (kernel recomputed every step), vs a numpy loop.

    python bench/closed_loop.py [--quick] [--out bench/results/closed_loop.json]

N = 101, f64, fd backend with update_every = 1 (the paper's setting), for B plants
at once.  The baseline is :func:`tisim.reference.closed_loop_numpy` (the same loop in
plain numpy, one plant at a time) run in the same process on a short horizon.  The
last line times the built-in ``seed`` scenario end to end (B = 1, 50000 steps; the
seed's code took 297 s).
"""

from __future__ import annotations

import argparse
import time

import numpy as np

import tisim
from tisim.experiments.timing import machine, print_table, write_json
from tisim.loop.closed_loop import ClosedLoop
from tisim.testing import reference


def main() -> None:
    parser = argparse.ArgumentParser(description=__doc__.splitlines()[0])
    parser.add_argument("--quick", action="store_true")
    parser.add_argument("--out", default="bench/results/closed_loop.json")
    args = parser.parse_args()
    tisim.init(arch="cpu", precision="f64")
    nx, dt = 101, 1e-5
    grid = tisim.Grid(nx, dt=dt)
    baseline_steps = 50 if args.quick else 200
    lam0 = tisim.families.chebyshev(nx, 9.0)
    numpy_wall = float("inf")
    for _ in range(2):
        start = time.perf_counter()
        reference.closed_loop_numpy(lam0, np.full(nx, 25.0), np.full(nx, 20.0), gain=50.0, dt=dt, steps=baseline_steps)
        numpy_wall = min(numpy_wall, time.perf_counter() - start)
    numpy_rate = baseline_steps / numpy_wall
    rows, records = [], []
    for batch in ([1, 10, 100] if args.quick else [1, 10, 100, 1000]):
        steps = max(200, (20000 if not args.quick else 4000) // batch)
        lam = tisim.families.chebyshev(nx, np.linspace(8.5, 9.5, batch))
        loop = ClosedLoop(grid, lam, scheme="seed", quadrature="seed", log_every=100, field_plants=min(batch, 8))
        loop.run(100)  # compile, warm up
        wall = float("inf")
        for _ in range(3):  # best of three: these machines are shared and noisy
            start = time.perf_counter()
            loop.run(steps)
            wall = min(wall, time.perf_counter() - start)
        rate = batch * steps / wall
        records.append({"batch": batch, "steps": steps, "wall_s": wall, "plant_steps_per_s": rate,
                        "numpy_plant_steps_per_s": numpy_rate, "speedup_vs_numpy": rate / numpy_rate,
                        "memory_per_plant_bytes": loop.memory_per_plant_bytes(steps)})
        rows.append([batch, steps, wall, rate, numpy_rate, rate / numpy_rate, rate * 5050 * 3 / 1e9])
    print("Full adaptive loop, N = 101, f64, fd kernel every step (numpy baseline: one plant, same process)")
    print_table(["B", "steps", "wall s", "plant-steps/s", "numpy plant-steps/s", "x numpy", "G cell-ops/s"], rows)
    seed_wall = float("inf")
    for _ in range(2):
        seed_start = time.perf_counter()
        seed = tisim.simulate("seed")
        seed_wall = min(seed_wall, time.perf_counter() - seed_start)
    print(f"seed scenario (B = 1, 50000 steps): {seed_wall:.2f} s wall, {seed.summary['wall_s']:.2f} s in the loop"
          f" (the seed's code: 297 s); final ||u|| = {seed.summary['final_u_l2'][0]:.4g}")
    path = write_json(args.out, {"benchmark": "closed_loop", "machine": machine(), "results": records,
                                 "seed_scenario_wall_s": seed_wall, "seed_scenario_loop_s": seed.summary["wall_s"]})
    print(f"wrote {path}")


if __name__ == "__main__":
    main()
