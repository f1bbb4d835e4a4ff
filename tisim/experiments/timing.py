"""The paper's kernel timing table, redone: Python loop, numpy, Taichi sweep and DeepONet forward pass.

Used by ``bench/kernel_vs_operator.py`` and by ``tisim experiment seed``.  Times are per
kernel (a call's time divided by the batch), minimum over repeats, measured in one run.
The DeepONet times do not depend on the weights, so untrained networks of each
architecture are timed at each grid.
"""

from __future__ import annotations

import json
import os
import platform
import time
from pathlib import Path

import numpy as np

from ..core import families
from ..core.files import atomic_write_text
from ..core.kernel import solve_kernel
from ..testing import reference

__all__ = ["best_time", "kernel_timing_table", "machine", "print_table", "write_json"]


def best_time(fn, *, budget_s: float = 0.3, min_repeats: int = 3, max_repeats: int = 1000) -> float:
    """Smallest wall time of one call of ``fn`` over repeats filling about ``budget_s`` (after a warm-up)."""
    fn()
    best, spent, repeats = float("inf"), 0.0, 0
    while repeats < min_repeats or (spent < budget_s and repeats < max_repeats):
        start = time.perf_counter()
        fn()
        elapsed = time.perf_counter() - start
        best, spent, repeats = min(best, elapsed), spent + elapsed, repeats + 1
    return best


def kernel_timing_table(*, spacings=(0.05, 0.01, 0.005), batches=(1, 256), architectures=("paper", "light"),
                        budget_s: float = 0.3, python_max_nx: int = 201) -> list[dict]:
    """One row per (dx, batch): seconds per kernel for each method (None where skipped)."""
    import torch

    from ..neural.operator import ARCHITECTURES, DeepONet, default_device

    device = default_device()
    rows = []
    for dx in spacings:
        nx = round(1 / dx) + 1
        models = {name: DeepONet(nx, ARCHITECTURES[name]).to(device).eval() for name in architectures}
        for batch in batches:
            lam = families.chebyshev(nx, np.linspace(8.5, 9.5, batch)) if batch > 1 else families.chebyshev(nx, 9.0)
            row = {"dx": dx, "nx": nx, "batch": batch, "device": str(device)}
            if nx <= python_max_nx:
                single = families.chebyshev(nx, 9.0)
                row["python_loop_s"] = best_time(lambda single=single: reference.kernel_python_loop(single), budget_s=budget_s,
                                                 min_repeats=1)
            else:
                row["python_loop_s"] = None
            row["numpy_s"] = best_time(lambda lam=lam: reference.kernel_numpy(lam, "seed"), budget_s=budget_s,
                                       min_repeats=1) / batch
            row["taichi_s"] = best_time(lambda lam=lam: solve_kernel(lam), budget_s=budget_s) / batch
            inputs = torch.as_tensor(np.atleast_2d(lam), dtype=torch.float32, device=device)
            for name, model in models.items():
                def forward(model=model, inputs=inputs):
                    with torch.no_grad():
                        out = model(inputs)
                    if device.type == "cuda":
                        torch.cuda.synchronize()
                    return out

                row[f"deeponet_{name}_s"] = best_time(forward, budget_s=budget_s) / batch
            rows.append(row)
    return rows


def machine() -> dict:
    """What the benchmark ran on (for its JSON)."""
    return {"python": platform.python_version(), "machine": platform.machine(), "cpus": os.cpu_count(),
            "processor": platform.processor()}


def write_json(path: str | Path, payload: dict) -> Path:
    """The benchmark's results as indented JSON (atomically replaced)."""
    return atomic_write_text(path, json.dumps(payload, indent=2))


def print_table(headers: list[str], rows: list[list]) -> None:
    """A markdown table of ``rows`` under ``headers``, numbers to three significant digits."""
    cells = [[str(h) for h in headers]] + [[_fmt(v) for v in row] for row in rows]
    widths = [max(len(r[i]) for r in cells) for i in range(len(headers))]
    for index, row in enumerate(cells):
        print("| " + " | ".join(c.rjust(w) for c, w in zip(row, widths, strict=True)) + " |")
        if index == 0:
            print("|" + "|".join("-" * (w + 2) for w in widths) + "|")


def _fmt(value) -> str:
    if value is None:
        return "-"
    if isinstance(value, float):
        if value == 0:
            return "0"
        if abs(value) >= 1000 or abs(value) < 0.01:
            return f"{value:.3g}"
        return f"{value:.3g}"
    return str(value)
