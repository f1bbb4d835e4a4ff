"""Heatmaps as scalar images: a colormap over a fixed value range, a colour scale and axis labels.

Each heatmap is a 2D view whose origin holds four entities:

- ``image``: a ``DepthImage`` of the values (float32), coloured by the viewer with ``colormap``
  over ``[lo, hi]``; hovering a pixel shows its value;
- ``mask`` (optional): an opaque neutral grey over the pixels that are not data (the half of
  the kernel's square outside the triangle), drawn above the image;
- ``scale``: a vertical strip of the colormap from ``lo`` (bottom) to ``hi`` (top) beside the
  image, with the values as labels (``scale_labels``);
- ``axes``: the axis names and end values as labels around the image.

Pixel (row 0) is the top of the image; callers orient their arrays so that "up" is the
larger coordinate.
"""

from __future__ import annotations

from dataclasses import dataclass

import numpy as np
import rerun as rr

__all__ = ["Heatmap", "value_range", "bounds", "log_frame", "log_spacetime", "SPACETIME_ASPECT", "SPACETIME_QUANTILE"]

MASK_GREY = (128, 128, 128, 255)
#: width / height the space-time image u(t, x) is drawn at (its panels are wider than tall)
SPACETIME_ASPECT = 2.0
#: a space-time colour scale ends at this quantile of |value| (an early spike saturates)
SPACETIME_QUANTILE = 0.995
_LABEL = (200, 200, 200)
_SCALE_STEPS = 64


@dataclass(frozen=True)
class Heatmap:
    """A heatmap's entity, its pixel size, the width it is drawn at, and its colour mapping."""

    entity: str
    height: int  # pixels (rows)
    width: int  # pixels (columns)
    lo: float
    hi: float
    colormap: str
    shown_width: float | None = None  # stretch the columns to this many units (default: square pixels)
    clipped: bool = False  # values beyond [lo, hi] exist (the scale's ends read ">= hi", "<= lo")

    @property
    def shown(self) -> float:
        return float(self.width if self.shown_width is None else self.shown_width)

    def image(self, values: np.ndarray) -> rr.DepthImage:
        return rr.DepthImage(np.ascontiguousarray(values, dtype=np.float32), meter=1.0, colormap=self.colormap,
                             depth_range=[self.lo, self.hi])

    def format(self) -> rr.DepthImage:
        """The static part of a time-varying image (everything but the pixels)."""
        fmt = rr.components.ImageFormat(width=self.width, height=self.height, channel_datatype="F32")
        return rr.DepthImage.from_fields(format=fmt, meter=1.0, colormap=self.colormap,
                                         depth_range=[self.lo, self.hi])


def value_range(values: np.ndarray, *, symmetric: bool = False, zero: bool = False,
                quantile: float = 1.0) -> tuple[float, float]:
    """A fixed range over every frame: [-m, m] with m = the ``quantile`` of |value| if ``symmetric``,
    [0, max] if ``zero``, else [min, max]; a constant field gets a unit-wide range so that the
    colormap stays defined.  A quantile below 1 keeps one early spike from washing out the rest."""
    finite = values[np.isfinite(values)]
    if finite.size == 0:
        return -1.0, 1.0
    if symmetric:
        m = float(np.quantile(np.abs(finite), quantile))
        return (-m, m) if m > 0 else (-1.0, 1.0)
    lo, hi = (0.0 if zero else float(finite.min())), float(finite.max())
    return (lo, hi) if hi > lo else (lo - 0.5, lo + 0.5)


def bounds(height: float, shown_width: float) -> tuple[list[float], list[float]]:
    """The view's visual bounds (x range, y range) around an image and what :func:`log_frame` puts
    beside it: the axis labels left and below, the colour scale and its labels right."""
    h = float(height)
    return [-0.2 * h, shown_width + 0.55 * h], [-0.06 * h, 1.2 * h]


def _labels(recording: rr.RecordingStream, entity: str, points: list[tuple[float, float, str]]) -> None:
    recording.log(entity, rr.Points2D([p[:2] for p in points], labels=[p[2] for p in points], radii=0.01,
                                      colors=[_LABEL], show_labels=True), static=True)


