"""The recordings' default layout: one tab per recorded plant, only panels with data.

Per plant: the fields as curves over x at the slider's time (bar charts, which have labelled,
auto-ranged axes), the heatmaps (2D views of scalar images with a colour scale), and the
time series.  The kernel panels are left out for the open loop (no kernel), the error panels
when the recording has no reference kernel.
"""

from __future__ import annotations

from dataclasses import dataclass

import rerun.blueprint as rrb

from .heatmap import SPACETIME_ASPECT, bounds

__all__ = ["Panels", "blueprint", "SERIES"]

#: Logged series (entity name under ``series/``) and their panel names: quantity and norm.
SERIES = {
    "U": "U(t) = ∫ k̂(1, y) u(y, t) dy  (control input)",
    "u_l2": "‖u(·, t)‖  (L2 over x)",
    "lambda_err_l2": "‖λ − λ̂(·, t)‖  (L2 over x)",
    "lyapunov": "V(t) = ½ log(1 + ‖ŵ‖²) + ‖λ − λ̂‖² / 2γ",
}
KERNEL_ERROR_SERIES = "‖k̂ − k_fd‖ / ‖k_fd‖  (rel. L2 on the triangle)"


@dataclass(frozen=True)
class Panels:
    """What one recording holds, so that the layout shows nothing else."""

    plants: tuple[int, ...]
    nx: int  # grid points (the heatmaps' pixel height)
    kernel: bool  # the loop used a kernel (not the open loop)
    error: bool  # a reference kernel was computed (and the backend is not its own reference)


def _heatmap_view(name: str, origin: str, nx: int, shown_width: float) -> rrb.Spatial2DView:
    x_range, y_range = bounds(nx, shown_width)
    return rrb.Spatial2DView(name=name, origin=origin, visual_bounds=rrb.VisualBounds2D(x_range=x_range, y_range=y_range))


def _series_view(name: str, origin: str) -> rrb.TimeSeriesView:
    return rrb.TimeSeriesView(name=name, origin=origin, plot_legend=rrb.PlotLegend(visible=False))


def _plant_layout(base: str, panels: Panels) -> rrb.Horizontal:
    n = panels.nx
    fields = rrb.Vertical(
        rrb.BarChartView(name="u(x) at the slider's time", origin=f"/{base}/u"),
        rrb.BarChartView(name="λ̂(x) estimate (blue) vs λ(x) true (red), at the slider's time", origin=f"/{base}/lambda"),
        _heatmap_view("u over (t, x)  (colour: u)", f"/{base}/u_spacetime", n, SPACETIME_ASPECT * n),
    )
    series = [_series_view(label, f"/{base}/series/{key}") for key, label in SERIES.items()]
    columns = [fields]
    if panels.kernel:
        kernel = [
            rrb.BarChartView(name="k̂(1, y) (green) at the slider's time" + (", k_fd(1, y) (red)" if panels.error else ""),
                             origin=f"/{base}/kernel_row"),
            _heatmap_view("k̂(x, y) on 0 ≤ y ≤ x ≤ 1  (colour: k̂)", f"/{base}/kernel", n, n),
        ]
        if panels.error:
            kernel.append(_heatmap_view("|k̂ − k_fd|(x, y)  (colour: abs. error)", f"/{base}/kernel_error", n, n))
            series.append(_series_view(KERNEL_ERROR_SERIES, f"/{base}/series/kernel_rel_l2"))
        columns.append(rrb.Vertical(*kernel))
    columns.append(rrb.Vertical(*series, rrb.TextDocumentView(name="scenario", origin="/scenario")))
    return rrb.Horizontal(*columns, name=base.replace("_", " "))


def blueprint(panels: Panels) -> rrb.Blueprint:
    """The default layout (a tab per plant when there are several), opened at the run's last time
    (the time panel follows the latest data, so that a file opens where the run ended)."""
    layouts = [_plant_layout(f"plant_{p}", panels) for p in panels.plants]
    root = layouts[0] if len(layouts) == 1 else rrb.Tabs(*layouts)
    time_panel = rrb.TimePanel(state="collapsed", timeline="sim_time", play_state="following")
    return rrb.Blueprint(root, time_panel, collapse_panels=True)
