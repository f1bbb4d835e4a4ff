"""Rerun recordings of closed-loop runs (the only module that imports rerun; pinned to rerun-sdk 0.41).

For each recorded plant ``p`` (entity paths under ``plant_p/``), on the ``sim_time`` timeline:

- ``u``: u(x, t) as a curve over x; ``u_spacetime``: u over (t, x) as a static heatmap;
- ``lambda_hat`` against the static true ``lambda``;
- ``kernel_row``: k_hat(1, y, t); ``kernel``: k_hat on the triangle as an image (masked above
  the diagonal); ``kernel_error``: |k_hat - k_fd| when a reference kernel is computed;
- ``series/*``: U, ||u||, ||lambda - lambda_hat||, V, and the kernel's relative error.

The scenario goes in as static metadata (``scenario``).  Bulk data goes out with
``send_columns`` (one call per entity); a default blueprint lays the views out.
"""

from __future__ import annotations

import json
import time
from pathlib import Path

import numpy as np
import rerun as rr
import rerun.blueprint as rrb

from ..core.kernel import solve_kernel
from ..loop.closed_loop import SCALARS

__all__ = ["record_simulation", "blueprint", "RERUN_VERSION"]

RERUN_VERSION = rr.__version__

_SERIES = {"U": "U(t)", "u_l2": "||u||", "lambda_err_l2": "||lambda - lambda_hat||", "lyapunov": "V"}


def _colormap(values: np.ndarray, mask: np.ndarray, *, signed: bool) -> np.ndarray:
    """RGBA uint8 images of ``values`` (..., N, N): blue-white-red if signed, else white-to-red;
    transparent off ``mask``.  One colour scale for the whole stack (the largest |value| on the
    mask over every frame), so that frames compare: a growing kernel or error looks like one."""
    finite = values[..., mask]
    scale = float(np.abs(finite).max()) if finite.size else 1.0
    scale = scale if scale > 0 else 1.0
    t = np.clip(values / scale, -1.0, 1.0)
    rgba = np.zeros(values.shape + (4,), dtype=np.uint8)
    if signed:
        positive, negative = np.clip(t, 0, 1), np.clip(-t, 0, 1)
        rgba[..., 0] = 255 * (1 - negative)
        rgba[..., 1] = 255 * (1 - np.maximum(positive, negative))
        rgba[..., 2] = 255 * (1 - positive)
    else:
        rgba[..., 0] = 255
        rgba[..., 1] = 255 * (1 - t)
        rgba[..., 2] = 255 * (1 - t)
    rgba[..., 3] = np.where(mask, 255, 0)  # broadcast over the frames
    return rgba


def blueprint(plants: list[int]) -> rrb.Blueprint:
    """The default layout: fields on the left, kernels in the middle, time series on the right."""
    first = f"plant_{plants[0]}"
    return rrb.Blueprint(
        rrb.Horizontal(
            rrb.Vertical(
                rrb.Spatial2DView(name="u(x, t)", origin="/", contents=[f"/{p}/u" for p in _names(plants)]),
                rrb.Spatial2DView(name="lambda_hat vs lambda", origin="/",
                                  contents=[f"/{p}/lambda_hat" for p in _names(plants)]
                                  + [f"/{p}/lambda" for p in _names(plants)]),
                rrb.TensorView(name="u over (t, x)", origin=f"/{first}/u_spacetime"),
            ),
            rrb.Vertical(
                rrb.Spatial2DView(name="k_hat(1, y, t)", origin="/",
                                  contents=[f"/{p}/kernel_row" for p in _names(plants)]),
                rrb.Spatial2DView(name="k_hat on the triangle", origin=f"/{first}/kernel"),
                rrb.Spatial2DView(name="|k_hat - k_fd|", origin=f"/{first}/kernel_error"),
            ),
            rrb.Vertical(
                *[rrb.TimeSeriesView(name=label, origin="/", contents=[f"/{p}/series/{key}" for p in _names(plants)])
                  for key, label in {**_SERIES, "kernel_rel_l2": "kernel rel. L2 error"}.items()],
                rrb.TextDocumentView(name="scenario", origin="/scenario"),
            ),
        ),
        collapse_panels=True,
    )


def _names(plants: list[int]) -> list[str]:
    return [f"plant_{p}" for p in plants]


