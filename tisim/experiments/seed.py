"""The paper's seed experiment, end to end.

``run_seed_experiment`` (``tisim experiment seed``): the open loop, the adaptive loop with the
FD kernel, the dataset (the ``seed-varied`` recipe for the default configuration ``accurate``:
the paper's ``seed`` plants and loop, plants whose loop has another adaptation gain or u0 beside
them, the early transient sampled too; ``seed`` for ``light`` and ``paper``), training for the
plan's fixed number of epochs (one pinned torch thread, and torch's CPU kernels pinned to AVX2 by
:mod:`tisim.core.cpu_kernels`: the same weights on every run of one machine, idle or loaded), the adaptive loop with the neural kernel
on the unseen g = 9 plant, the margin, and the kernel timing table; Rerun recordings of each
loop and ``report.md`` / ``report.json`` that put each figure beside the paper's.  Every step is
resumable: the dataset and the training continue where they stopped.  ``max_train_minutes``
stops training early (the report says so, and its neural figures are not the plan's model's).
"""

from __future__ import annotations

import json
import time
from pathlib import Path

import numpy as np

from ..core.files import check_writable
from ..core.outputs import OutputFolder
from ..data.generate import generate, resolve_recipe
from ..errors import InputError
from ..loop.simulate import simulate
from ..neural.training import train
from ..viz.recording import record_simulation
from ._report import Clock, fmt
from .margin import run_margin
from .timing import kernel_timing_table

__all__ = ["run_seed_experiment", "PAPER"]

#: docs/math.md sections 4, 5, 6 figures the report compares against.
PAPER = {
    "fd_u_l2_t05": 7.77e-4, "fd_u_max_t05": 1.24e-3, "fd_lambda_err_t05": 28.13, "fd_u_l2_t1": 1e-12,
    "neural_kernel_rel_l2": 0.03, "fd_whole_run_s": 297.0, "neural_whole_run_s": 73.7,
    "dataset_s": 3600.0,
}


def _at(logs, name, t):
    index = int(np.argmin(np.abs(logs.time - t)))
    return float(logs.series(name)[index, 0]), float(logs.time[index])


def _write(out: Path, report: dict) -> None:
    folder = OutputFolder(out)
    folder.write_text("report.json", json.dumps(report, indent=2, default=float))
    folder.write_text("report.md", _markdown(report))


def _record(shots: OutputFolder, run, name: str) -> float:
    """Record ``run`` as ``name`` in the recordings folder (entered in its ledger); the seconds it took."""
    seconds = record_simulation(run, shots.folder / name)["record_s"]
    shots.adopt([shots.folder / name])
    return seconds


def _open_loop(quick: bool):
    run = simulate("seed", kernel={"source": "open"}, grid={"t_end": 0.1 if quick else 0.5}, output={"field_plants": 1})
    u = run.logs.series("u_l2")[:, 0]
    return run, {"t_end": run.summary["t_end"], "u_l2_t0": float(u[0]), "final_u_l2": run.summary["final_u_l2"][0],
                 "growth_factor": float(u[-1] / u[0])}


def _fd_loop(quick: bool):
    run = simulate("seed" if quick else "seed-T1", output={"field_plants": 1})
    return run, {"t_end": run.summary["t_end"], "final_u_l2": run.summary["final_u_l2"][0],
                 "final_lambda_err_l2": run.summary["final_lambda_err_l2"][0],
                 "u_l2_t05": _at(run.logs, "u_l2", 0.5)[0], "u_max_t05": _at(run.logs, "u_max", 0.5)[0],
                 "lambda_err_t05": _at(run.logs, "lambda_err_l2", 0.5)[0], "wall_s": run.summary["wall_s"],
                 "max_lambda_hat": float(np.nanmax(run.logs.lambda_hat))}


#: the dataset recipe each configuration trains on
RECIPE_OF = {"accurate": "seed-varied", "light": "seed", "paper": "seed"}


def _recipe_text(recipe: str) -> str:
    """What a recipe holds, read off its resolved form (the log line of step 3)."""
    config = resolve_recipe(recipe)
    sampling = config["dataset"]
    loops = f" in {len(config['parts'])} loops" if "parts" in config else ""
    early = (f" and every {sampling['early_every']} through t < {sampling['early_until']:g}"
             if sampling.get("early_until") else "")
    return f"{config['plant']['plants']} plants{loops}, a pair every {sampling['sample_every']} steps{early}"


