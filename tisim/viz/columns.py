"""Columns of 1D tensors for ``send_columns`` (the SDK's converter takes one tensor per call).

``rr.BarChart`` values are ``TensorData``, and the SDK's converter refuses batches, so per-time
bar charts would need one ``rr.log`` per log time (about 1 ms each).  Here the whole (L, N)
array becomes one Arrow column of L tensors of shape (N,), sent in one call.
"""

from __future__ import annotations

import numpy as np
import pyarrow as pa
import rerun as rr

__all__ = ["bar_values_column"]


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
