"""A plant sweep none of the seed's code can run (``tisim experiment sweep``).

Many unseen plants (g across [8, 10] and the random smooth family) at once with the fd,
neural and frozen kernels; one table of regulated fractions, final norms and kernel errors.

With an ``executor`` (:class:`tisim.distributed.ray_backend.RayExecutor`) each run's plants are
sharded across Ray tasks and their per-plant figures gathered: the same table, the same per-plant
files and the same recordings as the local sweep (a plant is the same in any shard of two plants
or more; the worst plant's shard is run again here, alone, for its recording).
"""

from __future__ import annotations

import dataclasses
import functools
import json
import time
from pathlib import Path

import numpy as np

from ..core.outputs import OutputFolder
from ..loop.scenario import resolve, steps_of
from ..loop.simulate import SimulationResult, build_loop, l2_norm, simulate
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
              neural_update_every: int = 10, recordings_dir: str | Path | None = None, log=print,
              executor=None) -> dict:
    """Unseen plants (half Chebyshev g ~ U(8, 10), half random smooth) with fd, neural and frozen kernels.

    The grid is the model's; the neural kernel is refreshed every ``neural_update_every``
    steps (one batched forward pass for all plants), fd and frozen as their names say.
    Every plant's fields are logged (every 1000 steps), so the kernel error is measured on
    every plant and the recorded worst case is the worst of all.  ``sweep.json`` is
    rewritten after each of the six runs; started again with the same arguments, a sweep
    keeps the runs it had finished.  Each run's per-plant figures go to
    ``plants-<family>-<kernel>.npz`` (final_u_l2, NaN where stopped; diverged; kernel_rel_l2).
    ``executor`` runs the plants elsewhere (see the module docstring).
    """
    from ..neural.operator import load_operator, model_digest

    nx = load_operator(model, device=None).model.nx
    out = Path(out_dir)
    recordings = OutputFolder(recordings_dir if recordings_dir is not None else out, "--recordings")
    folder = OutputFolder(out)
    families = sweep_families(plants)
    runs = [f"{family}/{source}" for family in families for source in ("fd", "neural", "frozen")]
    folder.claim(["sweep.json", "report.md", *(f"plants-{key.replace('/', '-')}.npz" for key in runs)])
    recordings.claim(f"sweep-{family}-worst.rrd" for family in families)
    out.mkdir(parents=True, exist_ok=True)
    # the model by what it is, not where it is: a model retrained in place is another model (model.json
    # holds the weights' digest)
    report: dict = {"plants": plants, "t_end": t_end, "model": str(model), "model_digest": model_digest(model),
                    "nx": nx, "neural_update_every": neural_update_every, "results": {}}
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
        for source in ("fd", "neural", "frozen"):
            key = f"{family}/{source}"
            if key in report["results"]:
                log(f"sweep: {key} done in an earlier run, kept")
                continue
            log(f"sweep: {family} x {overrides['plant']['plants']} plants, {source} kernel")
            kernel = {"source": source, "scheme": "seed", "quadrature": "seed", "reference": source == "neural"}
            if source == "neural":
                kernel.update(model=str(model), update_every=neural_update_every)
            sections = {"grid": {"t_end": t_end, "nx": nx}, "kernel": kernel,
                        "output": {"log_every": 1000, "field_plants": overrides["plant"]["plants"]}, **overrides}
            entry, figures, record = _run(sections, executor)
            if source == "neural":
                record(recordings.folder / f"sweep-{family}-worst.rrd", entry["worst_plant"])
                recordings.adopt([recordings.folder / f"sweep-{family}-worst.rrd"])
            folder.write(f"plants-{family}-{source}.npz", functools.partial(_save_plants, figures=figures))
            report["results"][key] = entry
            folder.write_text("sweep.json", json.dumps(report, indent=2))
    lines = ["# tisim sweep", "", f"{plants} unseen plants to t = {t_end} on N = {nx}; neural kernel refreshed every"
             f" {neural_update_every} steps; regulated means final ||u|| < 1% of the initial; the kernel error is"
             " each plant's mean relative L2 error along its trajectory (every 1000 steps)", "",
             "| family / kernel | plants | regulated | diverged | kernel failed | final ||u|| p10 / p50 / p90 |"
             " kernel rel. L2 p50 / p90 / max | wall s |",
             "|---|---|---|---|---|---|---|---|"]
    for key, e in report["results"].items():
        q = e["final_u_l2_quantiles"]
        k = e.get("kernel_rel_l2_quantiles")
        kernel = f"{k['0.5']:.2%} / {k['0.9']:.2%} / {e['kernel_rel_l2_max']:.2%}" if k else "-"
        failed = e.get("kernel_failed_fraction")  # absent in a sweep.json from before the count
        lines.append(f"| {key} | {e['plants']} | {e['regulated_fraction']:.1%} | {e['diverged_fraction']:.1%} | "
                     f"{'-' if failed is None else format(failed, '.1%')} | "
                     f"{fmt(q['0.1'], '.3g')} / {fmt(q['0.5'], '.3g')} / {fmt(q['0.9'], '.3g')} | {kernel} | {e['wall_s']:.1f} |")
    folder.write_text("report.md", "\n".join(lines) + "\n")
    return report


