"""Rerun recordings of closed-loop runs (``tisim.viz`` is the only package that imports rerun; pinned to 0.41).

For each recorded plant ``p`` (entity paths under ``plant_p/``), on the ``sim_time`` timeline:

- ``u``: u(x, t) as a bar chart over x (one bar per grid point), at every log time;
- ``lambda/estimate`` (lambda_hat, every log time) beside the static ``lambda/true``;
- ``u_spacetime/image``: u over (t, x) as one static scalar image (rows x, top = 1; columns t),
  stretched to fit its panel, with a colour scale (:mod:`tisim.viz.heatmap`);
- ``kernel_row/estimate``: k_hat(1, y) at every log time (and ``kernel_row/fd``, k_fd(1, y), when a
  reference kernel is computed); ``kernel/image``: k_hat on the triangle 0 <= y <= x <= 1 (columns
  x, rows y, top = 1) as scalar images, the other half greyed out (``kernel/mask``), at most
  ``heatmap_frames`` evenly spaced log times; ``kernel_error/image``: |k_hat - k_fd| likewise;
- ``series/*``: U, ||u||, ||lambda - lambda_hat||, V and the kernel's relative L2 error.

The open loop (no kernel) has no kernel entities; a run without a reference kernel (or the fd
backend, its own reference) has no error entities.  The scenario goes in as static metadata
(``scenario``); the default blueprint (:mod:`tisim.viz.blueprint`) shows only what was logged.
"""

from __future__ import annotations

import json
import time
from pathlib import Path

import numpy as np
import rerun as rr

from ..core.kernel import solve_kernel
from ..loop.closed_loop import SCALARS
from .blueprint import KERNEL_ERROR_SERIES, SERIES, Panels, blueprint
from .columns import bar_values_column
from .heatmap import SPACETIME_ASPECT, Heatmap, log_frame, value_range

__all__ = ["record_simulation", "recorded_kernels", "RERUN_VERSION", "HEATMAP_FRAMES"]

RERUN_VERSION = rr.__version__
#: Most kernel images per plant (evenly spaced log times; the curves keep every log time).
HEATMAP_FRAMES = 256
_SPACETIME_QUANTILE = 0.995  # the space-time colour scale ends at this quantile of |u| (an early spike saturates)
#: reference curves (true lambda, k_fd(1, y)) are thinner bars drawn over the estimate's
_REFERENCE_WIDTH = 0.35
_COLOURS = {"u": (90, 170, 230), "estimate": (80, 140, 230), "true": (230, 80, 80), "row": (120, 200, 90),
            "fd": (230, 80, 80)}


def _panels(result, plants: list[int]) -> Panels:
    kernel = result.config["kernel"]
    has_kernel = kernel["backend"] != "open"
    error = has_kernel and bool(kernel["reference"]) and kernel["backend"] != "fd" and result.logs.kernel_error is not None
    return Panels(plants=tuple(plants), nx=int(result.x.size), kernel=has_kernel, error=error)


def recorded_kernels(result, lambda_hat: np.ndarray, plant: int) -> np.ndarray:
    """The kernels (len(lambda_hat), N, N) plant ``plant``'s backend used at estimates ``lambda_hat``.

    Asks the run's loop (anything with ``backend_kernels``).  The neural function maps the loop's
    whole batch at once, a plant to a row, so each log entry goes in on its own there (the same
    plant repeated in one call would keep only the last estimate).
    """
    loop = result.loop
    if loop is None:
        return solve_kernel(lambda_hat, result.config["kernel"]["scheme"])
    if result.config["kernel"]["backend"] != "neural":
        return loop.backend_kernels(lambda_hat, np.full(len(lambda_hat), plant))
    return np.stack([loop.backend_kernels(row[None], np.array([plant]))[0] for row in lambda_hat])


def _bars(recording, entity: str, x: np.ndarray, colour, width: float = 1.0) -> None:
    """A bar chart's static parts (abscissa x, bars ``width`` grid steps wide, colour); the values go per time."""
    widths = np.full(x.size, width * (x[1] - x[0]), dtype=np.float32)
    recording.log(entity, [rr.components.TensorDataBatch(x).described(rr.BarChart.descriptor_abscissa()),
                           rr.components.LengthBatch(widths).described(rr.BarChart.descriptor_widths()),
                           rr.components.ColorBatch([colour]).described(rr.BarChart.descriptor_color())], static=True)


def _log_curves(recording, base: str, index, curves: dict[str, np.ndarray]) -> None:
    """Bar charts over x, one per log time: ``curves`` maps an entity under ``base`` to (L, N) values."""
    for entity, values in curves.items():
        recording.send_columns(f"{base}/{entity}", indexes=index, columns=[bar_values_column(values)])


def _log_spacetime(recording, base: str, times: np.ndarray, u: np.ndarray) -> None:
    lo, hi = value_range(u, symmetric=True, quantile=_SPACETIME_QUANTILE)
    nx = u.shape[1]
    heat = Heatmap(f"{base}/u_spacetime", height=nx, width=len(times), lo=lo, hi=hi, colormap="cyantoyellow",
                   shown_width=SPACETIME_ASPECT * nx, clipped=bool(np.nanmax(np.abs(u)) > hi))
    recording.log(f"{heat.entity}/image", heat.image(u.T[::-1]), static=True)
    log_frame(recording, heat, x_name="t (s)", x_ends=(f"{times[0]:.3g}", f"{times[-1]:.3g}"), y_name="x",
              y_ends=("0", "1"))


