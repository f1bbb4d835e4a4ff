"""Running a scenario: resolve it, build the plants and the loop, run, summarise, save.

    result = tisim.simulate("seed")                                   # the paper's run
    result = tisim.simulate("seed", plants=100, plant={"g_range": [8.5, 9.5]}, kernel={"source": "frozen"})
    result.save("runs/seed")                                          # summary.json + trajectory.npz
"""

from __future__ import annotations

import json
import time
from collections.abc import Callable
from dataclasses import dataclass
from pathlib import Path

import numpy as np

from .._version import __version__
from ..core import families
from ..core.backend import ensure_initialized
from ..core.compiling import compile_seconds
from ..core.grid import Grid
from ..core.outputs import OutputFolder
from ..core.paths import require
from ..core.resources import require_memory
from ..errors import InputError
from .closed_loop import SCALARS, ClosedLoop, LoopLogs
from .plants import DEFAULT_PLANT, plant_class
from .scenario import resolve, steps_of
from .sources import source_of
from .state import loop_memory_per_plant

__all__ = ["simulate", "SimulationResult", "draw_plant", "build_plants", "build_loop", "l2_norm", "memory_estimate", "check_memory"]


def l2_norm(f: np.ndarray) -> np.ndarray:
    """``||f|| = sqrt(dx sum_j f_j^2)`` along the last axis (the norm of docs/math.md)."""
    n = f.shape[-1]
    return np.sqrt(np.sum(np.asarray(f, dtype=np.float64) ** 2, axis=-1) / (n - 1))


def draw_plant(config: dict, rng: np.random.Generator) -> tuple[np.ndarray, dict]:
    """One plant's true coefficient (N,) (lambda, or beta for transport) from a resolved scenario's family
    and ranges, drawn from ``rng``, and the parameters it drew (``{"g": ...}``, ``{"c": ...}`` or none):
    the one place a plant is drawn (:func:`build_plants`, and each episode of the environment)."""
    nx, plant = config["grid"]["nx"], config["plant"]
    spec, family = plant["lambda"], plant["lambda"]["family"]
    if family == "chebyshev":
        g = families.uniform(rng, *plant["g_range"], 1)[0] if plant["g_range"] is not None else spec.get("g", 9.0)
        return families.chebyshev(nx, g, amplitude=spec.get("amplitude", 25.0), offset=spec.get("offset", 25.0)), \
            {"g": float(g)}
    if family == "constant":
        c = families.uniform(rng, *plant["c_range"], 1)[0] if plant["c_range"] is not None else spec.get("c", 25.0)
        return families.constant(nx, c), {"c": float(c)}
    if family == "random_smooth":
        options = {k: spec[k] for k in ("modes", "bound", "mean", "decay") if k in spec}
        return families.random_smooth(rng, nx, 1, **options)[0], {}
    return np.asarray(spec["values"], dtype=np.float64), {}


def build_plants(config: dict, indices=None) -> tuple[np.ndarray, dict]:
    """True coefficients (B, N) of a resolved scenario for plants ``indices`` (default all), and the drawn
    parameters (``{"g": [...]}``, ``{"c": [...]}`` or ``{}``).

    Plant b draws its parameters from its own stream ``default_rng([seed, b])`` (:func:`draw_plant`), so
    a plant is the same whatever batch it is run in (simulate, or generate in batches).
    """
    plant = config["plant"]
    indices = np.arange(plant["plants"]) if indices is None else np.asarray(indices)
    drawn = [draw_plant(config, np.random.default_rng([plant["seed"], int(b)])) for b in indices]
    if not drawn:
        return np.zeros((0, config["grid"]["nx"])), {}
    names = drawn[0][1].keys()
    return np.stack([values for values, _ in drawn]), {name: [p[name] for _, p in drawn] for name in names}


