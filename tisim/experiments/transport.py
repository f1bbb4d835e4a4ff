"""The adaptive transport benchmark, end to end (``tisim experiment transport``; docs/transport.md).

``run_transport_experiment``: the open loop of beta = 5 cos(3 arccos x) (the ``transport`` scenario's
plant) grows; the adaptive loop with the FD kernel (the scenario: gain 2.5, beta_bar 2.5) regulates
it; the dataset is the ``transport`` recipe (10 plants, gamma ~ U(2.7, 3.2), a pair every 20 steps to
T = 10: 10000 pairs) run on that same loop (:data:`LOOP`: the recipe's own loop is the notebook's gain
0.5 and bound 10, whose estimates the benchmark loop never visits); a DeepONet (plan ``transport``)
and an FNO (plan ``transport-fno``) trained on it by the one trainer; the adaptive loop with the
DeepONet's kernel on the unseen gamma farthest from the training plants, its kernel compared with FD
along its own path, beside the FD loop on that plant; a small margin study; Rerun recordings of the
open, FD and neural loops, ``report.md`` and ``report.json``.  The dataset and the training resume
(an existing store or model of the same recipe and plan is reused).
"""

from __future__ import annotations

import json
import tempfile
import time
from pathlib import Path

import numpy as np

from ..core.files import check_writable
from ..core.outputs import OutputFolder
from ..data.generate import generate
from ..data.recipes import resolve_recipe
from ..loop.simulate import build_plants, claim_outputs, simulate
from ..neural.training import train
from ..viz.recording import record_simulation
from ._report import Clock, fmt
from .margin import run_margin

__all__ = ["run_transport_experiment", "LOOP", "NOTEBOOK", "TARGETS"]

#: The loop the dataset is sampled from: the benchmark's (the transport scenario's adaptation), over the
#: recipe's own (gain 0.5, beta_bar 10, the notebook's), so the operator is trained where it is used.
LOOP = {"adaptation": {"gain": 2.5, "lambda_bar": 2.5}}
#: The adaptive paper's notebook (SPEC-transport): its DeepONet's test MSE.
NOTEBOOK = {"deeponet_test_mse": 1.9e-3}
#: Issue 27's targets.
TARGETS = {"dataset_s": 2.0, "deeponet_test_mean": 0.01, "deeponet_test_max": 0.03, "neural_kernel_mean": 0.01,
           "total_s": 300.0}
OPERATORS = (("deeponet", "transport"), ("fno", "transport-fno"))


def _chebyshev(g: float) -> dict:
    return {"lambda": {"family": "chebyshev", "g": float(g), "amplitude": 5.0, "offset": 0.0}}


def _finite(value):
    value = float(value)
    return value if np.isfinite(value) else None


def _strict(value):
    """``value`` with every non-finite float as None (report.json is strict JSON)."""
    if isinstance(value, dict):
        return {k: _strict(v) for k, v in value.items()}
    if isinstance(value, (list, tuple)):
        return [_strict(v) for v in value]
    if isinstance(value, (float, np.floating)):
        return _finite(value)
    return value


def _loop_figures(run) -> dict:
    u = run.logs.series("u_l2")[:, 0]
    peak = int(np.nanargmax(u))
    return {"t_end": run.summary["t_end"], "u_l2_t0": float(u[0]), "u_l2_peak": _finite(u[peak]),
            "t_peak": float(run.logs.time[peak]), "final_u_l2": run.summary["final_u_l2"][0],
            "final_beta_err_l2": run.summary["final_lambda_err_l2"][0], "wall_s": run.summary["wall_s"],
            "diverged": bool(run.summary["diverged"][0]), "gain": run.config["adaptation"]["gain"],
            "lambda_bar": run.config["adaptation"]["lambda_bar"]}


def _open_loop(quick: bool):
    """U = 0 on the scenario's plant: ||u|| and its growth rate, a least-squares slope of log ||u|| over the
    second half of the run (after the transient of the first passes)."""
    run = simulate("transport", kernel={"source": "open"}, grid={"t_end": 10.0 if quick else 20.0},
                   output={"field_plants": 1})
    u, t = run.logs.series("u_l2")[:, 0], run.logs.time
    half = t >= t[-1] / 2
    rate = float(np.polyfit(t[half], np.log(u[half]), 1)[0])
    return run, {**_loop_figures(run), "growth_factor": float(u[-1] / u[0]), "growth_rate": rate,
                 "g": run.config["plant"]["lambda"]["g"]}


