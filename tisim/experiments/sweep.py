"""A plant sweep none of the seed's code can run (``tisim experiment sweep``).

Many unseen plants (g across [8, 10] and the random smooth family) at once with the fd,
neural and frozen kernels; one table of regulated fractions, final norms and kernel errors.
"""

from __future__ import annotations

import json
from pathlib import Path

import numpy as np

from ..loop.simulate import simulate
from ._report import fmt, quantiles

__all__ = ["run_sweep", "sweep_families"]


def sweep_families(plants: int) -> dict:
    """The sweep's two families as scenario overrides: half Chebyshev with g ~ U(8, 10) (training
    saw [8.5, 9.5]), half random smooth with |lambda| <= 50 (a family the seed model never saw)."""
    half = plants // 2
    return {
        "chebyshev": {"plant": {"lambda": {"family": "chebyshev", "amplitude": 25.0, "offset": 25.0},
                                "g_range": [8.0, 10.0], "seed": 11, "plants": plants - half}},
        "random_smooth": {"plant": {"lambda": {"family": "random_smooth", "modes": 8, "bound": 50.0, "mean": 25.0},
                                    "seed": 12, "plants": half}},
    }


def run_sweep(model: str | Path, out_dir: str | Path = "runs/sweep", *, plants: int = 1000, t_end: float = 1.0,
              neural_update_every: int = 10, recordings_dir: str | Path | None = None, log=print) -> dict:
    """Unseen plants (half Chebyshev g ~ U(8, 10), half random smooth) with fd, neural and frozen kernels.

    The grid is the model's; the neural kernel is refreshed every ``neural_update_every``
    steps (one batched forward pass for all plants), fd and frozen as their names say.
    Every plant's fields are logged (every 1000 steps), so the kernel error is measured on
    every plant and the recorded worst case is the worst of all.  ``sweep.json`` is
    rewritten after each of the six runs; started again with the same arguments, a sweep
    keeps the runs it had finished.
    """
    from ..neural.operator import load_operator
    from ..viz.recording import record_simulation

    nx = load_operator(model, device=None).model.nx
    out = Path(out_dir)
    out.mkdir(parents=True, exist_ok=True)
    recordings = Path(recordings_dir) if recordings_dir is not None else out
    families = sweep_families(plants)
    report: dict = {"plants": plants, "t_end": t_end, "model": str(model), "nx": nx,
                    "neural_update_every": neural_update_every, "results": {}}
    state = out / "sweep.json"
    if state.exists():
        try:
            earlier = json.loads(state.read_text())
        except (OSError, ValueError):
            earlier = {}
        if {k: earlier.get(k) for k in report if k != "results"} == {k: v for k, v in report.items() if k != "results"}:
            report["results"] = earlier.get("results", {})
    for family, overrides in families.items():
        if overrides["plant"]["plants"] == 0:
            continue
        for backend in ("fd", "neural", "frozen"):
            key = f"{family}/{backend}"
            if key in report["results"]:
                log(f"sweep: {key} done in an earlier run, kept")
                continue
            log(f"sweep: {family} x {overrides['plant']['plants']} plants, {backend} kernel")
            kernel = {"backend": backend, "scheme": "seed", "quadrature": "seed", "reference": backend == "neural"}
            if backend == "neural":
                kernel.update(model=str(model), update_every=neural_update_every)
            run = simulate("seed", grid={"t_end": t_end, "nx": nx}, kernel=kernel,
                           output={"log_every": 1000, "field_plants": overrides["plant"]["plants"]}, **overrides)
            entry = _sweep_entry(run)
            if backend == "neural":
                record_simulation(run, recordings / f"sweep-{family}-worst.rrd", plants=[entry["worst_plant"]])
            report["results"][key] = entry
            state.write_text(json.dumps(report, indent=2))
    lines = ["# tisim sweep", "", f"{plants} unseen plants to t = {t_end} on N = {nx}; neural kernel refreshed every"
             f" {neural_update_every} steps; regulated means final ||u|| < 1% of the initial; the kernel error is"
             " each plant's mean relative L2 error along its trajectory (every 1000 steps)", "",
             "| family / kernel | plants | regulated | diverged | final ||u|| p10 / p50 / p90 | kernel rel. L2 p50 / p90 / max | wall s |",
             "|---|---|---|---|---|---|---|"]
    for key, e in report["results"].items():
        q = e["final_u_l2_quantiles"]
        k = e.get("kernel_rel_l2_quantiles")
        kernel = f"{k['0.5']:.2%} / {k['0.9']:.2%} / {e['kernel_rel_l2_max']:.2%}" if k else "-"
        lines.append(f"| {key} | {e['plants']} | {e['regulated_fraction']:.1%} | {e['diverged_fraction']:.1%} | "
                     f"{fmt(q['0.1'], '.3g')} / {fmt(q['0.5'], '.3g')} / {fmt(q['0.9'], '.3g')} | {kernel} | {e['wall_s']:.1f} |")
    (out / "report.md").write_text("\n".join(lines) + "\n")
    return report


def _sweep_entry(run) -> dict:
    """One sweep run's figures: regulated and diverged fractions, final ||u|| and kernel error spread."""
    final = np.array([np.inf if v is None else v for v in run.summary["final_u_l2"]])
    regulated = final < 1e-2 * run.logs.series("u_l2")[0]
    entry = {"plants": run.summary["plants"], "wall_s": run.summary["wall_s"],
             "plant_steps_per_s": run.summary["plant_steps_per_s"],
             "regulated_fraction": float(regulated.mean()),
             "diverged_fraction": float(np.mean(run.summary["diverged"])),
             "final_u_l2_quantiles": quantiles(final) or {str(q): None for q in (0.1, 0.5, 0.9)},
             "worst_plant": int(np.argmax(np.nan_to_num(final, nan=np.inf)))}
    if run.logs.kernel_error is not None and np.isfinite(run.logs.kernel_error).any():
        errors = run.logs.kernel_error
        finite = np.isfinite(errors)
        counts = finite.sum(axis=0)  # a plant stopped at once has no finite entry: NaN, left out below
        per_plant = np.where(finite, errors, 0.0).sum(axis=0) / np.where(counts > 0, counts, np.nan)
        entry["kernel_rel_l2_quantiles"] = quantiles(per_plant)
        entry["kernel_rel_l2_mean"] = float(np.nanmean(per_plant))
        entry["kernel_rel_l2_max"] = float(errors[finite].max())
    return entry