def build_loop(config: dict, kernel_function: Callable | None = None, *, indices=None,
               log_every: int | None = None, field_plants: int | None = None) -> tuple[ClosedLoop, np.ndarray, dict]:
    """The :class:`ClosedLoop` of a resolved scenario for plants ``indices`` (with their coefficient and
    parameters): its kernel source made from ``kernel.source`` by :func:`~tisim.loop.sources.source_of`."""
    pde = config["plant"]["pde"]
    grid = Grid(config["grid"]["nx"], dt=config["grid"]["dt"], pde=pde)
    lam, parameters = build_plants(config, indices)
    kernel, output, adaptation = config["kernel"], config["output"], config["adaptation"]
    training_range = None
    if kernel_function is not None and kernel["source"] != "neural":  # never silently ignored (tisim.core.options)
        raise InputError(f"kernel_function has no effect unless kernel.source = 'neural' (the env's controller"
                         f" 'adaptive_neural'), got {kernel['source']!r}; remove it")
    if kernel_function is not None and kernel["model"]:  # one of the two says where the kernels come from
        raise InputError(f"kernel.model ({kernel['model']!r}) has no effect beside kernel_function, which gives the"
                         " kernels itself; remove one of them")
    if kernel["source"] == "neural" and kernel_function is None:
        from ..neural.operator import load_operator  # torch only when asked for

        loaded = load_operator(kernel["model"], nx=grid.nx, pde=pde)
        kernel_function = loaded.kernel_function()
        training_range = loaded.flagged_range()  # recorded by the trainer, with a tolerance
    source = source_of(kernel["source"], update_every=kernel["update_every"], kernel_function=kernel_function,
                       lambda_hat_range=training_range)
    loop = ClosedLoop(
        grid, lam, plant=pde, source=source,
        lambda_hat0=np.asarray(adaptation["lambda_hat0"], dtype=np.float64),
        u0=np.asarray(config["plant"]["u0"], dtype=np.float64),
        gain=adaptation["gain"], lambda_bar=adaptation["lambda_bar"],
        scheme=kernel["scheme"], quadrature=kernel["quadrature"], log_every=log_every or output["log_every"],
        # output.field_plants is an upper bound: a smaller batch (--plants 2) logs all of its plants
        field_plants=min(output["field_plants"], len(lam)) if field_plants is None and output["field_plants"] is not None
        else field_plants,
        divergence_bound=output["divergence_bound"],
    )
    return loop, lam, parameters


def memory_estimate(config: dict, *, plants: int | None = None) -> int:
    """Bytes a run of the resolved scenario allocates (state, scratch, stored kernels, logs, the
    reference kernels at a log time), from the configuration alone."""
    plants = config["plant"]["plants"] if plants is None else plants
    nx, kernel, output = config["grid"]["nx"], config["kernel"], config["output"]
    field = min(plants, 64) if output["field_plants"] is None else min(output["field_plants"], plants)
    entries = steps_of(config) // output["log_every"] + 1
    source = source_of(kernel["source"], update_every=kernel["update_every"], estimate=True)
    pde = plant_class(config["plant"].get("pde", DEFAULT_PLANT))
    per_plant = loop_memory_per_plant(nx, entries, components=pde.components,
                                      stored_bytes=source.memory_per_plant(cells=pde.cells(nx)), field_fraction=field / plants)
    # the reference and the source's kernels at one log time (float64, the class's kernel cells)
    transient = 3 * field * pde.cells(nx) * 8 if kernel["reference"] else 0
    return plants * (per_plant + 4 * nx * 8) + transient  # plus lambda, lambda_hat0, u0 and the final copies


def check_memory(config: dict) -> int:
    """Refuse a scenario whose run would not fit in memory, before anything is allocated."""
    estimate = memory_estimate(config)
    require_memory(estimate, f"a run of {config['plant']['plants']} plant(s) x {steps_of(config)} steps",
                   "lower --plants, raise output.log_every or lower output.field_plants")
    return estimate


#: what :meth:`SimulationResult.save` writes into its folder
OUTPUTS = ("summary.json", "trajectory.npz")


def claim_outputs(out_dir, record_path=None) -> None:
    """simulate's outputs, before any work: nothing in ``out_dir`` that tisim did not write is replaced
    (:mod:`tisim.core.outputs`), and the recording is a file of its own, not the folder or one of its files."""
    OutputFolder(out_dir).claim(OUTPUTS)
    if record_path is None:
        return
    out = Path(out_dir).resolve()
    if Path(record_path).resolve() in {out, *(out / name for name in OUTPUTS)}:
        raise InputError(f"--record {record_path} is the --out folder or one of its files; give the recording a"
                         " file name of its own (e.g. --record run.rrd)")


