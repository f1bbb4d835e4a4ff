"""The closed loop's chunk kernel: the lane fields, the launch over groups, the lane count.

:mod:`tisim.loop.step` holds the step's functions on groups of plants; this module allocates
their fields (grown on demand, shared by every loop of a precision and layout), builds the
chunk kernel around them (parallel over groups, each thread running its group through every
step of the chunk) and compiles one per (scheme, quadrature, kernel mode, precision, lanes,
layout): :class:`ChunkKernel`.
"""

import numpy as np
import taichi as ti

from ..core import backend
from ..core.launch import Variants
from ..core.resources import require_memory
from ..core.spread import spread_factor
from .step import COMPONENTS, KERNEL_MODES, PERTURBED, GroupLayout, advance_group

_C = len(COMPONENTS)

__all__ = ["ChunkKernel", "group_lanes", "lane_field", "field_memory_per_plant"]

#: Smallest lane field, in nodes (the test suite's sizes all fit: one compile per precision).
_MIN_CAPACITY = 1 << 13


def group_lanes(precision: str, arch: str, batch: int) -> int:
    """Plants per group: one 64-byte vector on the CPU (8 f64, 16 f32), one lane for a plant alone;
    one plant per thread on CUDA, where the component-major layout coalesces the threads' reads."""
    if arch == "cuda" or batch == 1:
        return 1
    return 8 if precision == "f64" else 16


def field_memory_per_plant(nx: int, *, kernel_components: int = 0, itemsize: int = 8) -> int:
    """Bytes of lane fields one plant takes (before rounding up to whole groups and field sizes):
    the step's node vectors and, where the kernel is stored, its N^2 cells (twice when perturbed)."""
    return (_C * nx + kernel_components * nx * nx) * itemsize


_FIELDS: dict = {}  # (generation, kind, precision, lanes, gpu, components) -> (field, capacity, tree)
_KERNELS: dict = {}  # (generation, scheme, quadrature, mode, precision, lanes, gpu, capacities) -> Variants


