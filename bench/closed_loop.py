"""Plant-steps per second of the closed loop for every kernel source, against the machine's roof.

    python bench/closed_loop.py [--quick] [--out bench/results/closed_loop.json] [--baseline OTHER.json]

The fd source with update_every = 1 (the paper's setting) for B plants at once, N = 101, 201
and 401, f64 and f32; then, at B = 1000 and N = 101 (f64), the other sources beside it, each
timed alternately with the fd loop in the same process (best of three): the margin's perturbed
loop (eps = 0.1, half the plants relative, half a smooth shape), the open loop, the frozen kernel
and a supplied kernel (the FD solve as a Python callable, every 10 steps); and, where the checkout
has plant classes, the transport class's fd, exact and open loops on its benchmark plants.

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

The built-in ``seed`` scenario end to end (B = 1, 50000 steps; the seed's code took 297 s)
closes the run.  The script uses only the public API, so it runs on an older checkout too
(``PYTHONPATH=<it>``); ``--baseline`` prints that run's figures beside this one's.
"""

from __future__ import annotations

import argparse
import json
import os
import time

import numpy as np

import tisim
from tisim.experiments.timing import machine, print_table, write_json
from tisim.loop.closed_loop import ClosedLoop, Perturbation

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


def _loop(nx: int, batch: int, **options) -> ClosedLoop:
    lam = tisim.families.chebyshev(nx, np.linspace(8.5, 9.5, batch))
    return ClosedLoop(tisim.Grid(nx, dt=min(1e-5, 0.4 / (nx - 1) ** 2)), lam, scheme="seed", quadrature="seed",
                      log_every=100, field_plants=min(batch, 8), **options)


def _sources(nx: int, batch: int) -> dict:
    x = np.linspace(0, 1, nx)
    phi = np.repeat(np.tril(np.outer(x, np.cos(0.5 * np.pi * x)))[None], batch, axis=0)
    return {"fd": {}, "perturbed": {"perturbation": Perturbation(eps=np.full(batch, 0.1),
                                                                 relative=np.arange(batch) % 2 == 0, fields=phi)},
            "open": {"source": "open"}, "frozen": {"source": "frozen"},
            "supplied": {"source": "neural", "kernel_function": tisim.solve_kernel, "update_every": 10}}


def _transport_loops(nx: int, batch: int) -> dict:
    """The transport class's loops (fd, exact, open) on its benchmark plants, where the checkout has plant classes."""
    if not hasattr(tisim, "PLANT_NAMES"):
        return {}
    beta = 5.0 * np.cos(np.linspace(2.7, 3.2, batch)[:, None] * np.arccos(np.linspace(0, 1, nx)))
    common = dict(plant="transport", lambda_hat0=1.0, u0=1.0, gain=2.5, lambda_bar=2.5, log_every=100,
                  field_plants=min(batch, 8))
    return {f"transport {name}": ClosedLoop(tisim.Grid(nx, dt=5e-4, pde="transport"), beta, source=name,
                                               **common) for name in ("fd", "exact", "open")}


def rates(loops: dict, batch: int, budget_s: float) -> dict:
    """Best-of-three plant-steps/s of each loop, timed alternately."""
    steps = {}
    for name, loop in loops.items():
        loop.run(20)  # compile, warm up
        probe = 20
        start = time.perf_counter()
        loop.run(probe)
        steps[name] = max(20, int(budget_s * batch * probe / (time.perf_counter() - start) / batch))
    best = {name: float("inf") for name in loops}
    for _ in range(3):
        for name, loop in loops.items():
            start = time.perf_counter()
            loop.run(steps[name])
            best[name] = min(best[name], time.perf_counter() - start)
    return {name: batch * steps[name] / best[name] for name in loops}


