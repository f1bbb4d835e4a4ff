"""The recordings' default layout: one tab per recorded plant, only panels with data.

Per plant: the fields as curves over x at the slider's time (bar charts, which have labelled,
auto-ranged axes), the heatmaps (2D views of scalar images with a colour scale), and the
time series.  The kernel's panels are the plant class's (:mod:`tisim.viz.plant_views`: the
triangle's heatmaps for reaction-diffusion, curves over x for transport); they are left out for
the open loop (no kernel), the error panels when the recording has no reference kernel.
"""

from __future__ import annotations

from dataclasses import dataclass

import rerun.blueprint as rrb

from .heatmap import SPACETIME_ASPECT, bounds

__all__ = ["Panels", "blueprint", "heatmap_view", "series_view"]


@dataclass(frozen=True)
class Panels:
    """What one recording holds, so that the layout shows nothing else."""

    plants: tuple[int, ...]
    nx: int  # grid points (the heatmaps' pixel height)
    kernel: bool  # the loop used a kernel (not the open loop)
    error: bool  # a reference kernel was computed (and the source is not its own reference)
    view: object  # the plant class's view (:class:`tisim.viz.plant_views.PlantView`)


def heatmap_view(name: str, origin: str, nx: int, shown_width: float) -> rrb.Spatial2DView:
    """A 2D view framing a heatmap of ``nx`` rows drawn ``shown_width`` wide, with its scale and labels."""
    x_range, y_range = bounds(nx, shown_width)
    return rrb.Spatial2DView(name=name, origin=origin, visual_bounds=rrb.VisualBounds2D(x_range=x_range, y_range=y_range))


def series_view(name: str, origin: str) -> rrb.TimeSeriesView:
    return rrb.TimeSeriesView(name=name, origin=origin, plot_legend=rrb.PlotLegend(visible=False))


def _plant_layout(base: str, panels: Panels) -> rrb.Horizontal:
    n, view = panels.nx, panels.view
    fields = rrb.Vertical(
        rrb.BarChartView(name="u(x) at the slider's time", origin=f"/{base}/u"),
        rrb.BarChartView(name=f"{view.estimate}(x) estimate (blue) vs {view.symbol}(x) true (red), at the slider's time",
                         origin=f"/{base}/{view.coefficient}"),
        heatmap_view("u over (t, x)  (colour: u)", f"/{base}/u_spacetime", n, SPACETIME_ASPECT * n),
    )
    series = [series_view(label, f"/{base}/series/{key}") for key, (_, label) in view.series().items()]
    columns = [fields]
    if panels.kernel:
        if panels.error:
            series.append(series_view(view.error_series, f"/{base}/series/kernel_rel_l2"))
        columns.append(rrb.Vertical(*view.kernel_views(base, n, panels.error)))
    columns.append(rrb.Vertical(*series, rrb.TextDocumentView(name="scenario", origin="/scenario")))
    return rrb.Horizontal(*columns, name=base.replace("_", " "))


def blueprint(panels: Panels) -> rrb.Blueprint:
    """The default layout (a tab per plant when there are several), opened at the run's last time
    (the time panel follows the latest data, so that a file opens where the run ended)."""
    layouts = [_plant_layout(f"plant_{p}", panels) for p in panels.plants]
    root = layouts[0] if len(layouts) == 1 else rrb.Tabs(*layouts)
    time_panel = rrb.TimePanel(state="collapsed", timeline="sim_time", play_state="following")
    return rrb.Blueprint(root, time_panel, collapse_panels=True)
