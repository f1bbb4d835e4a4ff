"""Architectures x grids x plant families: each model (trained at its own N) against the FD kernel on
plants it never saw, at N = 51, 101 and 201 (resolution transfer), with the forward-pass time.

``run_operators({"deeponet": DIR, "fno": DIR}, out)`` writes ``operators.json`` and ``report.md``.
For every grid and family the test pairs come from the FD adaptive loop run at that grid
(the recipe's scheme and sums, unseen plant seeds), sampled through the early transient
and after it; the FD kernel of the loop's lambda_hat is the reference.  Models load through
:func:`tisim.neural.operator.load_operator` and run on each grid through
:meth:`tisim.neural.base.TriangleModel.packed_on_grid` (a DeepONet reads lambda_hat at its own
sensors and evaluates its trunk at the new grid's points; an FNO runs on the new grid itself).
"""

from __future__ import annotations

import copy
import json
import time
from pathlib import Path

import numpy as np

from ..core.outputs import OutputFolder
from ..data.generate import RECIPES, generate
from ..data.store import KernelStore
from ._report import fmt

__all__ = ["run_operators", "FAMILIES", "TRUTHS"]

#: never-seen plants of each family (seeds no recipe uses); the sweep's Chebyshev range
FAMILIES = {
    "chebyshev": {"lambda": {"family": "chebyshev", "amplitude": 25.0, "offset": 25.0}, "g_range": [8.0, 10.0],
                  "seed": 901},
    "random_smooth": {"lambda": {"family": "random_smooth", "modes": 8, "bound": 50.0, "mean": 25.0}, "seed": 902},
    "constant": {"lambda": {"family": "constant", "c": 25.0}, "c_range": [-20.0, 50.0], "seed": 903},
}


#: the reference kernel of each grid: the seed's scheme and sums, or the second-order scheme
TRUTHS = {"seed": {"scheme": "seed", "quadrature": "seed"},
          "second_order": {"scheme": "second_order", "quadrature": "trapezoid"}}