def record_simulation(result, path: str | Path, *, plants: list[int] | None = None,
                      application_id: str = "tisim") -> dict:
    """Write ``result`` (a :class:`tisim.simulate.SimulationResult`) to the recording ``path``.

    ``plants`` (default [0]) must be among the logged field plants.  Returns timing facts:
    ``record_s`` (the time spent here) and ``bytes``.
    """
    start = time.perf_counter()
    plants = [0] if plants is None else list(plants)
    logs, loop = result.logs, result.loop
    field_plants = logs.u.shape[1]
    for p in plants:
        if not 0 <= p < field_plants:
            raise ValueError(f"plant {p} was not logged (fields are logged for plants 0..{field_plants - 1});"
                             " raise output.field_plants")
    path = Path(path)
    path.parent.mkdir(parents=True, exist_ok=True)
    recording = rr.RecordingStream(application_id, recording_id=f"{application_id}-{path.stem}")
    recording.save(str(path), default_blueprint=blueprint(plants))
    nx = result.x.size
    x = result.x
    mask = np.tril(np.ones((nx, nx), dtype=bool))
    recording.log("scenario", rr.TextDocument("```json\n" + json.dumps(result.config, indent=2) + "\n```",
                                              media_type="text/markdown"), static=True)
    fmt = rr.components.ImageFormat(width=nx, height=nx, color_model="RGBA", channel_datatype="U8")
    for p in plants:
        ok = np.isfinite(logs.u[:, p]).all(axis=1)
        times = logs.time[ok]
        index = [rr.TimeColumn("sim_time", duration=times)]
        base = f"plant_{p}"
        u, lambda_hat = logs.u[ok, p], logs.lambda_hat[ok, p]
        recording.send_columns(f"{base}/u", indexes=index, columns=rr.LineStrips2D.columns(
            strips=[np.column_stack([x, row]) for row in u]).partition([1] * len(times)))
        recording.send_columns(f"{base}/lambda_hat", indexes=index, columns=rr.LineStrips2D.columns(
            strips=[np.column_stack([x, row]) for row in lambda_hat]).partition([1] * len(times)))
        recording.log(f"{base}/lambda", rr.LineStrips2D([np.column_stack([x, result.lam[p]])],
                                                        colors=[[200, 60, 60]]), static=True)
        recording.log(f"{base}/u_spacetime", rr.Tensor(u, dim_names=["t", "x"]), static=True)
        kernels = loop.backend_kernels(lambda_hat, np.full(len(times), p)) if loop is not None else \
            solve_kernel(lambda_hat, result.config["kernel"]["scheme"])
        recording.send_columns(f"{base}/kernel_row", indexes=index, columns=rr.LineStrips2D.columns(
            strips=[np.column_stack([x, row]) for row in kernels[:, -1, :]]).partition([1] * len(times)))
        recording.log(f"{base}/kernel", rr.Image.from_fields(format=fmt), static=True)
        images = _colormap(kernels, mask, signed=True)
        recording.send_columns(f"{base}/kernel", indexes=index,
                               columns=rr.Image.columns(buffer=images.reshape(len(times), -1)))
        scalars = logs.scalars[ok, p]
        for key in _SERIES:
            recording.log(f"{base}/series/{key}", rr.SeriesLines(names=[f"{_SERIES[key]} ({base})"]), static=True)
            recording.send_columns(f"{base}/series/{key}", indexes=index,
                                   columns=rr.Scalars.columns(scalars=scalars[:, SCALARS.index(key)]))
        if result.config["kernel"]["reference"] and logs.kernel_error is not None:
            reference = kernels if result.config["kernel"]["backend"] == "fd" else \
                solve_kernel(lambda_hat, result.config["kernel"]["scheme"])
            recording.log(f"{base}/kernel_error", rr.Image.from_fields(format=fmt), static=True)
            errors = _colormap(np.abs(kernels - reference), mask, signed=False)
            recording.send_columns(f"{base}/kernel_error", indexes=index,
                                   columns=rr.Image.columns(buffer=errors.reshape(len(times), -1)))
            recording.log(f"{base}/series/kernel_rel_l2", rr.SeriesLines(names=[f"kernel rel. L2 ({base})"]),
                          static=True)
            recording.send_columns(f"{base}/series/kernel_rel_l2", indexes=index,
                                   columns=rr.Scalars.columns(scalars=logs.kernel_error[ok, p]))
    recording.flush()
    recording.disconnect()
    return {"record_s": time.perf_counter() - start, "bytes": path.stat().st_size}