def _fd_loop(t_end: float | None = None, plant: dict | None = None):
    """The scenario's adaptive loop with the FD kernel (to its t = 30, or ``t_end``), on its plant or ``plant``."""
    run = simulate("transport", grid={} if t_end is None else {"t_end": t_end}, output={"field_plants": 1},
                   **({"plant": plant} if plant else {}))
    figures = _loop_figures(run)
    figures["regulated"] = bool(figures["final_u_l2"] is not None and figures["final_u_l2"] < 1e-2 * figures["u_l2_t0"])
    return run, figures


def _recipe_overrides(quick: bool) -> tuple[int | None, dict]:
    """(plants, overrides) of the dataset: the recipe on :data:`LOOP`; quick, 3 plants to t = 0.5."""
    return (3, {**LOOP, "grid": {"t_end": 0.5}}) if quick else (None, dict(LOOP))


def _dataset(out: Path, quick: bool) -> dict:
    """The store, made once (a second run reuses it).  Taichi compiles the batch's loop first, on a
    20-step run of the same plants into a temporary store, so ``wall_s`` is the generation's alone."""
    plants, overrides = _recipe_overrides(quick)
    path = out / ("data/transport-quick.zarr" if quick else "data/transport.zarr")
    warmup_s = 0.0
    if not (path / "commit.json").exists():
        with tempfile.TemporaryDirectory(prefix="tisim-warmup-") as warm:
            warmup_s = generate("transport", Path(warm) / "warmup.zarr", plants=plants,
                                overrides={**overrides, "grid": {"t_end": 0.01}}).wall_s
    data = generate("transport", path, plants=plants, overrides=overrides)
    config = resolve_recipe("transport", plants=plants, overrides=overrides)
    return {"recipe": "transport", "overrides": overrides, "path": str(data.path), "pairs": data.rows,
            "plants": config["plant"]["plants"], "sample_every": config["dataset"]["sample_every"],
            "t_end": config["grid"]["t_end"], "wall_s": data.wall_s, "compile_warmup_s": warmup_s,
            "pairs_per_s": data.pairs_per_s, "reused": data.new_batches == 0,
            "bytes_per_pair": data.bytes_on_disk / max(data.rows, 1),
            "g_train": sorted(build_plants(config)[1]["g"])}


def _training(data_path: str, model_dir: Path, plan: str, quick: bool) -> dict:
    metrics = train(data_path, plan, model_dir, epochs=2 if quick else None)
    info = json.loads((model_dir / "model.json").read_text())
    return {"plan": plan, "model": str(model_dir), "kind": info["kind"], "parameters": info["parameters"],
            "epochs_done": metrics["epochs_done"], "epochs_planned": metrics["epochs_planned"],
            "epochs_this_run": metrics["epochs_this_call"], "train_s": metrics["train_seconds"],
            "weights_sha256": info["weights_sha256"], "test_plants": info["test_plants"],
            "test": metrics["test"], "train": metrics["train"]}


def unseen_gamma(g_train: list[float], low: float = 2.7, high: float = 3.2) -> float:
    """The gamma in [low, high] (on a 1e-3 grid) farthest from every training plant's."""
    candidates = np.round(np.linspace(low, high, int(round((high - low) / 1e-3)) + 1), 3)
    distance = np.min(np.abs(candidates[:, None] - np.asarray(g_train)[None, :]), axis=1)
    return float(candidates[int(np.argmax(distance))])


def _neural_loop(model_dir: Path, quick: bool, g: float, g_train: list[float]):
    """The adaptive loop with the model's kernel on the unseen plant, its kernel compared with FD along its
    own beta_hat path at every log time."""
    run = simulate("transport", plant=_chebyshev(g), grid={"t_end": 1.0} if quick else {},
                   kernel={"source": "neural", "model": str(model_dir), "reference": True},
                   output={"field_plants": 1})
    errors = run.logs.kernel_error[:, 0]
    figures = _loop_figures(run)
    figures.update(g=g, nearest_training_g=float(min(g_train, key=lambda v: abs(v - g))),
                   kernel_rel_l2_mean=_finite(np.nanmean(errors)), kernel_rel_l2_max=_finite(np.nanmax(errors)),
                   regulated=bool(figures["final_u_l2"] is not None and figures["final_u_l2"] < 1e-2 * figures["u_l2_t0"]))
    return run, figures


