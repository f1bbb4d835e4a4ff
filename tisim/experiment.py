"""End-to-end experiments: the paper's seed experiment and a plant sweep none of the seed's code can run.

``run_seed_experiment`` (``tisim experiment seed``): the open loop, the adaptive loop with the
FD kernel, the ``seed`` dataset, training (default CPU configuration ``light``), the adaptive
loop with the neural kernel on the unseen g = 9 plant, and the kernel timing table; Rerun
recordings of each loop and ``report.md`` / ``report.json`` that put each figure beside the
paper's.  Every step is resumable: the dataset and the training continue where they stopped.

``run_sweep`` (``tisim experiment sweep``): many unseen plants (g across [8, 10] and the random
smooth family) at once with the fd, neural and frozen kernels.
"""

from __future__ import annotations

import json
import time
from pathlib import Path

import numpy as np

from .generate import generate
from .simulate import simulate

__all__ = ["run_seed_experiment", "run_sweep", "PAPER"]

#: SPEC section 4/5/6 figures the report compares against.
PAPER = {
    "fd_u_l2_t05": 7.77e-4, "fd_u_max_t05": 1.24e-3, "fd_lambda_err_t05": 28.13, "fd_u_l2_t1": 1e-12,
    "neural_kernel_rel_l2": 0.03, "fd_whole_run_s": 297.0, "neural_whole_run_s": 73.7,
    "dataset_s": 3600.0,
}


def _at(logs, name, t):
    index = int(np.argmin(np.abs(logs.time - t)))
    return float(logs.series(name)[index, 0]), float(logs.time[index])


def _write(out: Path, report: dict) -> None:
    (out / "report.json").write_text(json.dumps(report, indent=2, default=float))
    (out / "report.md").write_text(_markdown(report))


def run_seed_experiment(out_dir: str | Path = "runs/seed", *, quick: bool = False, config: str = "light",
                        recordings_dir: str | Path | None = None, max_train_minutes: float = 8.0,
                        log=print) -> dict:
    """Run the seed experiment end to end; returns the report (also written to out_dir)."""
    from .recording import record_simulation

    out = Path(out_dir)
    out.mkdir(parents=True, exist_ok=True)
    recordings = Path(recordings_dir) if recordings_dir is not None else Path("recordings")
    timings: dict[str, float] = {}
    started = time.perf_counter()
    report: dict = {"quick": quick, "config": config}

    def step(name):
        timings[name] = time.perf_counter() - step.last
        step.last = time.perf_counter()

    step.last = started
    record_s = 0.0

    log("1/6 open loop (U = 0)")
    open_run = simulate("seed", kernel={"backend": "open"}, grid={"t_end": 0.1 if quick else 0.5},
                        output={"field_plants": 1})
    step("open_loop_s")
    record_s += record_simulation(open_run, recordings / "seed-open.rrd")["record_s"]
    u = open_run.logs.series("u_l2")[:, 0]
    report["open_loop"] = {"t_end": open_run.summary["t_end"], "u_l2_t0": float(u[0]),
                           "final_u_l2": open_run.summary["final_u_l2"][0],
                           "growth_factor": float(u[-1] / u[0])}

    log("2/6 adaptive loop, FD kernel (the seed's scheme and sums)")
    fd = simulate("seed" if quick else "seed-T1", output={"field_plants": 1})
    step("fd_s")
    record_s += record_simulation(fd, recordings / "seed-fd.rrd")["record_s"]
    u05, _ = _at(fd.logs, "u_l2", 0.5)
    umax05, _ = _at(fd.logs, "u_max", 0.5)
    err05, _ = _at(fd.logs, "lambda_err_l2", 0.5)
    report["fd"] = {"t_end": fd.summary["t_end"], "final_u_l2": fd.summary["final_u_l2"][0],
                    "final_lambda_err_l2": fd.summary["final_lambda_err_l2"][0], "u_l2_t05": u05,
                    "u_max_t05": umax05, "lambda_err_t05": err05, "wall_s": fd.summary["wall_s"],
                    "max_lambda_hat": float(np.nanmax(fd.logs.lambda_hat))}

    log("3/6 dataset (recipe 'seed': 10 plants, g ~ U(8.5, 9.5), a pair every 100 steps)")
    dataset_overrides = {"plant": {"plants": 4}, "grid": {"t_end": 0.05}, "dataset": {"sample_every": 10}} if quick else {}
    data = generate("seed", out / ("data/seed-quick.zarr" if quick else "data/seed.zarr"), overrides=dataset_overrides)
    step("dataset_s")
    report["dataset"] = {"path": str(data.path), "pairs": data.rows, "wall_s": timings["dataset_s"],
                         "reused": data.new_batches == 0,  # made by an earlier run of the same recipe
                         "bytes_per_pair": data.bytes_on_disk / max(data.rows, 1)}

    log(f"4/6 training the DeepONet ('{'tiny' if quick else config}')")
    from .training import train

    model_dir = out / "models" / ("tiny-quick" if quick else config)
    metrics = train(data.path, "tiny" if quick else config, model_dir, epochs=3 if quick else None,
                    max_minutes=None if quick else max_train_minutes)
    step("train_s")
    report["training"] = {"name": "tiny" if quick else config, "model": str(model_dir), "epochs_done": metrics["epochs_done"],
                          "epochs_planned": metrics["epochs_planned"], "train_s": metrics["train_seconds"],
                          "epochs_this_run": metrics["epochs_this_call"],
                          "test": metrics["test"], "train": metrics["train"]}

    log("5/6 adaptive loop, neural kernel, unseen plant g = 9")
    neural_scenario = "seed" if quick else "seed-T1"
    neural = simulate(neural_scenario, kernel={"backend": "neural", "model": str(model_dir), "reference": True},
                      grid={"t_end": 0.05} if quick else {}, output={"field_plants": 1})
    step("neural_s")
    record_s += record_simulation(neural, recordings / "seed-neural.rrd")["record_s"]
    errors = neural.logs.kernel_error[:, 0]
    report["neural"] = {"t_end": neural.summary["t_end"], "final_u_l2": neural.summary["final_u_l2"][0],
                        "final_lambda_err_l2": neural.summary["final_lambda_err_l2"][0],
                        "kernel_rel_l2_mean": float(np.nanmean(errors)), "kernel_rel_l2_max": float(np.nanmax(errors)),
                        "wall_s": neural.summary["wall_s"], "diverged": bool(neural.summary["diverged"][0]),
                        "regulated": bool(neural.summary["final_u_l2"][0] is not None
                                          and neural.summary["final_u_l2"][0] < 1e-2 * report["open_loop"]["u_l2_t0"])}

    log("6/6 kernel timing table")
    from .timing import kernel_timing_table

    report["kernel_timing"] = kernel_timing_table(spacings=(0.05, 0.01) if quick else (0.05, 0.01, 0.005),
                                                  batches=(1,) if quick else (1, 256),
                                                  budget_s=0.05 if quick else 0.3,
                                                  python_max_nx=101 if quick else 201)
    step("timing_table_s")
    timings["recording_s"] = record_s
    timings["total_s"] = time.perf_counter() - started
    report["timings"] = timings
    report["recordings"] = [str(recordings / f"seed-{name}.rrd") for name in ("open", "fd", "neural")]
    report["paper"] = PAPER
    _write(out, report)
    return report


