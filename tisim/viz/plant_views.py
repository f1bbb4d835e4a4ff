"""What a recording shows differently per plant class: its coefficient's name and its kernel's view.

Everything else in a recording (u(x), u over (t, x), the estimate against the truth, the series,
the scenario) is the same for every class (:mod:`tisim.viz.recording`).  :func:`plant_view` reads
what differs from the class itself (:func:`tisim.loop.plants.plant_class`):

- its coefficient's name (``lambda``, ``beta``): the entities ``<coefficient>/estimate``,
  ``<coefficient>/true`` and ``series/<coefficient>_err_l2``, and the panels' labels (λ, β);
- its kernel's shape per plant, which picks the kernel's view:

  - (N, N), a kernel on the triangle (reaction-diffusion, :class:`TriangleView`):
    ``kernel_row/estimate`` k_hat(1, y) (and ``kernel_row/fd``, the reference's row) at every log
    time, ``kernel/image`` k_hat on the triangle and ``kernel_error/image`` |k_hat - k_fd| as
    scalar images at most ``heatmap_frames`` log times;
  - (N,), a kernel of one variable (transport, :class:`LineView`): ``kernel/estimate`` k_hat(x)
    (and ``kernel/fd``, the reference kernel k_fd(x) of the same estimate) and ``kernel_error``
    k_hat(x) - k_fd(x) as curves at every log time, and ``kernel_spacetime/image`` k_hat over
    (t, x) as one static heatmap.

The reference kernel is the class's solver (``plant.solve``) at the run's kernel rule.
"""

from __future__ import annotations

from dataclasses import dataclass

import numpy as np
import rerun as rr
import rerun.blueprint as rrb

from ..loop.plants import DEFAULT_PLANT, plant_class
from .blueprint import heatmap_view
from .columns import COLOURS, REFERENCE_WIDTH, log_bars
from .heatmap import SPACETIME_ASPECT, Heatmap, log_frame, log_spacetime, value_range

__all__ = ["PlantView", "TriangleView", "LineView", "plant_view", "triangle_mask", "triangle_images"]



@dataclass(frozen=True)
class PlantView:
    """A plant class's part of a recording (the kernel's part is the subclass's)."""

    coefficient: str = "lambda"  # the entity name of the coefficient and its estimate
    symbol: str = "λ"  # its label
    estimate: str = "λ̂"  # its estimate's label
    lyapunov: str = "½ log(1 + ‖ŵ‖²)"  # the first term of its Lyapunov functional
    control = ""  # U's formula (the control law's integral)
    error_norm = ""  # where the kernel's relative L2 error is taken

    def series(self) -> dict[str, tuple[str, str]]:
        """The logged series: entity name under ``series/`` -> (the loop's scalar, the panel's name)."""
        s, e = self.symbol, self.estimate
        return {"U": ("U", f"U(t) = {self.control}  (control input)"),
                "u_l2": ("u_l2", "‖u(·, t)‖  (L2 over x)"),
                f"{self.coefficient}_err_l2": ("lambda_err_l2", f"‖{s} − {e}(·, t)‖  (L2 over x)"),
                "lyapunov": ("lyapunov", f"V(t) = {self.lyapunov} + ‖{s} − {e}‖² / 2γ")}

    @property
    def error_series(self) -> str:
        return f"‖k̂ − k_fd‖ / ‖k_fd‖  (rel. L2 {self.error_norm})"

    def log_kernels(self, recording: rr.RecordingStream, base: str, x: np.ndarray, times: np.ndarray,
                    kernels: np.ndarray, reference: np.ndarray | None, heatmap_frames: int) -> dict[str, np.ndarray]:
        """Log the kernel's static parts and images; return its curves over x ((L, N) per entity under
        ``base``), sent with the other curves.  ``reference`` is None without a reference kernel."""
        raise NotImplementedError

    def kernel_views(self, base: str, nx: int, error: bool) -> list:
        """The kernel's panels (``error``: with the reference kernel and the error)."""
        raise NotImplementedError


def triangle_mask(n: int) -> np.ndarray:
    """True on the triangle 0 <= y <= x in the images' orientation (columns x, rows y top-down)."""
    return np.tril(np.ones((n, n), dtype=bool)).T[::-1]


def triangle_images(kernels: np.ndarray) -> np.ndarray:
    """(L, N, N) kernels k[x, y] as images: columns x, rows y (top = y = 1), NaN above the diagonal."""
    n = kernels.shape[-1]
    images = np.ascontiguousarray(np.transpose(kernels, (0, 2, 1))[:, ::-1, :], dtype=np.float32)
    images[:, ~triangle_mask(n)] = np.nan
    return images


