"""The closed loop's chunk kernel: the lane fields, the launch over groups, the lane count.

:mod:`tisim.loop.step` holds the step's functions on groups of plants; this module allocates
their fields (grown on demand, shared by every loop of a precision and layout), builds the
chunk kernel around them (parallel over groups, each thread running its group through every
step of the chunk) and compiles one per (plant class and its scheme and quadrature, kernel source mode, precision,
lanes, layout): :class:`ChunkKernel`.
"""

import weakref

import taichi as ti

from ..core import backend
from ..core.launch import Variants
from ..core.resources import require_memory
from ..core.spread import spread_factor
from .passes import BEHAVIOURS
from .step import (
    INT_FIELDS,
    ChunkArrays,
    EnvArrays,
    GroupLayout,
    LogArrays,
    Parts,
    StateArrays,
    StoredArrays,
    advance_group,
    read_params,
    step_params,
)

__all__ = ["ChunkKernel", "group_lanes", "group_count", "lane_field", "field_memory_per_plant", "evict_all"]

_GROUPS, _RESIDENT, _KEEP = (INT_FIELDS.index(name) for name in ("groups", "resident", "keep"))
_INTS = len(StateArrays._fields) + 1  # where a launch's arrays hold the step parameters' ints (after the floats)

#: Smallest lane field, in nodes (the test suite's sizes all fit: one compile per precision).
_MIN_CAPACITY = 1 << 13


def group_lanes(precision: str, arch: str, batch: int) -> int:
    """Plants per group: one 64-byte vector on the CPU (8 f64, 16 f32), one lane for a plant alone;
    one plant per thread on CUDA, where the component-major layout coalesces the threads' reads."""
    if arch == "cuda" or batch == 1:
        return 1
    return 8 if precision == "f64" else 16


