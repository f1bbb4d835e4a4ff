"""The paper's timing table redone: per-kernel time of the seed's Python loop, numpy, the Taichi
sweep and the DeepONet forward pass, and the whole seed scenario with fd against neural.

    python bench/kernel_vs_operator.py [--quick] [--model MODEL_DIR] [--out bench/results/kernel_vs_operator.json]

``--model`` (a model trained for N = 101) adds the whole-run comparison; without it only
the per-kernel table is measured.  Numbers are reported as they come out, including
where the operator is slower than the solver.
"""

from __future__ import annotations

import argparse

import tisim
from tisim.experiments.timing import kernel_timing_table, machine, print_table, write_json


def _us(value):
    return None if value is None else value * 1e6


def main() -> None:
    parser = argparse.ArgumentParser(description=__doc__.splitlines()[0])
    parser.add_argument("--quick", action="store_true")
    parser.add_argument("--model", default=None, help="trained N = 101 model for the whole-run comparison")
    parser.add_argument("--out", default="bench/results/kernel_vs_operator.json")
    args = parser.parse_args()
    import torch

    torch.set_num_threads(2)
    tisim.init(arch="cpu", precision="f64")
    rows = kernel_timing_table(budget_s=0.1 if args.quick else 0.3,
                               spacings=(0.05, 0.01) if args.quick else (0.05, 0.01, 0.005))
    print("Per-kernel time in us (Taichi CPU f64; DeepONet torch f32 on", rows[0]["device"], ")")
    print_table(["dx", "N", "B", "python loop", "numpy", "taichi", "deeponet paper", "deeponet light",
                 "taichi / deeponet-light"],
                [[r["dx"], r["nx"], r["batch"], _us(r["python_loop_s"]), _us(r["numpy_s"]), _us(r["taichi_s"]),
                  _us(r["deeponet_paper_s"]), _us(r["deeponet_light_s"]), r["taichi_s"] / r["deeponet_light_s"]]
                 for r in rows])
    whole = {}
    if args.model:
        neural_kernel = {"source": "neural", "model": args.model}
        for kernel in ({}, neural_kernel):  # compile both loops first: time the runs, not the JIT
            tisim.simulate("seed", kernel=kernel, grid={"t_end": 0.001})
        fd = tisim.simulate("seed")
        neural = tisim.simulate("seed", kernel=neural_kernel)
        whole = {"fd_wall_s": fd.summary["wall_s"], "neural_wall_s": neural.summary["wall_s"],
                 "fd_final_u_l2": fd.summary["final_u_l2"][0], "neural_final_u_l2": neural.summary["final_u_l2"][0]}
        print(f"seed scenario, 50000 steps: fd {whole['fd_wall_s']:.2f} s, neural {whole['neural_wall_s']:.2f} s"
              " (the paper: 297 s and 73.7 s)")
    print(f"wrote {write_json(args.out, {'benchmark': 'kernel_vs_operator', 'machine': machine(), 'table': rows, 'whole_run': whole})}")


if __name__ == "__main__":
    main()
