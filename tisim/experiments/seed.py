"""The paper's seed experiment, end to end.

``run_seed_experiment`` (``tisim experiment seed``): the open loop, the adaptive loop with the
FD kernel, the ``seed`` dataset, training (default CPU configuration ``light``), the adaptive
loop with the neural kernel on the unseen g = 9 plant, and the kernel timing table; Rerun
recordings of each loop and ``report.md`` / ``report.json`` that put each figure beside the
paper's.  Every step is resumable: the dataset and the training continue where they stopped.
"""

from __future__ import annotations

import json
import time
from pathlib import Path

import numpy as np

from ..data.generate import generate
from ..loop.simulate import simulate
from ._report import fmt
from .timing import kernel_timing_table

__all__ = ["run_seed_experiment", "PAPER"]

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
    from ..viz.recording import record_simulation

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
    from ..neural.training import train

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


def _markdown(report: dict) -> str:
    o, f, n, t = report["open_loop"], report["fd"], report["neural"], report["timings"]
    d, tr = report["dataset"], report["training"]
    test = tr["test"] or {}
    lines = [
        "# tisim seed experiment" + (" (quick)" if report["quick"] else ""),
        "",
        "| figure | tisim | paper / SPEC |",
        "|---|---|---|",
        f"| open loop ||u||, t = 0 -> {o['t_end']} | {fmt(o['u_l2_t0'])} -> {fmt(o['final_u_l2'])} (x{fmt(o['growth_factor'], '.3g')}) | unstable |",
        f"| FD loop ||u|| at t = 0.5 | {fmt(f['u_l2_t05'])} | 7.77e-4 |",
        f"| FD loop max|u| at t = 0.5 | {fmt(f['u_max_t05'])} | 1.24e-3 |",
        f"| FD loop ||lambda - lambda_hat|| at t = 0.5 | {fmt(f['lambda_err_t05'])} | 28.13 |",
        f"| FD loop ||u|| at t = {f['t_end']} | {fmt(f['final_u_l2'])} | ~1e-12 at t = 1 |",
        f"| max lambda_hat (no projection) | {fmt(f['max_lambda_hat'], '.3g')} | about 92 |",
        f"| neural loop ||u|| at t = {n['t_end']} | {fmt(n['final_u_l2'])} | regulated to 0 |",
        f"| neural kernel rel. L2 along the g = 9 path (mean / max) | {n['kernel_rel_l2_mean']:.3%} / {n['kernel_rel_l2_max']:.3%} | under 3% |",
        f"| test split rel. L2 (mean / median / max) | {fmt(test.get('mean'), '.3%')} / {fmt(test.get('median'), '.3%')} / {fmt(test.get('max'), '.3%')} | under 3% |",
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
        lines.append(f"| {r['dx']} | {r['nx']} | {r['batch']} | " + " | ".join(fmt(None if c is None else c * 1e6, ".3g") for c in cells) + " |")
    lines += ["", "## Timings (s)", "", "| step | s |", "|---|---|"]
    lines += [f"| {k} | {v:.2f} |" for k, v in t.items()]
    lines += ["", "Recordings: " + ", ".join(report["recordings"]) + " (open with `rerun FILE.rrd`)", ""]
    return "\n".join(lines)