def _run(sections: dict, executor) -> tuple[dict, dict, object]:
    """One sweep run (here, or sharded on ``executor``): its entry, its per-plant figures, and
    ``record(path, plant)`` that writes a plant's recording."""
    if executor is None:
        run = simulate("seed", **sections)
        figures = _figures(np.arange(run.summary["plants"]), run.summary["final_u_l2"], run.logs.diverged,
                           run.logs.series("u_l2")[0], run.logs.kernel_error, run.logs.kernel_failed)
        return _sweep_entry(figures, run.summary["wall_s"], run.summary["steps"]), figures, \
            lambda path, plant: _record(run, path, plant)
    config = resolve("seed", overrides=sections)  # what simulate() resolves
    start = time.perf_counter()
    shards = [part for parts in executor.map(shard_figures, config, [np.arange(config["plant"]["plants"])])
              for part in parts]
    figures = {key: np.concatenate([s[key] for s in shards], axis=1 if key == "kernel_rel_l2" else 0)
               for key in shards[0]}

    def record(path, plant):
        shard = next(s["plant"] for s in shards if plant in s["plant"])
        _record(_shard_run(config, shard), path, plant, first=int(shard[0]))

    return _sweep_entry(figures, time.perf_counter() - start, steps_of(config)), figures, record


def _figures(plants, final_u_l2, diverged, initial_u_l2, kernel_error, kernel_failed) -> dict:
    """Per-plant figures of a run: final ||u|| (NaN where stopped), diverged, kernel_failed (stopped
    because the kernel was not finite), initial ||u||, kernel error (L, B)."""
    return {"plant": np.asarray(plants, dtype=np.int64),
            "final_u_l2": np.array([np.nan if v is None else v for v in final_u_l2], dtype=np.float64),
            "diverged": np.asarray(diverged, dtype=bool), "kernel_failed": np.asarray(kernel_failed, dtype=bool),
            "initial_u_l2": np.asarray(initial_u_l2, dtype=np.float64),
            "kernel_rel_l2": (np.full((0, len(plants)), np.nan) if kernel_error is None
                              else np.asarray(kernel_error, dtype=np.float64))}


def _shard_run(config: dict, plants: np.ndarray) -> SimulationResult:
    """The plants ``plants`` of a resolved sweep run, run on their own (as simulate() runs all of them)."""
    loop, lam, _ = build_loop(config, indices=plants)
    logs = loop.run(steps_of(config), reference_kernels=config["kernel"]["reference"])
    return SimulationResult(config=config, logs=logs, lam=lam, x=loop.grid.x, summary={}, loop=loop)