def _test_store(root: Path, family: str, nx: int, plants: int, t_end: float, truth: str = "seed") -> KernelStore:
    """Pairs every T/20 and every 100 steps through t < T/50 from the FD loops of ``plants`` unseen plants,
    the loop and the stored kernels from the scheme ``truth``."""
    recipe = copy.deepcopy(RECIPES["broad"]["parts"][0])
    recipe["kernel"] = {**recipe.get("kernel", {}), **TRUTHS[truth]}
    recipe["plant"] = {**FAMILIES[family], "plants": plants}
    dt = min(1e-5, 0.4 / (nx - 1) ** 2)  # 1e-5 through N = 201; within the FTCS bound dx^2/2 beyond
    recipe["grid"] = {"nx": nx, "dt": dt, "t_end": t_end}
    steps = round(t_end / dt)
    recipe["dataset"] = {"sample_every": max(1, steps // 20), "early_until": t_end / 50,
                         "early_every": max(1, min(100, steps // 200)), "chunk_rows": 256}
    name = f"{family}-{nx}.zarr" if truth == "seed" else f"{family}-{nx}-{truth}.zarr"
    return KernelStore(generate(recipe, root / name).path)


def _errors(model, store: KernelStore) -> dict:
    import torch

    from ..neural.training import relative_triangle_error

    lam = torch.as_tensor(store.lambda_hat(), dtype=torch.float32)
    k = torch.as_tensor(store.kernels_packed(), dtype=torch.float32)
    relative, sup = [], []
    step = min(64, model.rows_per_pass(lam.shape[-1]))
    with torch.inference_mode():
        for i in range(0, len(lam), step):
            k_hat = model.packed_on_grid(lam[i:i + step])
            relative.append(relative_triangle_error(k_hat, k[i:i + step]))
            sup.append((k_hat - k[i:i + step]).abs().amax(-1))
    values, sups = torch.cat(relative).numpy().astype(np.float64), torch.cat(sup).numpy()
    return {"mean": float(values.mean()), "median": float(np.median(values)), "p90": float(np.quantile(values, 0.9)),
            "max": float(values.max()), "sup": float(sups.max()), "count": int(values.size)}


def _timing(model, nx: int, batch: int, budget_s: float = 0.3) -> float:
    """Seconds per kernel of the forward pass of ``batch`` kernels on the grid of nx points (in passes
    of at most :meth:`~tisim.neural.base.TriangleModel.rows_per_pass` kernels, as the loop runs them)."""
    import torch

    step = min(batch, model.rows_per_pass(nx))
    lam = torch.full((step, nx), 25.0)
    passes = -(-batch // step)
    with torch.inference_mode():
        model.packed_on_grid(lam)
        calls, started = 0, time.perf_counter()
        while calls < 3 or time.perf_counter() - started < budget_s:
            for _ in range(passes):
                model.packed_on_grid(lam)
            calls += 1
    return (time.perf_counter() - started) / calls / (passes * step)


def run_operators(models: dict, out_dir: str | Path = "runs/operators", *, grids=(51, 101, 201), plants: int = 8,
                  t_end: float = 0.5, truth: str = "seed", log=print) -> dict:
    """The architecture x grid x family table for ``models`` (name -> model directory); see the module.
    ``truth``: the reference kernel (:data:`TRUTHS`): ``"second_order"`` for models trained on a
    second-order recipe (their accuracy across grids), ``"seed"`` for the paper's scheme."""
    if truth not in TRUTHS:
        raise ValueError(f"truth must be one of {sorted(TRUTHS)}, got {truth!r}")
    out = Path(out_dir)
    folder = OutputFolder(out)
    folder.claim(["operators.json", "report.md"])
    out.mkdir(parents=True, exist_ok=True)
    import torch

    from ..neural.operator import load_operator

    loaded = {name: load_operator(directory, device=torch.device("cpu")).model for name, directory in models.items()}
    rows = []
    for nx in grids:
        for family in FAMILIES:
            log(f"operators: {family} plants at N = {nx}")
            store = _test_store(out / "data", family, nx, plants, t_end, truth)
            for name, model in loaded.items():
                rows.append({"model": name, "kind": model.architecture.kind, "trained_nx": model.nx, "nx": nx,
                             "family": family, **_errors(model, store)})
        for name, model in loaded.items():
            b1, b256 = _timing(model, nx, 1), _timing(model, nx, 256)
            for row in rows:
                if row["model"] == name and row["nx"] == nx:
                    row.update(us_per_kernel_b1=1e6 * b1, us_per_kernel_b256=1e6 * b256)
    report = {"models": {k: str(v) for k, v in models.items()}, "grids": list(grids), "plants_per_family": plants,
              "t_end": t_end, "truth": truth,
              "rows": rows}
    folder.write_text("operators.json", json.dumps(report, indent=2))
    folder.write_text("report.md", _markdown(report))
    return report


def _markdown(report: dict) -> str:
    lines = ["# Architectures x grids x families", "",
             f"{report['plants_per_family']} unseen plants per family, lambda_hat along each one's FD adaptive loop "
             f"(early transient and after); relative L2 on the triangle and sup-norm error vs the FD kernel "
             f"({report.get('truth', 'seed')} scheme) at that grid;"
             " forward pass per kernel on this machine's CPU (shared; timings inflated)", "",
             "| model | trained N | N | family | mean | median | p90 | max | sup | us/kernel B=1 | us/kernel B=256 |",
             "|---|---|---|---|---|---|---|---|---|---|---|"]
    for r in report["rows"]:
        lines.append(f"| {r['model']} | {r['trained_nx']} | {r['nx']} | {r['family']} | {r['mean']:.2%} | "
                     f"{r['median']:.2%} | {r['p90']:.2%} | {r['max']:.2%} | {fmt(r['sup'], '.3g')} | "
                     f"{fmt(r.get('us_per_kernel_b1'), '.3g')} | {fmt(r.get('us_per_kernel_b256'), '.3g')} |")
    return "\n".join(lines) + "\n"