def log_frame(recording: rr.RecordingStream, heat: Heatmap, *, x_name: str, x_ends: tuple[str, str],
              y_name: str, y_ends: tuple[str, str], mask: np.ndarray | None = None) -> None:
    """Log the static parts around ``heat``'s image: the stretch, the mask, the colour scale, the axes.

    ``x_ends`` / ``y_ends`` label the left/right and bottom/top edges; ``mask`` (height, width),
    True where there is data, greys out the rest.
    """
    h, w = float(heat.height), heat.shown
    if heat.shown_width is not None:
        recording.log(f"{heat.entity}/image", rr.Transform3D(scale=[w / heat.width, 1.0, 1.0]), static=True)
    if mask is not None:
        overlay = np.zeros((heat.height, heat.width, 4), dtype=np.uint8)
        overlay[~mask] = MASK_GREY
        # nearly opaque: over another image the viewer draws an image at half opacity unless told,
        # and at opacity 1 it ignores the alpha channel (the data half would turn black)
        recording.log(f"{heat.entity}/mask", rr.Image(overlay, draw_order=1.0, opacity=0.99), static=True)
        if heat.shown_width is not None:
            recording.log(f"{heat.entity}/mask", rr.Transform3D(scale=[w / heat.width, 1.0, 1.0]), static=True)
    # the colour scale: a strip of the colormap, top = hi, right of the image
    bar_w, gap = h / 14, h / 20
    strip = np.linspace(heat.hi, heat.lo, _SCALE_STEPS, dtype=np.float32)[:, None].repeat(2, axis=1)
    recording.log(f"{heat.entity}/scale", rr.DepthImage(strip, meter=1.0, colormap=heat.colormap,
                                                        depth_range=[heat.lo, heat.hi]), static=True)
    recording.log(f"{heat.entity}/scale", rr.Transform3D(translation=[w + gap, 0.0, 0.0],
                                                         scale=[bar_w / 2, h / _SCALE_STEPS, 1.0]), static=True)
    text_x = w + gap + bar_w + 0.25 * h  # labels are centred: room for '>= -1.23e+04'
    mid = 0.5 * (heat.lo + heat.hi)
    above, below = ("≥ ", "≤ ") if heat.clipped else ("", "")
    _labels(recording, f"{heat.entity}/scale_labels", [(text_x, 0.0, f"{above}{heat.hi:.3g}"),
                                                        (text_x, h / 2, f"{mid:.3g}"),
                                                        (text_x, h, f"{below}{heat.lo:.3g}")])
    _labels(recording, f"{heat.entity}/axes",
            [(0.0, h + h / 14, x_ends[0]), (w, h + h / 14, x_ends[1]), (w / 2, h + h / 14, x_name),
             (-h / 10, h, y_ends[0]), (-h / 10, 0.0, y_ends[1]), (-h / 10, h / 2, y_name)])


def log_spacetime(recording: rr.RecordingStream, entity: str, times: np.ndarray, values: np.ndarray, *,
                  colormap: str = "cyantoyellow") -> None:
    """``values`` (L, N) over (t, x) as one static heatmap ``entity``: rows x (top = 1), columns t,
    stretched to :data:`SPACETIME_ASPECT`, a signed range saturating at :data:`SPACETIME_QUANTILE`."""
    lo, hi = value_range(values, symmetric=True, quantile=SPACETIME_QUANTILE)
    nx = values.shape[1]
    heat = Heatmap(entity, height=nx, width=len(times), lo=lo, hi=hi, colormap=colormap,
                   shown_width=SPACETIME_ASPECT * nx, clipped=bool(np.nanmax(np.abs(values)) > hi))
    recording.log(f"{heat.entity}/image", heat.image(values.T[::-1]), static=True)
    log_frame(recording, heat, x_name="t (s)", x_ends=(f"{times[0]:.3g}", f"{times[-1]:.3g}"), y_name="x",
              y_ends=("0", "1"))
