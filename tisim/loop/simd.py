"""The SIMD path of the closed loop: the lane field, the chunk kernel and when it is taken.

:mod:`tisim.loop.kernels_simd` holds the step's functions on groups of plants; this module
allocates their lane field, builds the chunk kernel around them (parallel over groups) and
gives it the call signature of :func:`tisim.loop.kernels.loop_kernel`'s kernels, so that
:class:`tisim.loop.closed_loop.ClosedLoop` can take either path (:func:`use_simd`).
"""

import os

import taichi as ti

from ..core import backend
from ..core.launch import Variants
from ..core.resources import require_memory
from ..core.spread import spread_factor
from .kernels import FLOAT_PARAMS, INT_PARAMS
from .kernels_simd import (
    COMPONENTS,
    Lanes,
    clear_adjoint,
    control_law,
    evaluate_group,
    load_group,
    log_state,
    store_plant,
    update_law,
)

_C = len(COMPONENTS)

__all__ = ["SIMD_MIN_BATCH", "group_lanes", "lane_field", "simd_loop_kernel", "simd_memory_per_plant", "use_simd"]

#: From this many plants on, the CPU takes the SIMD path (below it one plant per thread is as fast).
SIMD_MIN_BATCH = 2

#: Smallest lane field, in nodes (the test suite's sizes all fit: one compile per precision).
_MIN_CAPACITY = 1 << 13

_FP = {name: FLOAT_PARAMS.index(name) for name in FLOAT_PARAMS}
_IP = {name: INT_PARAMS.index(name) for name in INT_PARAMS}


def use_simd(stored: bool, batch: int) -> bool:
    """Whether a loop takes the SIMD path: one that stores no kernel (the fd backend sweeping every
    step, unperturbed), from SIMD_MIN_BATCH plants on (always on CUDA).  ``TISIM_LOOP=simd`` forces
    it for every such loop, ``TISIM_LOOP=plant`` turns it off (the tests and benchmarks compare the
    two paths this way)."""
    if stored:
        return False
    choice = os.environ.get("TISIM_LOOP", "auto")
    if choice not in ("auto", "simd", "plant"):
        raise ValueError(f"TISIM_LOOP must be auto, simd or plant, got {choice!r}")
    if choice != "auto":
        return choice == "simd"
    return batch >= SIMD_MIN_BATCH or backend.ensure_initialized().arch == "cuda"


def group_lanes(precision: str, arch: str) -> int:
    """Plants per group: one 64-byte vector on the CPU (8 f64, 16 f32); one plant per thread on CUDA,
    where the component-major layout coalesces the threads' reads instead."""
    if arch == "cuda":
        return 1
    return 8 if precision == "f64" else 16


def simd_memory_per_plant(nx: int, itemsize: int = 8) -> int:
    """Bytes of lane field one plant takes (before rounding up to whole groups and field sizes)."""
    return _C * nx * itemsize


_FIELDS: dict = {}  # (generation, precision, lanes, gpu) -> (field, capacity, tree)
_KERNELS: dict = {}  # (generation, scheme, quadrature, precision, lanes, gpu, capacity) -> Variants


