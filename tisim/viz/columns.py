"""Curves over x as bar charts, and the columns of 1D tensors they are sent in.

``rr.BarChart`` values are ``TensorData``, and the SDK's converter refuses batches, so per-time
bar charts would need one ``rr.log`` per log time (about 1 ms each).  Here the whole (L, N)
array becomes one Arrow column of L tensors of shape (N,), sent in one call
(:func:`bar_values_column`); :func:`log_bars` logs a chart's static parts, :func:`log_curves`
its values at every log time.
"""

from __future__ import annotations

import numpy as np
import pyarrow as pa
import rerun as rr

__all__ = ["bar_values_column", "log_bars", "log_curves", "COLOURS", "REFERENCE_WIDTH"]

#: the bar charts' colours: the state, an estimate over its truth, a kernel over its reference, an error
COLOURS = {"u": (90, 170, 230), "estimate": (80, 140, 230), "true": (230, 80, 80), "row": (120, 200, 90),
           "fd": (230, 80, 80), "error": (230, 150, 60)}
#: reference curves (the true coefficient, the reference kernel) are thinner bars drawn over the estimate's
REFERENCE_WIDTH = 0.35


class _Batch:
    """The smallest ``ComponentBatchLike``: an Arrow array."""

    def __init__(self, array: pa.Array) -> None:
        self.array = array

    def as_arrow_array(self) -> pa.Array:
        return self.array


def _tensors(values: np.ndarray) -> pa.Array:
    """(L, N) float64 values as L ``TensorData`` of shape (N,) (the layout of the SDK's converter)."""
    data_type = rr.components.TensorDataBatch._ARROW_DATATYPE
    count, n = values.shape
    rows = np.arange(count + 1, dtype=np.int32)
    shape = pa.ListArray.from_arrays(pa.array(rows), pa.array(np.full(count, n, dtype=np.uint64)))
    names = pa.nulls(count, type=data_type.field("names").type)
    union = data_type.field("buffer").type
    slot = [f.name for f in union].index("F64")
    children = [pa.nulls(0, type=f.type) for f in union]
    children[slot] = pa.ListArray.from_arrays(pa.array(rows * n), pa.array(np.ascontiguousarray(values, dtype=np.float64).ravel())
                                              ).cast(union[slot].type)
    type_ids = pa.array(np.full(count, slot, dtype=np.int8)).buffers()[1]
    offsets = pa.array(np.arange(count, dtype=np.int32)).buffers()[1]
    buffer = pa.Array.from_buffers(type=union, length=count, buffers=[None, type_ids, offsets], children=children)
    return pa.StructArray.from_arrays([shape.cast(data_type.field("shape").type), names, buffer],
                                      fields=list(data_type)).cast(data_type)


def bar_values_column(values: np.ndarray) -> rr.ComponentColumn:
    """A ``BarChart:values`` column: one bar chart per row of ``values`` (L, N)."""
    return rr.ComponentColumn(rr.BarChart.descriptor_values(), _Batch(_tensors(values)))


def log_bars(recording: rr.RecordingStream, entity: str, x: np.ndarray, colour, width: float = 1.0) -> None:
    """A bar chart's static parts (abscissa x, bars ``width`` grid steps wide, colour); the values go per time."""
    widths = np.full(x.size, width * (x[1] - x[0]), dtype=np.float32)
    recording.log(entity, [rr.components.TensorDataBatch(x).described(rr.BarChart.descriptor_abscissa()),
                           rr.components.LengthBatch(widths).described(rr.BarChart.descriptor_widths()),
                           rr.components.ColorBatch([colour]).described(rr.BarChart.descriptor_color())], static=True)


def log_curves(recording: rr.RecordingStream, base: str, index, curves: dict[str, np.ndarray]) -> None:
    """Bar charts over x, one per log time: ``curves`` maps an entity under ``base`` to (L, N) values."""
    for entity, values in curves.items():
        recording.send_columns(f"{base}/{entity}", indexes=index, columns=[bar_values_column(values)])
