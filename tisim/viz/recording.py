"""Rerun recordings of closed-loop runs (``tisim.viz`` is the only package that imports rerun; pinned to 0.41).

For each recorded plant ``p`` (entity paths under ``plant_p/``), on the ``sim_time`` timeline,
whatever the plant class:

- ``u``: u(x, t) as a bar chart over x (one bar per grid point), at every log time;
- ``<c>/estimate`` (the estimate of the coefficient ``c``, every log time) beside the static
  ``<c>/true``; ``c`` is the class's coefficient: ``lambda`` (reaction-diffusion), ``beta`` (transport);
- ``u_spacetime/image``: u over (t, x) as one static scalar image (rows x, top = 1; columns t),
  stretched to fit its panel, with a colour scale (:mod:`tisim.viz.heatmap`);
- ``series/*``: U, ||u||, ||c - c_hat|| (``series/<c>_err_l2``), V and the kernel's relative L2
  error (``series/kernel_rel_l2``).

The kernel's entities are the class's (:mod:`tisim.viz.plant_views`): for reaction-diffusion
``kernel_row/estimate`` k_hat(1, y) at every log time (and ``kernel_row/fd``, k_fd(1, y), when a
reference kernel is computed), ``kernel/image`` k_hat on the triangle 0 <= y <= x <= 1 (columns x,
rows y, top = 1) as scalar images, the other half greyed out (``kernel/mask``), at most
``heatmap_frames`` evenly spaced log times, ``kernel_error/image`` |k_hat - k_fd| likewise; for
transport ``kernel/estimate`` k_hat(x) (and ``kernel/fd``, k_fd(x)) and ``kernel_error``
k_hat(x) - k_fd(x) at every log time, and ``kernel_spacetime/image`` k_hat over (t, x).

The open loop (no kernel) has no kernel entities; a run without a reference kernel (or the fd
source, its own reference) has no reference or error entities.  The scenario goes in as static
metadata (``scenario``); the default blueprint (:mod:`tisim.viz.blueprint`) shows only what was logged.
"""

from __future__ import annotations

import json
import os
import time
from pathlib import Path

import numpy as np
import rerun as rr

from ..core.files import atomic_write
from ..errors import diagnose_write
from ..loop.closed_loop import SCALARS
from ..loop.plants import DEFAULT_PLANT, plant_class
from .blueprint import Panels, blueprint
from .columns import COLOURS, REFERENCE_WIDTH, log_bars, log_curves
from .heatmap import log_spacetime
from .plant_views import plant_view, triangle_mask

__all__ = ["record_simulation", "recorded_kernels", "RERUN_VERSION", "HEATMAP_FRAMES", "triangle_mask"]

RERUN_VERSION = rr.__version__
#: the longest wait for Rerun's file writer to drain (a stalled sink must not hang the command)
_FLUSH_TIMEOUT_S = 600.0
#: Most kernel images per plant (evenly spaced log times; the curves keep every log time).
HEATMAP_FRAMES = 256


#: how a complete .rrd file ends: its footer's magic, then a 4-byte version (Rerun 0.41)
_FOOTER_MAGIC = b"RRF2FOOT"


def _check_complete(path: Path) -> None:
    """Refuse a recording without its footer: Rerun's file sink can fail at the end of the stream (a file
    size limit, a full disk) with only a log line, leaving a truncated file behind."""
    size = path.stat().st_size
    with path.open("rb") as handle:
        handle.seek(max(0, size - 16))
        tail = handle.read()
    if _FOOTER_MAGIC not in tail:
        code = diagnose_write(path.parent, size)
        raise OSError(code, f"{os.strerror(code)}: Rerun wrote {size:,} bytes without the recording's footer")


def _pde(result) -> str:
    return result.config["plant"].get("pde", DEFAULT_PLANT)


def _panels(result, plants: list[int]) -> Panels:
    kernel = result.config["kernel"]
    has_kernel = kernel["source"] != "open"
    error = has_kernel and bool(kernel["reference"]) and kernel["source"] != "fd" and result.logs.kernel_error is not None
    return Panels(plants=tuple(plants), nx=int(result.x.size), kernel=has_kernel, error=error,
                  view=plant_view(_pde(result)))


def recorded_kernels(result, lambda_hat: np.ndarray, plant: int) -> np.ndarray:
    """The kernels (len(lambda_hat), *kernel_shape) plant ``plant``'s kernel source used at estimates ``lambda_hat``.

    Asks the run's loop (anything with ``source_kernels``; without one, the class's solver).  The
    neural function maps the loop's whole batch at once, a plant to a row, so each log entry goes in
    on its own there (the same plant repeated in one call would keep only the last estimate).
    """
    loop = result.loop
    if loop is None:
        return plant_class(_pde(result)).solve(lambda_hat, result.config["kernel"]["scheme"])
    if result.config["kernel"]["source"] != "neural":
        return loop.source_kernels(lambda_hat, np.full(len(lambda_hat), plant))
    return np.stack([loop.source_kernels(row[None], np.array([plant]))[0] for row in lambda_hat])