@dataclass
class SimulationResult:
    """A finished run: the resolved ``config``, the :class:`LoopLogs`, the true ``lam`` and the summary."""

    config: dict
    logs: LoopLogs
    lam: np.ndarray
    x: np.ndarray
    summary: dict
    loop: ClosedLoop | None = None  # what ran (the recorder asks it for the kernels it used)

    def save(self, out_dir: str | Path) -> Path:
        """Write ``summary.json`` and ``trajectory.npz`` (time vector, logged arrays) under ``out_dir``;
        files of those names there that tisim did not write are refused (:mod:`tisim.core.outputs`)."""
        out = require(out_dir, "output folder", "out_dir")  # judged by what it is (tisim.core.paths)
        folder = OutputFolder(out, "out_dir")
        folder.claim(OUTPUTS)
        out.mkdir(parents=True, exist_ok=True)
        arrays = {"time": self.logs.time, "x": self.x, "lambda": self.lam, "u": self.logs.u,
                  "lambda_hat": self.logs.lambda_hat, "diverged": self.logs.diverged}
        for index, name in enumerate(SCALARS):
            arrays[name] = self.logs.scalars[:, :, index]
        if self.logs.kernel_error is not None:
            arrays["kernel_rel_l2"] = self.logs.kernel_error
        if self.logs.kernel_failed is not None:
            arrays["kernel_failed"] = self.logs.kernel_failed
            arrays["out_of_range"] = self.logs.out_of_range
        def write(tmp: Path) -> None:
            with open(tmp, "wb") as handle:  # a file object: savez would add ".npz" to a temporary name
                np.savez_compressed(handle, **arrays)

        folder.write("trajectory.npz", write)
        folder.write_text("summary.json", json.dumps(self.summary, indent=2, allow_nan=False))
        return out


def _finite_or_none(values: np.ndarray, diverged: np.ndarray) -> list:
    return [None if (d or not np.isfinite(v)) else float(v) for v, d in zip(values, diverged, strict=True)]


def simulate(scenario="seed", *, plants: int | None = None, overrides: dict | None = None,
             progress: Callable[[int, int], None] | None = None, kernel_function: Callable | None = None,
             **sections) -> SimulationResult:
    """Run a scenario (built-in name, TOML path or dict) and return a :class:`SimulationResult`.

    Section keywords override the scenario: ``simulate("seed", kernel={"source": "exact"})``.
    ``kernel_function`` (lambda_hat (B, N) -> kernels) is the neural source's kernel, given instead of
    ``kernel.model``: ``simulate("seed", kernel={"source": "neural"}, kernel_function=fn)``.
    ``progress(steps_done, steps_total)`` is called as chunks finish.
    """
    merged = dict(overrides or {})
    for section, values in sections.items():
        merged.setdefault(section, {}).update(values)
    config = resolve(scenario, plants=plants, overrides=merged, kernel_function=kernel_function is not None)
    check_memory(config)
    runtime = ensure_initialized()
    loop, lam, parameters = build_loop(config, kernel_function)
    steps = steps_of(config)
    callback = (lambda done: progress(done, steps)) if progress else None
    compiled, start = compile_seconds(), time.perf_counter()
    logs = loop.run(steps, progress=callback, reference_kernels=config["kernel"]["reference"])
    compile_s = compile_seconds() - compiled  # the kernels' first calls in this run (tisim.core.compiling)
    wall = max(0.0, time.perf_counter() - start - compile_s)
    final_u, final_lambda_hat = logs.final_u, logs.final_lambda_hat
    diverged = logs.diverged
    stopped = diverged | logs.kernel_failed  # their final state is from when they stopped: no final figures
    summary = {
        "plants": loop.batch,
        "steps": steps,
        "t_end": config["grid"]["t_end"],
        "wall_s": wall,  # the run's own time: loop.run (steps, host refreshes, logs, reference kernels) less compile_s
        "compile_s": compile_s,
        "plant_steps_per_s": loop.batch * steps / wall if wall > 0 else None,
        "final_u_l2": _finite_or_none(l2_norm(final_u), stopped),
        "final_u_max": _finite_or_none(np.abs(final_u).max(axis=-1), stopped),
        "final_lambda_err_l2": _finite_or_none(l2_norm(lam - final_lambda_hat), stopped),
        "diverged": diverged.tolist(),
        "diverged_time": [None if np.isnan(t) else float(t) for t in logs.diverged_time],
        "kernel_failed": logs.kernel_failed.tolist(),
        "kernel_failed_time": [None if np.isnan(t) else float(t) for t in logs.kernel_failed_time],
        "out_of_range": logs.out_of_range.tolist(),
        "out_of_range_time": [None if np.isnan(t) else float(t) for t in logs.out_of_range_time],
        "parameters": parameters,
        "memory_per_plant_bytes": loop.memory_per_plant_bytes(steps),
        "runtime": {"arch": runtime.arch, "precision": runtime.precision},
        "config": config,
    }
    if logs.kernel_error is not None:
        errors = logs.kernel_error
        summary["kernel_rel_l2_mean"] = float(np.nanmean(errors)) if np.isfinite(errors).any() else None
        summary["kernel_rel_l2_max"] = float(np.nanmax(errors)) if np.isfinite(errors).any() else None
    summary["tisim_version"] = __version__
    return SimulationResult(config=config, logs=logs, lam=lam, x=loop.grid.x, summary=summary, loop=loop)