def main() -> None:
    parser = argparse.ArgumentParser(description=__doc__.splitlines()[0])
    parser.add_argument("--quick", action="store_true", help="N = 101 only, B up to 100, shorter runs")
    parser.add_argument("--out", default="bench/results/closed_loop.json")
    parser.add_argument("--baseline", default=None, help="a JSON this script wrote for another checkout")
    args = parser.parse_args()
    baseline = json.loads(open(args.baseline).read()) if args.baseline else {}
    before = {(r["precision"], r["nx"], r["batch"]): r for r in baseline.get("results", [])}
    sizes = [101] if args.quick else [101, 201, 401]
    batches = [1, 100] if args.quick else [1, 100, 1000]
    budget = 0.1 if args.quick else 0.4
    rows, records = [], []
    for precision in ("f64", "f32"):
        tisim.init(arch="cpu", precision=precision)
        dtype = np.float64 if precision == "f64" else np.float32
        for nx in sizes:
            flops = FLOPS_PER_CELL * nx * (nx - 1) / 2
            for batch in batches:
                roof = matmul_rate(dtype, repeats=3)
                rate = rates({"fd": _loop(nx, batch)}, batch, budget)["fd"]
                roof = (roof + matmul_rate(dtype, repeats=3)) / 2
                fraction = rate * flops / 1e9 / roof
                records.append({"precision": precision, "nx": nx, "batch": batch, "roof_gflops": roof,
                                "plant_steps_per_s": rate, "roof_fraction": fraction})
                old = before.get((precision, nx, batch))
                rows.append([precision, nx, batch, f"{rate:.3g}", f"{100 * fraction:.1f}%",
                             "-" if old is None else f"{old['plant_steps_per_s']:.3g}",
                             "-" if old is None else f"{100 * old['roof_fraction']:.1f}%", f"{roof:.0f}"])
    load = os.getloadavg()
    print(f"fd kernel every step; {FLOPS_PER_CELL} flops per triangle cell per plant-step; roof = numpy"
          f" 2000 x 2000 matrix product, same precision, same process; load average {load[0]:.1f} / {load[1]:.1f}")
    print_table(["prec", "N", "B", "plant-steps/s", "% roof", "baseline ps/s", "baseline % roof", "roof GFLOP/s"], rows)

    tisim.init(arch="cpu", precision="f64")
    batch = 100 if args.quick else 1000
    loops = {name: _loop(101, batch, **options) for name, options in _sources(101, batch).items()}
    loops.update(_transport_loops(101, batch))
    by_source = rates(loops, batch, budget)
    old_sources = baseline.get("sources", {})
    source_rows = [[name, f"{rate:.3g}", f"{by_source['fd'] / rate:.2f}",
                    "-" if name not in old_sources else f"{old_sources[name]:.3g}",
                    "-" if name not in old_sources else f"{old_sources['fd'] / old_sources[name]:.2f}"]
                   for name, rate in by_source.items()]
    print(f"\nEvery kernel source, B = {batch}, N = 101, f64 (cost x fd: the reaction-diffusion fd loop's rate over"
          " this one's; transport: its benchmark loop, dt = 5e-4)")
    print_table(["source", "plant-steps/s", "cost x fd", "baseline ps/s", "baseline cost x fd"], source_rows)

    seed_wall = float("inf")
    for _ in range(3):
        start = time.perf_counter()
        seed = tisim.simulate("seed")
        seed_wall = min(seed_wall, time.perf_counter() - start)
    print(f"\nseed scenario (B = 1, 50000 steps): {seed_wall:.2f} s wall, best of 3"
          + (f" (baseline {baseline['seed_scenario_wall_s']:.2f} s)" if "seed_scenario_wall_s" in baseline else "")
          + f"; final ||u|| = {seed.summary['final_u_l2'][0]:.4g}")
    path = write_json(args.out, {"benchmark": "closed_loop", "machine": machine(), "flops_per_cell": FLOPS_PER_CELL,
                                 "load_average": load, "results": records, "sources": by_source,
                                 "seed_scenario_wall_s": seed_wall})
    print(f"wrote {path}")


if __name__ == "__main__":
    main()