def _margin(model_dir: Path, out: Path, quick: bool) -> dict:
    """A small margin study in the DeepONet's own error direction, 2 plants a family (quick: at dt = 5e-3,
    10x fewer steps)."""
    result = run_margin(model_dir, out, plants=4, rounds=0, shapes=("model",), pde="transport",
                        dt=5e-3 if quick else None, log=lambda message: None)
    return {"dt": result["dt"], "t_end": result["t_end"], "wall_s": result["wall_s"],
            **{family: {"plants": e["plants"], "eps_crit_p50": (e["eps_crit"] or {}).get("0.5"),
                        "safety_factor": e["safety_factor"], "model_sup_eps_max": e["model_sup_eps"]["max"]}
               for family, e in result["families"].items()}}


def run_transport_experiment(out_dir: str | Path = "runs/transport", *, quick: bool = False,
                             recordings_dir: str | Path | None = None, log=print) -> dict:
    """Run the transport benchmark end to end; returns the report (also written to out_dir); recordings
    in ``recordings_dir`` (default: out_dir)."""
    out = check_writable(out_dir, "--out")
    shots = OutputFolder(check_writable(recordings_dir if recordings_dir is not None else out, "--recordings"),
                         "--recordings")
    names = {"open": "transport-open.rrd", "fd": "transport-fd.rrd", "neural": "transport-neural.rrd"}
    # before any work: nothing of the user's is replaced (the report, recordings, the neural run's logs, the margin's)
    OutputFolder(out).claim(["report.json", "report.md"])
    shots.claim(names.values())
    claim_outputs(out / "neural")
    OutputFolder(out / "margin").claim(["report.json", "report.md", "margin-chebyshev-worst.rrd",
                                        "margin-random_smooth-worst.rrd"])
    clock, record_s = Clock(), 0.0

    def record(run, name: str) -> float:
        seconds = record_simulation(run, shots.folder / names[name])["record_s"]
        shots.adopt([shots.folder / names[name]])
        return seconds

    report: dict = {"quick": quick, "loop": "the transport scenario: N = 101, dt = 5e-4, trapezoid rule and sums, "
                    "beta_hat(x, 0) = 1, u(x, 0) = 1, gain 2.5, beta_bar 2.5"}
    log("1/7 open loop (U = 0), beta = 5 cos(3 arccos x)")
    run, report["open_loop"] = _open_loop(quick)
    record_s += record(run, "open")
    clock.lap("open_loop_s")
    log("2/7 adaptive loop, FD kernel (gain 2.5, beta_bar 2.5)")
    run, report["fd"] = _fd_loop()
    record_s += record(run, "fd")
    clock.lap("fd_s")
    plants, _ = _recipe_overrides(quick)
    log(f"3/7 dataset (recipe 'transport' on the benchmark's loop: {plants or 10} plants, gamma ~ U(2.7, 3.2),"
        " a pair every 20 steps)")
    report["dataset"] = data = _dataset(out, quick)
    clock.lap("dataset_s")
    report["operators"] = {}
    for number, (kind, plan) in enumerate(OPERATORS):
        log(f"4/7 training {'a DeepONet' if kind == 'deeponet' else 'an FNO'} (plan '{plan}')"
            f" [{number + 1}/{len(OPERATORS)}]")
        model_dir = out / "models" / (f"{plan}-quick" if quick else plan)
        report["operators"][kind] = _training(data["path"], model_dir, plan, quick)
        clock.lap(f"train_{kind}_s")
    g = unseen_gamma(data["g_train"])
    deeponet = Path(report["operators"]["deeponet"]["model"])
    log(f"5/7 adaptive loop, DeepONet kernel, unseen plant gamma = {g:g} (and the FD loop on it)")
    run, report["neural"] = _neural_loop(deeponet, quick, g, data["g_train"])
    record_s += record(run, "neural")
    run.save(out / "neural")  # its logged estimate: the report's kernel error can be recomputed
    report["neural"]["fd_same_plant"] = _fd_loop(report["neural"]["t_end"], _chebyshev(g))[1]
    clock.lap("neural_s")
    log("6/7 the stability margin of the DeepONet (tisim experiment margin --pde transport for the full table)")
    report["margin"] = _margin(deeponet, out / "margin", quick)
    clock.lap("margin_s")
    log("7/7 report")
    report["timings"] = {**clock.timings, "recording_s": record_s, "total_s": time.perf_counter() - clock.started}
    report["recordings"] = [str(shots.folder / name) for name in names.values()]
    report["notebook"], report["targets"] = NOTEBOOK, TARGETS
    report = _strict(report)
    OutputFolder(out).write_text("report.json", json.dumps(report, indent=2, allow_nan=False))
    OutputFolder(out).write_text("report.md", _markdown(report))
    return report


def _pct(value) -> str:
    return fmt(value, ".3%")