def _triangle_images(kernels: np.ndarray) -> np.ndarray:
    """(L, N, N) kernels k[x, y] as images: columns x, rows y (top = y = 1), NaN above the diagonal."""
    n = kernels.shape[-1]
    images = np.ascontiguousarray(np.transpose(kernels, (0, 2, 1))[:, ::-1, :], dtype=np.float32)
    images[:, ~triangle_mask(n)] = np.nan
    return images


def triangle_mask(n: int) -> np.ndarray:
    """True on the triangle 0 <= y <= x in the images' orientation (columns x, rows y top-down)."""
    return np.tril(np.ones((n, n), dtype=bool)).T[::-1]


def _log_kernel_images(recording, entity: str, times: np.ndarray, images: np.ndarray, colormap: str,
                       *, zero: bool) -> None:
    lo, hi = value_range(images, zero=zero)
    n = images.shape[-1]
    heat = Heatmap(entity, height=n, width=n, lo=lo, hi=hi, colormap=colormap)
    recording.log(f"{entity}/image", heat.format(), static=True)
    recording.send_columns(f"{entity}/image", indexes=[rr.TimeColumn("sim_time", duration=times)],
                           columns=rr.DepthImage.columns(buffer=images.view(np.uint8).reshape(len(times), -1)))
    log_frame(recording, heat, x_name="x", x_ends=("0", "1"), y_name="y", y_ends=("0", "1"), mask=triangle_mask(n))


def _log_series(recording, base: str, index, series: dict[str, tuple[str, np.ndarray]]) -> None:
    for key, (label, values) in series.items():
        recording.log(f"{base}/series/{key}", rr.SeriesLines(names=[label.split("  ")[0]]), static=True)
        recording.send_columns(f"{base}/series/{key}", indexes=index, columns=rr.Scalars.columns(scalars=values))


def _heatmap_frames(count: int, frames: int) -> np.ndarray:
    return np.unique(np.linspace(0, count - 1, min(count, frames)).round().astype(int))


def _record_plant(recording, result, p: int, panels: Panels, heatmap_frames: int) -> None:
    logs, x = result.logs, result.x
    ok = np.isfinite(logs.u[:, p]).all(axis=1) & np.isfinite(logs.lambda_hat[:, p]).all(axis=1)
    times = logs.time[ok]
    base = f"plant_{p}"
    u, lambda_hat = logs.u[ok, p], logs.lambda_hat[ok, p]
    if len(times) == 0:
        return
    _bars(recording, f"{base}/u", x, _COLOURS["u"])
    _bars(recording, f"{base}/lambda/estimate", x, _COLOURS["estimate"])
    _bars(recording, f"{base}/lambda/true", x, _COLOURS["true"], _REFERENCE_WIDTH)
    recording.log(f"{base}/lambda/true", rr.BarChart(result.lam[p]), static=True)
    curves = {"u": u, "lambda/estimate": lambda_hat}
    frames = _heatmap_frames(len(times), heatmap_frames)
    if panels.kernel:
        kernels = recorded_kernels(result, lambda_hat, p)
        _bars(recording, f"{base}/kernel_row/estimate", x, _COLOURS["row"])
        curves["kernel_row/estimate"] = kernels[:, -1, :]
        if panels.error:
            reference = solve_kernel(lambda_hat, result.config["kernel"]["scheme"])
            _bars(recording, f"{base}/kernel_row/fd", x, _COLOURS["fd"], _REFERENCE_WIDTH)
            curves["kernel_row/fd"] = reference[:, -1, :]
            _log_kernel_images(recording, f"{base}/kernel_error", times[frames],
                               _triangle_images(np.abs(kernels[frames] - reference[frames])), "plasma",
                               zero=True)
        _log_kernel_images(recording, f"{base}/kernel", times[frames], _triangle_images(kernels[frames]),
                           "viridis", zero=False)
    index = [rr.TimeColumn("sim_time", duration=times)]
    _log_curves(recording, base, index, curves)
    _log_spacetime(recording, base, times, u)
    scalars = logs.scalars[ok, p]
    series = {key: (label, scalars[:, SCALARS.index(key)]) for key, label in SERIES.items()}
    if panels.error:
        series["kernel_rel_l2"] = (KERNEL_ERROR_SERIES, logs.kernel_error[ok, p])
    _log_series(recording, base, index, series)


def _flags(result, plants: list[int]) -> str:
    """What happened to each recorded plant (diverged, kernel not finite, lambda_hat outside the model's
    training range), with the times, as the head of the scenario panel."""
    logs, lines = result.logs, []
    for p in plants:
        for name, flag, when in (("diverged", logs.diverged, logs.diverged_time),
                                 ("kernel not finite", logs.kernel_failed, logs.kernel_failed_time),
                                 ("lambda_hat left the model's training range", logs.out_of_range,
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
    path.parent.mkdir(parents=True, exist_ok=True)
    recording = rr.RecordingStream(application_id, recording_id=f"{application_id}-{path.stem}")
    recording.save(str(path), default_blueprint=blueprint(panels))
    recording.log("scenario", rr.TextDocument(_flags(result, plants) + "```json\n" + json.dumps(result.config, indent=2)
                                              + "\n```", media_type="text/markdown"), static=True)
    for p in plants:
        _record_plant(recording, result, p, panels, heatmap_frames)
    recording.flush()
    recording.disconnect()
    return {"record_s": time.perf_counter() - start, "bytes": path.stat().st_size}