def _dataset(out: Path, quick: bool, recipe: str):
    # quick: about 4 plants (a recipe with parts keeps at least one of each part), to t = 0.05
    overrides = {"grid": {"t_end": 0.05}, "dataset": {"sample_every": 10, "early_until": 0.002, "early_every": 5}} if quick else {}
    data = generate(recipe, out / (f"data/{recipe}-quick.zarr" if quick else f"data/{recipe}.zarr"),
                    plants=4 if quick else None, overrides=overrides)
    return data, {"recipe": recipe, "path": str(data.path), "pairs": data.rows, "wall_s": data.wall_s,
                  "reused": data.new_batches == 0,  # made by an earlier run of the same recipe
                  "bytes_per_pair": data.bytes_on_disk / max(data.rows, 1)}


def _training(data_path: Path, model_dir: Path, name: str, quick: bool, max_minutes: float | None) -> dict:
    metrics = train(data_path, name, model_dir, epochs=3 if quick else None, max_minutes=None if quick else max_minutes)
    info = json.loads((model_dir / "model.json").read_text())
    return {"name": name, "model": str(model_dir), "epochs_done": metrics["epochs_done"],
            "epochs_planned": metrics["epochs_planned"], "train_s": metrics["train_seconds"],
            "cut_short": metrics["cut_short"], "threads": metrics["threads"],
            "cpu_kernels": metrics.get("cpu_kernels"), "weights_sha256": info["weights_sha256"],
            "epochs_this_run": metrics["epochs_this_call"], "test": metrics["test"], "train": metrics["train"]}


def _neural_loop(model_dir: Path, quick: bool, u_l2_t0: float):
    """The adaptive loop with the neural kernel on the unseen g = 9 plant, its kernel compared with FD
    along its own lambda_hat path at every log time."""
    run = simulate("seed" if quick else "seed-T1", kernel={"source": "neural", "model": str(model_dir), "reference": True},
                   grid={"t_end": 0.05} if quick else {}, output={"field_plants": 1})
    errors = run.logs.kernel_error[:, 0]
    final = run.summary["final_u_l2"][0]
    return run, {"t_end": run.summary["t_end"], "final_u_l2": final,
                 "final_lambda_err_l2": run.summary["final_lambda_err_l2"][0],
                 "kernel_rel_l2_mean": float(np.nanmean(errors)), "kernel_rel_l2_max": float(np.nanmax(errors)),
                 "wall_s": run.summary["wall_s"], "diverged": bool(run.summary["diverged"][0]),
                 "regulated": bool(final is not None and final < 1e-2 * u_l2_t0)}


def _margin(model_dir: Path, out: Path, quick: bool) -> dict:
    """A small margin study in the trained model's own error direction: its safety factor per family."""
    result = run_margin(model_dir, out, plants=4 if quick else 8, rounds=0 if quick else 1, shapes=("model",),
                        log=lambda message: None)
    return {family: {"plants": e["plants"], "safety_factor": e["safety_factor"],
                     "safety_factor_p50": e["safety_factor_p50"], "model_sup_eps_max": e["model_sup_eps"]["max"]}
            for family, e in result["families"].items()}