def _fmt(value, spec=".4g"):
    return "-" if value is None else format(value, spec)


def _markdown(report: dict) -> str:
    o, f, n, t = report["open_loop"], report["fd"], report["neural"], report["timings"]
    d, tr = report["dataset"], report["training"]
    test = tr["test"] or {}
    lines = [
        "# tisim seed experiment" + (" (quick)" if report["quick"] else ""),
        "",
        "| figure | tisim | paper / SPEC |",
        "|---|---|---|",
        f"| open loop ||u||, t = 0 -> {o['t_end']} | {_fmt(o['u_l2_t0'])} -> {_fmt(o['final_u_l2'])} (x{_fmt(o['growth_factor'], '.3g')}) | unstable |",
        f"| FD loop ||u|| at t = 0.5 | {_fmt(f['u_l2_t05'])} | 7.77e-4 |",
        f"| FD loop max|u| at t = 0.5 | {_fmt(f['u_max_t05'])} | 1.24e-3 |",
        f"| FD loop ||lambda - lambda_hat|| at t = 0.5 | {_fmt(f['lambda_err_t05'])} | 28.13 |",
        f"| FD loop ||u|| at t = {f['t_end']} | {_fmt(f['final_u_l2'])} | ~1e-12 at t = 1 |",
        f"| max lambda_hat (no projection) | {_fmt(f['max_lambda_hat'], '.3g')} | about 92 |",
        f"| neural loop ||u|| at t = {n['t_end']} | {_fmt(n['final_u_l2'])} | regulated to 0 |",
        f"| neural kernel rel. L2 along the g = 9 path (mean / max) | {n['kernel_rel_l2_mean']:.3%} / {n['kernel_rel_l2_max']:.3%} | under 3% |",
        f"| test split rel. L2 (mean / median / max) | {_fmt(test.get('mean'), '.3%')} / {_fmt(test.get('median'), '.3%')} / {_fmt(test.get('max'), '.3%')} | under 3% |",
        f"| dataset: {d['pairs']} pairs | {'reused from an earlier run' if d.get('reused') else format(d['wall_s'], '.1f') + ' s'}"
        " | over 1 hour (GPU) |",
        f"| training ({tr['name']}, {tr['epochs_done']}/{tr['epochs_planned']} epochs"
        f"{'' if tr.get('epochs_this_run', tr['epochs_done']) == tr['epochs_done'] else ', ' + str(tr['epochs_this_run']) + ' in this run'})"
        f" | {tr['train_s']:.0f} s | |",
        f"| whole adaptive run, FD kernel | {f['wall_s']:.2f} s ({f['t_end']} s simulated) | 297 s |",
        f"| whole adaptive run, neural kernel | {n['wall_s']:.2f} s ({n['t_end']} s simulated) | 73.7 s |",
        "",
        "## Kernel timing (per kernel, us)",
        "",
        "| dx | N | B | python loop | numpy | taichi | deeponet seed | deeponet light |",
        "|---|---|---|---|---|---|---|---|",
    ]
    for r in report["kernel_timing"]:
        cells = [r["python_loop_s"], r["numpy_s"], r["taichi_s"], r["deeponet_seed_s"], r["deeponet_light_s"]]
        lines.append(f"| {r['dx']} | {r['nx']} | {r['batch']} | " + " | ".join(_fmt(None if c is None else c * 1e6, ".3g") for c in cells) + " |")
    lines += ["", "## Timings (s)", "", "| step | s |", "|---|---|"]
    lines += [f"| {k} | {v:.2f} |" for k, v in t.items()]
    lines += ["", "Recordings: " + ", ".join(report["recordings"]) + " (open with `rerun FILE.rrd`)", ""]
    return "\n".join(lines)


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
    from .operator import load_operator
    from .recording import record_simulation

    nx = load_operator(model, device=None).model.nx
    out = Path(out_dir)
    out.mkdir(parents=True, exist_ok=True)
    recordings = Path(recordings_dir) if recordings_dir is not None else out
    half = plants // 2
    families = {
        "chebyshev": {"plant": {"lambda": {"family": "chebyshev", "amplitude": 25.0, "offset": 25.0},
                                "g_range": [8.0, 10.0], "seed": 11, "plants": plants - half}},
        "random_smooth": {"plant": {"lambda": {"family": "random_smooth", "modes": 8, "bound": 50.0, "mean": 25.0},
                                    "seed": 12, "plants": half}},
    }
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
                     f"{_fmt(q['0.1'], '.3g')} / {_fmt(q['0.5'], '.3g')} / {_fmt(q['0.9'], '.3g')} | {kernel} | {e['wall_s']:.1f} |")
    (out / "report.md").write_text("\n".join(lines) + "\n")
    return report