def _operator_rows(report: dict) -> list[str]:
    rows = ["| operator (plan) | parameters | epochs | train s | test rel. L2 mean / median / max | test MSE |"
            " target (DeepONet) |", "|---|---|---|---|---|---|---|"]
    for kind, op in report["operators"].items():
        test = op["test"] or {}
        target = "<= 1% mean, <= 3% max; notebook MSE 1.9e-3" if kind == "deeponet" else ""
        rows.append(f"| {kind} ({op['plan']}) | {op['parameters']:,} | {op['epochs_done']}/{op['epochs_planned']} |"
                    f" {op['train_s']:.0f} | {_pct(test.get('mean'))} / {_pct(test.get('median'))} /"
                    f" {_pct(test.get('max'))} | {fmt(test.get('mse'), '.3g')} | {target} |")
    return rows


def _markdown(report: dict) -> str:
    o, f, d, n, m = report["open_loop"], report["fd"], report["dataset"], report["neural"], report["margin"]
    same = n["fd_same_plant"]
    data_time = ("reused from an earlier run" if d["reused"] else
                 f"{d['wall_s']:.2f} s ({d['pairs_per_s']:.0f} pairs/s; Taichi's compile before it"
                 f" {d['compile_warmup_s']:.1f} s)")
    lines = [
        "# tisim transport benchmark" + (" (quick)" if report["quick"] else ""), "",
        f"Loop: {report['loop']}.", "",
        "| figure | tisim | target / reference |", "|---|---|---|",
        f"| open loop ||u||, t = 0 -> {o['t_end']:g} (gamma = {o['g']:g}) | {fmt(o['u_l2_t0'])} -> {fmt(o['final_u_l2'])}"
        f" (x{fmt(o['growth_factor'], '.3g')}; growth rate {o['growth_rate']:.3g} / s over t >= {o['t_end'] / 2:g}) |"
        " unstable |",
        f"| FD loop ||u|| peak (t) and at t = {f['t_end']:g} | {fmt(f['u_l2_peak'], '.3g')} (t = {f['t_peak']:.1f}),"
        f" {fmt(f['final_u_l2'], '.3g')} | regulated (below 1% of ||u(0)||) |",
        f"| FD loop ||beta - beta_hat|| at t = {f['t_end']:g} | {fmt(f['final_beta_err_l2'], '.3g')} |"
        " beta_hat need not converge |",
        f"| dataset: {d['pairs']} pairs of {d['plants']} plants, every {d['sample_every']} steps to t = {d['t_end']:g}"
        f" | {data_time} | <= 2 s |",
        f"| neural loop, unseen gamma = {n['g']:g} (nearest training plant {n['nearest_training_g']:.4g}):"
        f" kernel rel. L2 along its own path, mean / max | {_pct(n['kernel_rel_l2_mean'])} / {_pct(n['kernel_rel_l2_max'])}"
        " | mean <= 1% |",
        f"| neural loop ||u|| peak (t) and at t = {n['t_end']:g} | {fmt(n['u_l2_peak'], '.3g')} (t = {n['t_peak']:.1f}),"
        f" {fmt(n['final_u_l2'], '.3g')} | the FD loop on the same plant: {fmt(same['u_l2_peak'], '.3g')}"
        f" (t = {same['t_peak']:.1f}), {fmt(same['final_u_l2'], '.3g')} |",
        f"| whole adaptive run, FD / neural kernel | {f['wall_s']:.2f} s / {n['wall_s']:.2f} s | |",
        f"| margin in the DeepONet's error direction ({m['t_end']:g} s at dt = {m['dt']:g}): eps_crit median,"
        " safety factor (eps_crit / the model's sup-norm error, min over plants) | " + "; ".join(
            f"{k.replace('_', ' ')} {fmt(m[k]['eps_crit_p50'], '.3g')}, {fmt(m[k]['safety_factor'], '.3g')}"
            f" ({m[k]['plants']} plants)" for k in ("chebyshev", "random_smooth")) + " | no a-priori bound for this class |",
        *(["", "A safety factor of 0 is a plant not regulated even at the smallest eps (0.01): the margin's random"
             " smooth family holds a plant that the FD loop does not regulate either (docs/transport.md)."]
          if any(m[k]["safety_factor"] == 0 for k in ("chebyshev", "random_smooth")) else []),
        "", "## Operators (test split: the held-out training plants)", "", *_operator_rows(report),
        "", "## Timings (s)", "", "| step | s |", "|---|---|",
        *[f"| {k} | {v:.2f} |" for k, v in report["timings"].items()],
        "", "Recordings: " + ", ".join(report["recordings"]) + " (open with `tisim view FILE.rrd`)", ""]
    return "\n".join(lines)