def lane_field(kind: str, precision: str, lanes: int, size: int, components: int, gpu: bool = False):
    """The lane field ``kind`` ("nodes": the :data:`tisim.loop.step.COMPONENTS` of groups x N
    nodes; "kernels": stored kernels, groups x N^2 cells) of this precision and width, grown
    (never shrunk) to hold ``size`` rows of ``components`` vectors.

    Indexed ``[row, component]``.  Two nested dense levels, so that the address of a row is
    computed once and its components sit at constant offsets from it: on the CPU row-major (a
    node's components side by side), on CUDA (``gpu``) component-major (the threads' rows side
    by side: coalesced).  Why a field and not an ndarray: on ndarrays Taichi computes each
    address in i32 and reloads the base pointer after every store, so LLVM emits gathers for the
    lanes (0.32 vs 0.65 Gcell/s for the same sweep, measured).  Returns ``(field, capacity)``.
    Growing frees the old field and the kernels built on it.  Capacities are rounded up to a
    quarter of a power of two (from :data:`_MIN_CAPACITY`), so growing batches compile a handful
    of times and the field stays within 1.25 x of what the loop's memory estimate counts.
    """
    generation = backend.generation()
    for stale in [k for k in _FIELDS if k[0] != generation]:
        del _FIELDS[stale]  # a new ti.init dropped those fields already
    key = (generation, kind, precision, lanes, gpu, components)
    entry = _FIELDS.get(key)
    if entry is not None and entry[1] >= size:
        return entry[0], entry[1]
    step = 1 << max(0, int(size).bit_length() - 3)  # at most 1/4 over: the memory estimate's margin
    capacity = max(_MIN_CAPACITY, -(-int(size) // step) * step)
    itemsize = 8 if precision == "f64" else 4
    require_memory(capacity * components * lanes * itemsize,
                   f"the loop's {kind} field ({capacity} rows of {lanes} plants)", "run fewer plants at once")
    if entry is not None:
        entry[2].destroy()
        for stale in [k for k in _KERNELS if k[0] == generation and k[4:7] == (precision, lanes, gpu)]:
            del _KERNELS[stale]
    builder = ti.FieldsBuilder()
    field = ti.types.vector(lanes, ti.f64 if precision == "f64" else ti.f32).field()
    if gpu:
        builder.dense(ti.j, components).dense(ti.i, capacity).place(field)
    else:
        builder.dense(ti.i, capacity).dense(ti.j, components).place(field)
    _FIELDS[key] = (field, capacity, builder.finalize())
    return field, capacity


def _make_kernel(scheme: int, quadrature: int, mode: int, lay: GroupLayout) -> Variants:
    """The chunk kernel on ``lay`` (serial for a single group on the CPU, else parallel over groups)."""

    def make(serial: bool):
        @ti.kernel
        def run(u: ti.types.ndarray(ndim=2), lam: ti.types.ndarray(ndim=2), lambda_hat: ti.types.ndarray(ndim=2),
                kernels: ti.types.ndarray(ndim=3), phi: ti.types.ndarray(ndim=3), perturb: ti.types.ndarray(ndim=2),
                fparams: ti.types.ndarray(ndim=1), iparams: ti.types.ndarray(ndim=1),
                status: ti.types.ndarray(ndim=1), log_scalars: ti.types.ndarray(ndim=1),
                log_u: ti.types.ndarray(ndim=1), log_lambda_hat: ti.types.ndarray(ndim=1),
                inputs: ti.types.ndarray(ndim=1), obs: ti.types.ndarray(dtype=ti.f32, ndim=2),
                reward: ti.types.ndarray(ndim=1), done: ti.types.ndarray(dtype=ti.u8, ndim=1),
                sensors: ti.types.ndarray(dtype=ti.i32, ndim=1), env_params: ti.types.ndarray(ndim=1)):
            # Parallel over groups, each thread running its group through every step of the chunk
            # (spread on the CPU: tisim.core.spread); one group runs serialised.
            batch, n = u.shape[0], u.shape[1]
            dx = 1.0 / (n - 1)
            groups = (batch + lay.lanes - 1) // lay.lanes
            if ti.static(serial):
                ti.loop_config(serialize=True)
                for g in range(groups):
                    advance_group(lay, g, n, dx, fparams, iparams, u, lam, lambda_hat, kernels, phi, perturb, status,
                                  log_scalars, log_u, log_lambda_hat, inputs, (obs, reward, done, sensors, env_params),
                                  batch, groups, scheme, quadrature, mode)
            else:
                spread = spread_factor(groups)
                for task in range(groups * spread):
                    if task % spread == 0:
                        advance_group(lay, task // spread, n, dx, fparams, iparams, u, lam, lambda_hat, kernels, phi,
                                      perturb, status, log_scalars, log_u, log_lambda_hat, inputs,
                                      (obs, reward, done, sensors, env_params), batch, groups, scheme, quadrature, mode)

        return run

    return Variants(make, 2)


class ChunkKernel:
    """The chunk kernel for one (scheme, quadrature, kernel mode), called as
    ``kernel(batch, u, lam, lambda_hat, kernels, phi, perturb, fparams, iparams, status, log_scalars,
    log_u, log_lambda_hat, inputs[, obs, reward, done, sensors, env_params])`` (the last five for a
    kernel built with ``outputs=True``: the environment's, :func:`tisim.loop.step.env_outputs`) (``kernels``, ``phi`` (B, N, N) and ``perturb`` (B, 2) are
    read only by the modes that store or perturb a kernel; pass (1, 1, 1) / (1, 2) arrays
    otherwise).  The lane fields and the compiled kernel are looked up at each call, so a field
    grown for a larger loop in between is picked up.  ``layout``: "gpu" or "cpu" forces that
    layout on any arch (the tests run CUDA's on the CPU); ``lanes`` forces the plants per group;
    defaults: the arch's own (:func:`group_lanes`)."""

    def __init__(self, scheme: int, quadrature: int, mode: int, layout=None, lanes=None, outputs: bool = False) -> None:
        if layout not in (None, "cpu", "gpu"):
            raise ValueError(f"layout must be 'cpu', 'gpu' or None, got {layout!r}")
        if not 0 <= mode < len(KERNEL_MODES):
            raise ValueError(f"mode must be one of {list(range(len(KERNEL_MODES)))}, got {mode!r}")
        self.scheme, self.quadrature, self.mode, self.layout, self.lanes = scheme, quadrature, mode, layout, lanes
        self.outputs = bool(outputs)

    def __call__(self, batch, u, lam, lambda_hat, kernels, phi, perturb, fparams, iparams, status, log_scalars,
                 log_u, log_lambda_hat, inputs, *outputs) -> None:
        runtime = backend.ensure_initialized()
        gpu = runtime.arch == "cuda" if self.layout is None else self.layout == "gpu"
        width = self.lanes or group_lanes(runtime.precision, "cuda" if gpu else "cpu", batch)
        groups = -(-batch // width)
        n = u.shape[1]
        field, capacity = lane_field("nodes", runtime.precision, width, groups * n, _C, gpu)
        stored, kernel_capacity = None, 0
        if self.mode in _STORING:
            if kernels.shape != (batch, n, n):
                raise ValueError(f"a stored-kernel mode needs kernels of shape {(batch, n, n)}, got {kernels.shape}")
            components = 2 if self.mode == PERTURBED else 1
            stored, kernel_capacity = lane_field("kernels", runtime.precision, width, groups * n * n, components, gpu)
        key = (backend.generation(), self.scheme, self.quadrature, self.mode, runtime.precision, width, gpu, capacity,
               kernel_capacity, self.outputs)
        kernel = _KERNELS.get(key)
        if kernel is None:
            lay = GroupLayout(field, stored, width, runtime.precision, gpu, self.outputs)
            kernel = _KERNELS[key] = _make_kernel(self.scheme, self.quadrature, self.mode, lay)
        if self.outputs != bool(outputs):
            raise ValueError("a kernel built with outputs=True takes (obs, reward, done, sensors, env_params), and only it")
        kernel(groups, u, lam, lambda_hat, kernels, phi, perturb, fparams, iparams, status, log_scalars, log_u,
               log_lambda_hat, inputs, *(outputs or _NO_OUTPUTS))


_NO_OUTPUTS = (np.zeros((1, 1), np.float32), np.zeros(1), np.zeros(1, np.uint8), np.zeros(1, np.int32), np.zeros(3))
_STORING = tuple(KERNEL_MODES.index(name) for name in ("periodic", "read", "perturbed"))