def _quantiles(values: np.ndarray, qs=(0.1, 0.5, 0.9)) -> dict | None:
    finite = values[np.isfinite(values)]
    return {str(q): float(np.quantile(finite, q)) for q in qs} if finite.size else None


def _sweep_entry(run) -> dict:
    """One sweep run's figures: regulated and diverged fractions, final ||u|| and kernel error spread."""
    final = np.array([np.inf if v is None else v for v in run.summary["final_u_l2"]])
    regulated = final < 1e-2 * run.logs.series("u_l2")[0]
    entry = {"plants": run.summary["plants"], "wall_s": run.summary["wall_s"],
             "plant_steps_per_s": run.summary["plant_steps_per_s"],
             "regulated_fraction": float(regulated.mean()),
             "diverged_fraction": float(np.mean(run.summary["diverged"])),
             "final_u_l2_quantiles": _quantiles(final) or {str(q): None for q in (0.1, 0.5, 0.9)},
             "worst_plant": int(np.argmax(np.nan_to_num(final, nan=np.inf)))}
    if run.logs.kernel_error is not None and np.isfinite(run.logs.kernel_error).any():
        errors = run.logs.kernel_error
        finite = np.isfinite(errors)
        counts = finite.sum(axis=0)  # a plant stopped at once has no finite entry: NaN, left out below
        per_plant = np.where(finite, errors, 0.0).sum(axis=0) / np.where(counts > 0, counts, np.nan)
        entry["kernel_rel_l2_quantiles"] = _quantiles(per_plant)
        entry["kernel_rel_l2_mean"] = float(np.nanmean(per_plant))
        entry["kernel_rel_l2_max"] = float(errors[finite].max())
    return entry