def _log_kernel_images(recording, entity: str, times: np.ndarray, images: np.ndarray, colormap: str,
                       *, zero: bool) -> None:
    lo, hi = value_range(images, zero=zero)
    n = images.shape[-1]
    heat = Heatmap(entity, height=n, width=n, lo=lo, hi=hi, colormap=colormap)
    recording.log(f"{entity}/image", heat.format(), static=True)
    recording.send_columns(f"{entity}/image", indexes=[rr.TimeColumn("sim_time", duration=times)],
                           columns=rr.DepthImage.columns(buffer=images.view(np.uint8).reshape(len(times), -1)))
    log_frame(recording, heat, x_name="x", x_ends=("0", "1"), y_name="y", y_ends=("0", "1"), mask=triangle_mask(n))


def evenly_spaced(count: int, frames: int) -> np.ndarray:
    """At most ``frames`` evenly spaced indices among ``count`` log times."""
    return np.unique(np.linspace(0, count - 1, min(count, frames)).round().astype(int))


@dataclass(frozen=True)
class TriangleView(PlantView):
    """A kernel k(x, y) on the triangle 0 <= y <= x <= 1: its row at x = 1 as a curve, the triangle
    (and the error) as heatmaps at ``heatmap_frames`` log times."""

    control = "∫ k̂(1, y) u(y, t) dy"
    error_norm = "on the triangle"

    def log_kernels(self, recording, base, x, times, kernels, reference, heatmap_frames):
        frames = evenly_spaced(len(times), heatmap_frames)
        log_bars(recording, f"{base}/kernel_row/estimate", x, COLOURS["row"])
        curves = {"kernel_row/estimate": kernels[:, -1, :]}
        if reference is not None:
            log_bars(recording, f"{base}/kernel_row/fd", x, COLOURS["fd"], REFERENCE_WIDTH)
            curves["kernel_row/fd"] = reference[:, -1, :]
            _log_kernel_images(recording, f"{base}/kernel_error", times[frames],
                               triangle_images(np.abs(kernels[frames] - reference[frames])), "plasma", zero=True)
        _log_kernel_images(recording, f"{base}/kernel", times[frames], triangle_images(kernels[frames]),
                           "viridis", zero=False)
        return curves

    def kernel_views(self, base, nx, error):
        views = [rrb.BarChartView(name="k̂(1, y) (green) at the slider's time" + (", k_fd(1, y) (red)" if error else ""),
                                  origin=f"/{base}/kernel_row"),
                 heatmap_view("k̂(x, y) on 0 ≤ y ≤ x ≤ 1  (colour: k̂)", f"/{base}/kernel", nx, nx)]
        if error:
            views.append(heatmap_view("|k̂ − k_fd|(x, y)  (colour: abs. error)", f"/{base}/kernel_error", nx, nx))
        return views


@dataclass(frozen=True)
class LineView(PlantView):
    """A kernel k(x) of one variable: k_hat(x) over the reference and the error as curves over x at the
    slider's time, k_hat over (t, x) as a space-time heatmap."""

    control = "∫ k̂(1 − y) u(y, t) dy"
    error_norm = "over x"

    def log_kernels(self, recording, base, x, times, kernels, reference, heatmap_frames):
        log_bars(recording, f"{base}/kernel/estimate", x, COLOURS["row"])
        curves = {"kernel/estimate": kernels}
        if reference is not None:
            log_bars(recording, f"{base}/kernel/fd", x, COLOURS["fd"], REFERENCE_WIDTH)
            log_bars(recording, f"{base}/kernel_error", x, COLOURS["error"])
            curves.update({"kernel/fd": reference, "kernel_error": kernels - reference})
        log_spacetime(recording, f"{base}/kernel_spacetime", times, kernels)
        return curves

    def kernel_views(self, base, nx, error):
        views = [rrb.BarChartView(name="k̂(x) (green) at the slider's time" + (", k_fd(x) (red)" if error else ""),
                                  origin=f"/{base}/kernel")]
        if error:
            views.append(rrb.BarChartView(name="k̂(x) − k_fd(x) at the slider's time (error)",
                                          origin=f"/{base}/kernel_error"))
        views.append(heatmap_view("k̂ over (t, x)  (colour: k̂)", f"/{base}/kernel_spacetime", nx,
                                  SPACETIME_ASPECT * nx))
        return views


_VIEWS = {2: TriangleView, 1: LineView}  # by the kernel's dimensions per plant


def plant_view(pde: str = DEFAULT_PLANT) -> PlantView:
    """The view of plant class ``pde`` (a name of :data:`tisim.loop.plants.PLANT_NAMES`)."""
    plant = plant_class(pde)
    dims = len(plant.kernel_shape(2))
    if dims not in _VIEWS:
        raise ValueError(f"no recording view for kernels of {dims} dimensions (plant class {plant.name})")
    labels = plant.labels  # the class's own: its symbol, its estimate's, its functional's first term
    return _VIEWS[dims](coefficient=plant.coefficient, symbol=labels["symbol"], estimate=labels["estimate"],
                        lyapunov=labels["lyapunov"])