def lane_field(precision: str, lanes: int, nodes: int, gpu: bool = False):
    """The lane field of this precision and width, grown (never shrunk) to hold ``nodes`` nodes
    (groups x N) of the :data:`tisim.loop.kernels_simd.COMPONENTS` vectors.

    Indexed ``[node, component]``.  Two nested dense levels, so that the address of a node is
    computed once and its components sit at constant offsets from it (one flat index per value
    cost the row pass about 1.2x in integer work): on the CPU node-major (a node's components
    side by side in 512 bytes), on CUDA (``gpu``) component-major (the threads' nodes side by
    side: coalesced).  Returns ``(field, capacity)``.  Growing frees the old field and the
    kernels built on it.  Capacities are rounded up to a quarter of a power of two (from
    :data:`_MIN_CAPACITY`), so growing batches compile a handful of times and the field stays
    within :func:`tisim.loop.kernels.loop_memory_per_plant`'s estimate for the fd path (8 N values
    a plant here, 1.25 x at most, against its 12 N of scratch).
    """
    generation = backend.generation()
    for stale in [k for k in _FIELDS if k[0] != generation]:
        del _FIELDS[stale]  # a new ti.init dropped those fields already
    key = (generation, precision, lanes, gpu)
    entry = _FIELDS.get(key)
    if entry is not None and entry[1] >= nodes:
        return entry[0], entry[1]
    step = 1 << max(0, int(nodes).bit_length() - 3)  # at most 1/4 over: the memory estimate's margin
    capacity = max(_MIN_CAPACITY, -(-int(nodes) // step) * step)
    itemsize = 8 if precision == "f64" else 4
    require_memory(capacity * _C * lanes * itemsize, f"the loop's lane field ({capacity} nodes of {lanes} plants)",
                   "run fewer plants at once")
    if entry is not None:
        entry[2].destroy()
        for stale in [k for k in _KERNELS if k[0] == generation and k[3:6] == (precision, lanes, gpu)]:
            del _KERNELS[stale]
    builder = ti.FieldsBuilder()
    field = ti.types.vector(lanes, ti.f64 if precision == "f64" else ti.f32).field()
    if gpu:
        builder.dense(ti.j, _C).dense(ti.i, capacity).place(field)
    else:
        builder.dense(ti.i, capacity).dense(ti.j, _C).place(field)
    _FIELDS[key] = (field, capacity, builder.finalize())
    return field, capacity


@ti.func
def advance_group(lay: ti.template(), g, n, dx, fparams: ti.template(), iparams: ti.template(), u: ti.template(),
                  lam: ti.template(), lambda_hat: ti.template(), status: ti.template(), log_scalars: ti.template(),
                  log_u: ti.template(), log_lambda_hat: ti.template(), inputs: ti.template(), batch, groups,
                  scheme: ti.template(), quadrature: ti.template()):
    """Group g through the steps [n0, n1) of the chunk (and the final evaluation): the plant-per-thread
    kernel's ``advance_plant``, with each plant's stop test and state copied out lane by lane."""
    dt, gain, bar, bound = fparams[_FP["dt"]], fparams[_FP["gain"]], fparams[_FP["lambda_bar"]], \
        fparams[_FP["divergence_bound"]]
    n0, n1, log_every, final = iparams[_IP["n0"]], iparams[_IP["n1"]], iparams[_IP["log_every"]], iparams[_IP["final"]]
    adapt, control, field_plants = iparams[_IP["adapt"]], iparams[_IP["control"]], iparams[_IP["field_plants"]]
    logging, with_inputs = iparams[_IP["no_logs"]] == 0, iparams[_IP["inputs"]] != 0
    ratio = dt / (dx * dx)
    p = ti.Vector([g if ti.static(lay.gpu) else g * n, groups])
    alive = load_group(lay, p, g, n, dx, u, lam, lambda_hat, status, batch)
    residual = lay.vec(0.0)  # the running plants' boundary inputs (stopped and absent ones: 0)
    if with_inputs:
        for k in range(lay.lanes):
            b = g * lay.lanes + k
            if b < batch:
                if status[2 * b] == 0:
                    residual[k] = inputs[b]
    last_step = n1 + (1 if final != 0 else 0)
    for step in range(n0, last_step):
        if alive > 0:
            due = logging and step % log_every == 0
            advancing = step < n1
            last, w_last, w2 = evaluate_group(lay, p, n, dx, scheme, quadrature)
            if due:
                log_state(lay, p, g, step // log_every, n, dx, gain, status, log_scalars, log_u, log_lambda_hat,
                          field_plants, batch)
            if advancing:
                size = lay.vec(0.0)
                if adapt != 0:
                    size = update_law(lay, p, n, dx, dt, gain, bar, last, w_last, w2, quadrature)
                else:
                    clear_adjoint(lay, p, n)
                peak, u_size = control_law(lay, p, n, dx, ratio, dt, last, control, with_inputs, residual, quadrature)
                size += u_size
                for k in range(lay.lanes):
                    b = g * lay.lanes + k
                    if b < batch:
                        if status[2 * b] == 0:
                            if not (size[k] == size[k] and size[k] < 1e300) or peak[k] > bound:  # NaN fails ==
                                status[2 * b] = 1
                                status[2 * b + 1] = step + 1
                                store_plant(lay, p, k, b, n, u, lambda_hat, True)
                                residual[k] = 0.0
                                alive -= 1
    for k in range(lay.lanes):
        b = g * lay.lanes + k
        if b < batch:
            if status[2 * b] == 0:
                store_plant(lay, p, k, b, n, u, lambda_hat, False)


def _make_kernel(scheme: int, quadrature: int, lay: Lanes) -> Variants:
    """The chunk kernel on ``lay`` (serial for a single group on the CPU, else parallel over groups)."""

    def make(serial: bool):
        @ti.kernel
        def run(u: ti.types.ndarray(ndim=2), lam: ti.types.ndarray(ndim=2), lambda_hat: ti.types.ndarray(ndim=2),
                fparams: ti.types.ndarray(ndim=1), iparams: ti.types.ndarray(ndim=1),
                status: ti.types.ndarray(ndim=1), log_scalars: ti.types.ndarray(ndim=1),
                log_u: ti.types.ndarray(ndim=1), log_lambda_hat: ti.types.ndarray(ndim=1),
                inputs: ti.types.ndarray(ndim=1)):
            # Parallel over groups, each thread running its group through every step of the chunk
            # (spread on the CPU: tisim.core.spread); one group runs serialised.
            batch, n = u.shape[0], u.shape[1]
            dx = 1.0 / (n - 1)
            groups = (batch + lay.lanes - 1) // lay.lanes
            if ti.static(serial):
                ti.loop_config(serialize=True)
                for g in range(groups):
                    advance_group(lay, g, n, dx, fparams, iparams, u, lam, lambda_hat, status, log_scalars, log_u,
                                  log_lambda_hat, inputs, batch, groups, scheme, quadrature)
            else:
                spread = spread_factor(groups)
                for task in range(groups * spread):
                    if task % spread == 0:
                        advance_group(lay, task // spread, n, dx, fparams, iparams, u, lam, lambda_hat, status,
                                      log_scalars, log_u, log_lambda_hat, inputs, batch, groups, scheme, quadrature)

        return run

    return Variants(make, 2)


class SimdLoopKernel:
    """The SIMD chunk kernel for one (scheme, quadrature), called like the plant-per-thread one:
    ``kernel(batch, u, lam, lambda_hat, work, lanes, fparams, iparams, status, log_scalars, log_u,
    log_lambda_hat, inputs)`` (``work`` and ``lanes``, that path's scratch, are not used).  The
    ``no_logs`` and ``inputs`` flags of the int parameters act as on that path.  The lane field
    and the compiled kernel are looked up at each call, so a field grown for a larger loop in
    between is picked up.  ``layout``: "gpu" or "cpu" forces that layout on any arch (the tests
    run CUDA's on the CPU); default the arch's own."""

    def __init__(self, scheme: int, quadrature: int, layout: str | None = None) -> None:
        if layout not in (None, "cpu", "gpu"):
            raise ValueError(f"layout must be 'cpu', 'gpu' or None, got {layout!r}")
        self.scheme, self.quadrature, self.layout = scheme, quadrature, layout

    def __call__(self, batch, u, lam, lambda_hat, work, lanes, fparams, iparams, status, log_scalars, log_u,
                 log_lambda_hat, inputs) -> None:
        runtime = backend.ensure_initialized()
        gpu = runtime.arch == "cuda" if self.layout is None else self.layout == "gpu"
        width = group_lanes(runtime.precision, "cuda" if gpu else "cpu")
        groups = -(-batch // width)
        field, capacity = lane_field(runtime.precision, width, groups * u.shape[1], gpu)
        key = (backend.generation(), self.scheme, self.quadrature, runtime.precision, width, gpu, capacity)
        kernel = _KERNELS.get(key)
        if kernel is None:
            lay = Lanes(field, width, runtime.precision, gpu)
            kernel = _KERNELS[key] = _make_kernel(self.scheme, self.quadrature, lay)
        kernel(groups, u, lam, lambda_hat, fparams, iparams, status, log_scalars, log_u, log_lambda_hat, inputs)


def simd_loop_kernel(scheme: int, quadrature: int) -> SimdLoopKernel:
    """The SIMD path's chunk kernel for this scheme and quadrature (see :class:`SimdLoopKernel`)."""
    return SimdLoopKernel(scheme, quadrature)