def shard_figures(config: dict, plants: np.ndarray) -> dict:
    """A Ray task's work: the per-plant figures of ``plants`` (final norms as simulate() reports them)."""
    logs = _shard_run(config, plants).logs
    stopped = logs.diverged | logs.kernel_failed
    final = [None if s or not np.isfinite(v) else float(v) for v, s in zip(l2_norm(logs.final_u), stopped, strict=True)]
    return _figures(plants, final, logs.diverged, logs.series("u_l2")[0], logs.kernel_error, logs.kernel_failed)


class _Shifted:
    """A shard's loop seen from the whole run: plant ``first + i`` is the shard's plant i."""

    def __init__(self, loop, first: int) -> None:
        self.loop, self.first = loop, first

    def source_kernels(self, lambda_hat: np.ndarray, plants: np.ndarray) -> np.ndarray:
        return self.loop.source_kernels(lambda_hat, np.asarray(plants) - self.first)


def _record(run: SimulationResult, path: Path, plant: int, first: int = 0) -> None:
    """The recording of ``plant`` (a whole run's index); ``run`` holds plants ``first, first + 1, ...``,
    shown under the plant's own index (its arrays viewed, read-only, at every index up to it)."""
    from ..viz.recording import record_simulation

    if first:
        local, logs = plant - first, run.logs

        def at(array, axis=1):
            one = np.take(array, [local], axis=axis)
            return np.broadcast_to(one, one.shape[:axis] + (plant + 1,) + one.shape[axis + 1:])

        flags = {name: at(getattr(logs, name), 0) for name in ("diverged", "diverged_time", "kernel_failed",
                 "kernel_failed_time", "out_of_range", "out_of_range_time") if getattr(logs, name) is not None}
        logs = dataclasses.replace(logs, u=at(logs.u), lambda_hat=at(logs.lambda_hat), scalars=at(logs.scalars),
                                   kernel_error=None if logs.kernel_error is None else at(logs.kernel_error), **flags)
        run = dataclasses.replace(run, logs=logs, lam=at(run.lam, 0), loop=_Shifted(run.loop, first))
    record_simulation(run, path, plants=[plant])


def _save_plants(temporary: Path, figures: dict) -> None:
    with open(temporary, "wb") as handle:  # a file object: savez would add ".npz" to a temporary name
        np.savez_compressed(handle, **figures)


def _sweep_entry(figures: dict, wall_s: float, steps: int) -> dict:
    """One sweep run's figures: regulated and diverged fractions, final ||u|| and kernel error spread."""
    final = np.where(np.isnan(figures["final_u_l2"]), np.inf, figures["final_u_l2"])
    plants = len(final)
    regulated = final < 1e-2 * figures["initial_u_l2"]
    entry = {"plants": plants, "wall_s": wall_s, "plant_steps_per_s": plants * steps / wall_s if wall_s > 0 else None,
             "regulated_fraction": float(regulated.mean()),
             "diverged_fraction": float(np.mean(figures["diverged"])),
             "kernel_failed": int(np.sum(figures["kernel_failed"])),
             "kernel_failed_fraction": float(np.mean(figures["kernel_failed"])),
             "final_u_l2_quantiles": quantiles(final) or {str(q): None for q in (0.1, 0.5, 0.9)},
             "worst_plant": int(np.argmax(final))}
    errors = figures["kernel_rel_l2"]
    if errors.size and np.isfinite(errors).any():
        finite = np.isfinite(errors)
        counts = finite.sum(axis=0)  # a plant stopped at once has no finite entry: NaN, left out below
        per_plant = np.where(finite, errors, 0.0).sum(axis=0) / np.where(counts > 0, counts, np.nan)
        entry["kernel_rel_l2_quantiles"] = quantiles(per_plant)
        entry["kernel_rel_l2_mean"] = float(np.nanmean(per_plant))
        entry["kernel_rel_l2_max"] = float(errors[finite].max())
    return entry