def run_seed_experiment(out_dir: str | Path = "runs/seed", *, quick: bool = False, config: str = "accurate",
                        recordings_dir: str | Path | None = None, max_train_minutes: float | None = None,
                        log=print) -> dict:
    """Run the seed experiment end to end; returns the report (also written to out_dir)."""
    out = Path(out_dir)
    recordings = Path(recordings_dir) if recordings_dir is not None else Path("recordings")
    for folder, what in ((out, "--out"), (recordings, "--recordings")):
        check_writable(folder, what)
    shots = OutputFolder(recordings, "--recordings")  # before any work: nothing of the user's is replaced
    OutputFolder(out).claim(["report.json", "report.md"])
    shots.claim(f"seed-{name}.rrd" for name in ("open", "fd", "neural"))
    if config not in RECIPE_OF:
        raise InputError(f"config must be one of {sorted(RECIPE_OF)}, got {config!r}")
    clock, record_s = Clock(), 0.0
    report: dict = {"quick": quick, "config": config}
    name = "tiny" if quick else config

    log("1/7 open loop (U = 0)")
    run, report["open_loop"] = _open_loop(quick)
    clock.lap("open_loop_s")
    record_s += _record(shots, run, "seed-open.rrd")
    log("2/7 adaptive loop, FD kernel (the seed's scheme and sums)")
    run, report["fd"] = _fd_loop(quick)
    clock.lap("fd_s")
    record_s += _record(shots, run, "seed-fd.rrd")
    recipe = RECIPE_OF[config]
    log(f"3/7 dataset (recipe '{recipe}': {_recipe_text(recipe)})")
    data, report["dataset"] = _dataset(out, quick, recipe)
    clock.lap("dataset_s")
    log(f"4/7 training the DeepONet ('{name}', a fixed number of epochs)")
    model_dir = out / "models" / ("tiny-quick" if quick else config)
    report["training"] = _training(data.path, model_dir, name, quick, max_train_minutes)
    clock.lap("train_s")
    log("5/7 adaptive loop, neural kernel, unseen plant g = 9")
    run, report["neural"] = _neural_loop(model_dir, quick, report["open_loop"]["u_l2_t0"])
    clock.lap("neural_s")
    record_s += _record(shots, run, "seed-neural.rrd")
    log("6/7 the stability margin of the trained model (tisim experiment margin for the full table)")
    report["margin"] = _margin(model_dir, out / "margin", quick)
    clock.lap("margin_s")
    log("7/7 kernel timing table")
    report["kernel_timing"] = kernel_timing_table(spacings=(0.05, 0.01) if quick else (0.05, 0.01, 0.005),
                                                  batches=(1,) if quick else (1, 256),
                                                  budget_s=0.05 if quick else 0.3,
                                                  python_max_nx=101 if quick else 201)
    clock.lap("timing_table_s")
    report["timings"] = {**clock.timings, "recording_s": record_s, "total_s": time.perf_counter() - clock.started}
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
        "| figure | tisim | paper / docs/math.md |",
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
        f"| dataset ({d['recipe']}): {d['pairs']} pairs | {'reused from an earlier run' if d.get('reused') else format(d['wall_s'], '.1f') + ' s'}"
        " | over 1 hour (GPU) |",
        f"| training ({tr['name']}, {tr['epochs_done']}/{tr['epochs_planned']} epochs, {tr['threads']} torch thread(s)"
        f"{', ' + tr['cpu_kernels'] + ' kernels' if tr.get('cpu_kernels') else ''}"
        f"{'' if tr.get('epochs_this_run', tr['epochs_done']) == tr['epochs_done'] else ', ' + str(tr['epochs_this_run']) + ' in this run'})"
        f" | {tr['train_s']:.0f} s | |",
        f"| whole adaptive run, FD kernel | {f['wall_s']:.2f} s ({f['t_end']} s simulated) | 297 s |",
        f"| whole adaptive run, neural kernel | {n['wall_s']:.2f} s ({n['t_end']} s simulated) | 73.7 s |",
        "| safety factor of the model's error (eps_crit / its sup-norm eps, min over plants; chebyshev, random smooth) | "
        + " / ".join(f"{m['safety_factor']:.3g} ({m['plants']} plants)" for m in report["margin"].values())
        + " | Theorem 2: eps* underflows for lambda_bar = 50 |",
        "",
        f"Weights sha256 {tr['weights_sha256'][:16]}... (the same on every run of this command on this machine).",
        *([f"**Training was cut short by --max-train-minutes after {tr['epochs_done']} of {tr['epochs_planned']} "
           "epochs: the neural figures above are not the plan's model's. Run the same command again to finish "
           "training.**"] if tr["cut_short"] else []),
        "",
        "## Kernel timing (per kernel, us)",
        "",
        "| dx | N | B | python loop | numpy | taichi | deeponet paper | deeponet light |",
        "|---|---|---|---|---|---|---|---|",
    ]
    for r in report["kernel_timing"]:
        cells = [r["python_loop_s"], r["numpy_s"], r["taichi_s"], r["deeponet_paper_s"], r["deeponet_light_s"]]
        lines.append(f"| {r['dx']} | {r['nx']} | {r['batch']} | " + " | ".join(fmt(None if c is None else c * 1e6, ".3g") for c in cells) + " |")
    lines += ["", "## Timings (s)", "", "| step | s |", "|---|---|"]
    lines += [f"| {k} | {v:.2f} |" for k, v in t.items()]
    lines += ["", "Recordings: " + ", ".join(report["recordings"]) + " (open with `rerun FILE.rrd`)", ""]
    return "\n".join(lines)