def group_count(batch: int, lanes: int) -> int:
    """The lane groups that hold ``batch`` plants at ``lanes`` plants a group (the last one partly
    empty): computed here once per launch and passed to the chunk kernel (step parameter ``groups``)."""
    return -(-batch // lanes)


def field_memory_per_plant(nx: int, components: int, *, itemsize: int = 8) -> int:
    """Bytes of the node lane field one plant takes (before rounding up to whole groups and field
    sizes): the step's ``components`` node vectors.  The kernel lane field's share is counted with
    the stored kernels (:func:`tisim.loop.sources.stored_memory_per_plant`, the one formula)."""
    return components * nx * itemsize


_FIELDS: dict = {}  # (generation, kind, precision, lanes, gpu, components) -> (field, capacity, tree)
#: field key (as _FIELDS') -> a weak reference to the resident run whose running plants' state the field's lanes
#: hold, newer than its arrays: a launch of any other run on the field, growing it, or a new ti.init
#: stores that state back first (:func:`_evict`).
_TENANTS: dict = {}
_KERNELS: dict = {}  # (generation, id(plant step), mode, precision, lanes, gpu, node capacity, kernel capacity,
#                     outputs) -> (Variants, plant step): [3:6] is (precision, lanes, gpu), which lane_field reads


def lane_field(kind: str, precision: str, lanes: int, size: int, components: int, gpu: bool = False):
    """The lane field ``kind`` ("nodes": a plant class's lane components of groups x N
    nodes; "kernels": stored kernels, groups x cells) of this precision and width, grown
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
        _evict(key)  # a resident run's state back to its arrays before its lanes go
        entry[2].destroy()
        for stale in [k for k in _KERNELS if k[0] == generation and k[3:6] == (precision, lanes, gpu)]:
            del _KERNELS[stale]
    builder = ti.FieldsBuilder()
    field = ti.types.vector(lanes, ti.f64 if precision == "f64" else ti.f32).field()
    if gpu:
        builder.dense(ti.j, components).dense(ti.i, capacity).place(field)
    else:
        builder.dense(ti.i, capacity).dense(ti.j, components).place(field)
    _FIELDS[key] = (field, capacity, builder.finalize())
    return field, capacity


def _tenant(key):
    """The resident run whose state the lanes of field ``key`` hold (None: none, or it is gone)."""
    reference = _TENANTS.get(key)
    return reference() if reference is not None else None


def _evict(key) -> None:
    """The lanes of field ``key`` give up the resident run they hold: its running plants' state is stored
    back to its arrays (one launch of its own of no steps, :meth:`tisim.loop.state.LoopState.store`),
    and it holds no field any more (its next launch loads everything)."""
    owner = _tenant(key)
    if owner is not None:
        owner.store()
    for other in [k for k, reference in _TENANTS.items() if k == key or reference() is owner]:
        del _TENANTS[other]


def evict_all() -> None:
    """Every resident run's state back to its arrays (before ``ti.init`` drops the fields)."""
    for key in list(_TENANTS):
        _evict(key)


backend.before_init(evict_all)


def _make_kernel(parts: Parts, stores: int, outputs: bool) -> Variants:
    """The chunk kernel of ``parts`` (serial for a single group on the CPU, else parallel over groups),
    taking the arrays its source and the environment need and no others."""

    kind = step_params()

    def make(serial: bool):
        @ti.func
        def chunk(floats: ti.template(), ints: ti.template(), arrays: ti.template()):
            # Parallel over groups, each thread running its group through every step of the chunk
            # (spread on the CPU: tisim.core.spread); one group runs serialised.
            params = read_params(kind, floats, ints)
            batch = arrays.state.u.shape[0]
            groups = params.groups  # the host's group_count(batch, lanes)
            if ti.static(serial):
                ti.loop_config(serialize=True)
                for g in range(groups):
                    advance_group(parts, g, groups, params, arrays, batch)
            else:
                spread = spread_factor(groups)
                for task in range(groups * spread):
                    if task % spread == 0:
                        advance_group(parts, task // spread, groups, params, arrays, batch)

        A1, A2 = ti.types.ndarray(ndim=1), ti.types.ndarray(ndim=2)
        F32, U8, I32 = ti.types.ndarray(dtype=ti.f32, ndim=1), ti.types.ndarray(dtype=ti.u8, ndim=1), \
            ti.types.ndarray(dtype=ti.i32, ndim=1)
        if stores == 0 and not outputs:
            @ti.kernel
            def run(u: A2, coefficient: A2, estimate: A2, stopped: I32, stopped_at: I32, inputs: A1, reload: I32,
                    floats: A1, ints: I32, scalars: A1, log_u: A1, log_estimate: A1):
                chunk(floats, ints, ti.static(ChunkArrays(
                    StateArrays(u, coefficient, estimate, stopped, stopped_at, inputs, reload),
                    LogArrays(scalars, log_u, log_estimate))))
        elif stores == 0:
            @ti.kernel
            def run(u: A2, coefficient: A2, estimate: A2, stopped: I32, stopped_at: I32, inputs: A1, reload: I32,
                    floats: A1, ints: I32, scalars: A1, log_u: A1, log_estimate: A1, obs: F32, reward: A1, done: U8,
                    sensors: I32, env_params: A1, effort: A1):
                chunk(floats, ints, ti.static(ChunkArrays(
                    StateArrays(u, coefficient, estimate, stopped, stopped_at, inputs, reload),
                    LogArrays(scalars, log_u, log_estimate), None,
                    EnvArrays(obs, reward, done, sensors, env_params, effort))))
        elif stores == 1 and not outputs:
            @ti.kernel
            def run(u: A2, coefficient: A2, estimate: A2, stopped: I32, stopped_at: I32, inputs: A1, reload: I32,
                    floats: A1, ints: I32, scalars: A1, log_u: A1, log_estimate: A1, kernels: A2):
                chunk(floats, ints, ti.static(ChunkArrays(
                    StateArrays(u, coefficient, estimate, stopped, stopped_at, inputs, reload),
                    LogArrays(scalars, log_u, log_estimate), StoredArrays(kernels))))
        elif stores == 1:
            @ti.kernel
            def run(u: A2, coefficient: A2, estimate: A2, stopped: I32, stopped_at: I32, inputs: A1, reload: I32,
                    floats: A1, ints: I32, scalars: A1, log_u: A1, log_estimate: A1, kernels: A2, obs: F32, reward: A1,
                    done: U8, sensors: I32, env_params: A1, effort: A1):
                chunk(floats, ints, ti.static(ChunkArrays(
                    StateArrays(u, coefficient, estimate, stopped, stopped_at, inputs, reload),
                    LogArrays(scalars, log_u, log_estimate), StoredArrays(kernels),
                    EnvArrays(obs, reward, done, sensors, env_params, effort))))
        else:
            @ti.kernel
            def run(u: A2, coefficient: A2, estimate: A2, stopped: I32, stopped_at: I32, inputs: A1, reload: I32,
                    floats: A1, ints: I32, scalars: A1, log_u: A1, log_estimate: A1, kernels: A2, phi: A2, perturb: A2):
                chunk(floats, ints, ti.static(ChunkArrays(
                    StateArrays(u, coefficient, estimate, stopped, stopped_at, inputs, reload),
                    LogArrays(scalars, log_u, log_estimate), StoredArrays(kernels, phi, perturb))))
        return run

    return Variants(make, 2, keep_arguments=True)  # the loop passes its own state arrays to every chunk


class ChunkKernel:
    """The chunk kernel for one plant class's step parts (``plant``, :meth:`tisim.loop.plants.PlantClass.step`)
    and one kernel source mode (:data:`tisim.loop.passes.BEHAVIOURS`), called as
    ``kernel(batch, *arrays)`` with the arrays in the order of the :class:`~tisim.loop.step.StateArrays`
    (u, coefficient, estimate, stopped, stopped_at, inputs), the parameters (floats, ints), the
    :class:`~tisim.loop.step.LogArrays`, then the source's :class:`~tisim.loop.step.StoredArrays`
    (none; the kernels (B, cells); or the kernels, phi and (eps, relative) (B, 2)) and, for a kernel
    built with ``outputs=True``, the environment's :class:`~tisim.loop.step.EnvArrays`.  The lane
    fields and the compiled kernel are looked up at each call, so a field grown for a larger loop in
    between is picked up.  ``layout``: "gpu" or "cpu" forces that layout on any arch (the tests run
    CUDA's on the CPU); ``lanes`` forces the plants per group; defaults: the arch's own
    (:func:`group_lanes`).

    ``owner`` (a resident run, :class:`tisim.loop.state.LoopState` of the environment's open loop): its
    state stays in the lane field between its launches (``resident``, ``keep``), loaded from its arrays
    only where the field held another run's since, where it does not ``trusts_lanes`` (its arrays were
    handed out), or for the plants it flagged in ``reload``; its ``keeping`` says whether this launch
    leaves it there (False: stored back, the arrays current)."""

    def __init__(self, plant, components: int, mode: str, layout=None, lanes=None, outputs: bool = False) -> None:
        if layout not in (None, "cpu", "gpu"):
            raise ValueError(f"layout must be 'cpu', 'gpu' or None, got {layout!r}")
        if mode not in BEHAVIOURS:
            raise ValueError(f"mode must be one of {list(BEHAVIOURS)}, got {mode!r}")
        self.plant, self.components, self.mode, self.layout, self.lanes = plant, components, mode, layout, lanes
        self.source = BEHAVIOURS[mode]
        self.outputs = bool(outputs)

    def __call__(self, batch, cells, *arrays, owner=None) -> None:
        runtime = backend.ensure_initialized()
        gpu = runtime.arch == "cuda" if self.layout is None else self.layout == "gpu"
        width = self.lanes or group_lanes(runtime.precision, "cuda" if gpu else "cpu", batch)
        groups = group_count(batch, width)
        ints = arrays[_INTS]  # the step parameters' ints (the order above): the kernel reads these there
        ints[_GROUPS] = groups
        n = arrays[0].shape[1]
        field, capacity = lane_field("nodes", runtime.precision, width, groups * n, self.components, gpu)
        stored, kernel_capacity = None, 0
        stores = self.source.stores
        if stores:
            stored, kernel_capacity = lane_field("kernels", runtime.precision, width, groups * cells, stores, gpu)
        fields = [(backend.generation(), "nodes", runtime.precision, width, gpu, self.components)]
        if stores:
            fields.append((backend.generation(), "kernels", runtime.precision, width, gpu, stores))
        tenants = [_tenant(field_key) for field_key in fields]
        for field_key, tenant in zip(fields, tenants, strict=True):
            if tenant is not None and tenant is not owner:
                _evict(field_key)  # the lanes change hands: the resident run's state back to its arrays first
        # (an owner holds every field it uses or none: _evict drops it from all of them at once)
        ints[_RESIDENT] = int(owner is not None and owner.trusts_lanes and tenants[0] is owner)
        ints[_KEEP] = int(owner is not None and owner.keeping)
        key = (backend.generation(), id(self.plant), self.mode, runtime.precision, width, gpu, capacity,
               kernel_capacity, self.outputs)
        kernel = _KERNELS.get(key)
        if kernel is None:
            layout = GroupLayout(field, stored, width, runtime.precision, gpu, self.outputs)
            kernel = _KERNELS[key] = (_make_kernel(Parts(layout, self.plant, self.source), stores, self.outputs),
                                      self.plant)
        kernel[0](groups, *arrays)
        for field_key in fields:
            if owner is not None:
                _TENANTS[field_key] = weakref.ref(owner)
            else:
                _TENANTS.pop(field_key, None)  # (a dead run's reference; a live one was evicted above)