def _log_series(recording, base: str, index, series: dict[str, tuple[str, np.ndarray]]) -> None:
    for key, (label, values) in series.items():
        recording.log(f"{base}/series/{key}", rr.SeriesLines(names=[label.split("  ")[0]]), static=True)
        recording.send_columns(f"{base}/series/{key}", indexes=index, columns=rr.Scalars.columns(scalars=values))


def _record_plant(recording, result, p: int, panels: Panels, heatmap_frames: int) -> None:
    logs, x, view = result.logs, result.x, panels.view
    ok = np.isfinite(logs.u[:, p]).all(axis=1) & np.isfinite(logs.lambda_hat[:, p]).all(axis=1)
    times = logs.time[ok]
    base, coefficient = f"plant_{p}", view.coefficient
    u, estimate = logs.u[ok, p], logs.lambda_hat[ok, p]
    if len(times) == 0:
        return
    log_bars(recording, f"{base}/u", x, COLOURS["u"])
    log_bars(recording, f"{base}/{coefficient}/estimate", x, COLOURS["estimate"])
    log_bars(recording, f"{base}/{coefficient}/true", x, COLOURS["true"], REFERENCE_WIDTH)
    recording.log(f"{base}/{coefficient}/true", rr.BarChart(result.lam[p]), static=True)
    curves = {"u": u, f"{coefficient}/estimate": estimate}
    if panels.kernel:
        kernels = recorded_kernels(result, estimate, p)
        reference = (plant_class(_pde(result)).solve(estimate, result.config["kernel"]["scheme"])
                     if panels.error else None)
        curves.update(view.log_kernels(recording, base, x, times, kernels, reference, heatmap_frames))
    index = [rr.TimeColumn("sim_time", duration=times)]
    log_curves(recording, base, index, curves)
    log_spacetime(recording, f"{base}/u_spacetime", times, u)
    scalars = logs.scalars[ok, p]
    series = {key: (label, scalars[:, SCALARS.index(scalar)]) for key, (scalar, label) in view.series().items()}
    if panels.error:
        series["kernel_rel_l2"] = (view.error_series, logs.kernel_error[ok, p])
    _log_series(recording, base, index, series)


def _flags(result, plants: list[int], coefficient: str) -> str:
    """What happened to each recorded plant (diverged, kernel not finite, the estimate outside the model's
    training range), with the times, as the head of the scenario panel."""
    logs, lines = result.logs, []
    for p in plants:
        for name, flag, when in (("diverged", logs.diverged, logs.diverged_time),
                                 ("kernel not finite", logs.kernel_failed, logs.kernel_failed_time),
                                 (f"{coefficient}_hat left the model's training range", logs.out_of_range,
                                  logs.out_of_range_time)):
            if flag is not None and p < len(flag) and bool(flag[p]):
                lines.append(f"- plant {p}: {name} at t = {float(when[p]):.4g}")
    return ("**Flags**\n\n" + "\n".join(lines) + "\n\n") if lines else ""


def record_simulation(result, path: str | Path, *, plants: list[int] | None = None, application_id: str = "tisim",
                      heatmap_frames: int = HEATMAP_FRAMES) -> dict:
    """Write ``result`` (a :class:`tisim.loop.simulate.SimulationResult`) to the recording ``path``.

    ``plants`` (default [0]) must be among the logged field plants.  Returns timing facts:
    ``record_s`` (the time spent here) and ``bytes``.
    """
    start = time.perf_counter()
    plants = [0] if plants is None else list(plants)
    field_plants = result.logs.u.shape[1]
    if not plants:
        raise ValueError("no plant to record")
    for p in plants:
        if not 0 <= p < field_plants:
            raise ValueError(f"plant {p} was not logged (fields are logged for plants 0..{field_plants - 1});"
                             " raise output.field_plants")
    if heatmap_frames < 1:
        raise ValueError(f"heatmap_frames must be >= 1, got {heatmap_frames}")
    panels = _panels(result, plants)
    path = Path(path)
    flags = _flags(result, plants, panels.view.coefficient)

    def write(temporary: Path) -> None:  # the whole recording, then one rename: a failed run keeps the old file
        recording = rr.RecordingStream(application_id, recording_id=f"{application_id}-{path.stem}")
        try:
            recording.save(str(temporary), default_blueprint=blueprint(panels))
            recording.log("scenario", rr.TextDocument(flags + "```json\n" + json.dumps(result.config, indent=2)
                                                      + "\n```", media_type="text/markdown"), static=True)
            for p in plants:
                _record_plant(recording, result, p, panels, heatmap_frames)
            recording.flush(timeout_sec=_FLUSH_TIMEOUT_S)
        finally:
            recording.disconnect()
        _check_complete(temporary)

    atomic_write(path, write)
    return {"record_s": time.perf_counter() - start, "bytes": path.stat().st_size}
