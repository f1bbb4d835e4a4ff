"""What a kernel source does inside the step: its in-step behaviour, one template object per kind.

The step (:mod:`tisim.loop.step`) asks the source's behaviour for the kernel pass of each step
(``kernel_pass(parts, at, n, dx, step, params, arrays, transforms)``) and reads its compile-time answers: does the step run a kernel pass at all
(``kernel``), how many stored (cells) arrays per plant it reads (``stores``: 0, 1 the kernel, 2 the
kernel and a perturbed loop's phi) and whether the step writes the stored kernel back
(``rewrites``).  The pass itself is the plant class's (``plant.kernel_pass(layout, at, n, dx, how)``),
in one of the variants :data:`HOWS`:

    SWEEP        solve the kernel on the fly, with the transforms (nothing stored)
    SWEEP_STORE  solve it into the stored kernel, with the transforms
    SWEEP_ONLY   solve it into the stored kernel, no transforms
    LOAD         read the stored kernel, with the transforms
    GAINS_ONLY   read only what the control law needs (no transforms)

A class's LOAD is its SWEEP with the recursion replaced by a load, so a stored kernel equal to the
solver's gives the solver's bits.

The behaviours (:data:`BEHAVIOURS`, by the name a :class:`tisim.loop.sources.KernelSource` gives as
its ``mode``): ``swept`` (fd every step), ``periodic`` (fd every ``update_every`` steps, read in
between), ``read`` (a fixed or supplied kernel), ``perturbed`` (fd, perturbed after each solve, then
read) and ``absent`` (no kernel: the plant step and the boundary input only).
"""

import taichi as ti

from .layout import cell

__all__ = ["HOWS", "SWEEP", "SWEEP_STORE", "SWEEP_ONLY", "LOAD", "GAINS_ONLY", "BEHAVIOURS", "behaviour",
           "perturb_group"]

HOWS = ("sweep", "sweep_store", "sweep_only", "load", "gains_only")
SWEEP, SWEEP_STORE, SWEEP_ONLY, LOAD, GAINS_ONLY = range(len(HOWS))


@ti.func
def perturb_group(parts: ti.template(), at, n, arrays: ti.template()):
    """k_hat = k + eps ||k||_inf phi on the group's stored kernels, lane by lane: each running plant's eps
    and relative flag (``arrays.stored.perturb[b]``; 0 in absent and stopped lanes); relative
    != 0: phi = k / ||k||_inf, i.e. k_hat = k + eps k; otherwise phi is component 1 of the stored
    kernel.  eps = 0 leaves every bit (k + 0 = k)."""
    layout, plant = ti.static((parts.layout, parts.plant))
    K = ti.static(layout.kernels)
    eps, relative = layout.vec(0.0), layout.vec(0.0)
    for k in ti.static(range(layout.lanes)):
        b = at[2] * layout.lanes + k
        if b < arrays.state.u.shape[0]:
            if arrays.state.stopped[b] == 0:
                eps[k] = arrays.stored.perturb[b, 0]
                relative[k] = arrays.stored.perturb[b, 1]
    cells = plant.cells(n)
    sup = layout.vec(0.0)
    for i in range(plant.stored_rows(n)):
        for j in range(plant.row_cells(i, n)):
            sup = ti.max(sup, ti.abs(K[cell(layout, at, cells, plant.cell_index(i, j, n)), 0]))
    scale = eps * sup
    for i in range(plant.stored_rows(n)):
        for j in range(plant.row_cells(i, n)):
            row = cell(layout, at, cells, plant.cell_index(i, j, n))
            k = K[row, 0]
            K[row, 0] = ti.select(relative != 0, k + eps * k, k + scale * K[row, 1])


class _Behaviour:
    kernel = True  #: the step runs a kernel pass
    stores = 0  #: stored arrays per plant the step reads
    rewrites = False  #: the step writes the stored kernel back to the host's array


@ti.data_oriented
class Swept(_Behaviour):
    """fd every step: solved on the fly, fused with the transforms, nothing stored."""

    @ti.func
    def kernel_pass(self, parts: ti.template(), at, n, dx, step, params, arrays: ti.template(), transforms):
        return parts.plant.kernel_pass(parts.layout, at, n, dx, SWEEP)


@ti.data_oriented
class Periodic(_Behaviour):
    """fd every ``every`` steps into the stored kernel, read in between."""

    stores, rewrites = 1, True

    @ti.func
    def kernel_pass(self, parts: ti.template(), at, n, dx, step, params, arrays: ti.template(), transforms):
        layout, plant = ti.static((parts.layout, parts.plant))
        gains, w_end, w_norm = 0, layout.vec(0.0), layout.vec(0.0)
        if step % params.update_every == 0:
            gains, w_end, w_norm = plant.kernel_pass(layout, at, n, dx, SWEEP_STORE)
        else:
            gains, w_end, w_norm = plant.kernel_pass(layout, at, n, dx, LOAD)
        return gains, w_end, w_norm


@ti.data_oriented
class Read(_Behaviour):
    """A stored kernel (fixed or supplied), read; only the control law's gains where no transform is needed."""

    stores = 1

    @ti.func
    def kernel_pass(self, parts: ti.template(), at, n, dx, step, params, arrays: ti.template(), transforms):
        layout, plant = ti.static((parts.layout, parts.plant))
        gains, w_end, w_norm = 0, layout.vec(0.0), layout.vec(0.0)
        if transforms:
            gains, w_end, w_norm = plant.kernel_pass(layout, at, n, dx, LOAD)
        else:
            gains, w_end, w_norm = plant.kernel_pass(layout, at, n, dx, GAINS_ONLY)
        return gains, w_end, w_norm


@ti.data_oriented
class Perturbed(_Behaviour):
    """fd every ``every`` steps into the stored kernel, perturbed there (:func:`perturb_group`), then read."""

    stores, rewrites = 2, True

    @ti.func
    def kernel_pass(self, parts: ti.template(), at, n, dx, step, params, arrays: ti.template(), transforms):
        layout, plant = ti.static((parts.layout, parts.plant))
        if step % params.update_every == 0:
            plant.kernel_pass(layout, at, n, dx, SWEEP_ONLY)
            perturb_group(parts, at, n, arrays)
        return plant.kernel_pass(layout, at, n, dx, LOAD)


@ti.data_oriented
class Absent(_Behaviour):
    """No kernel: U = 0 plus the boundary input."""

    kernel = False  #: the step skips the kernel pass and the update law


#: The behaviours by mode name (a source's ``mode``); one instance each (compile-time constants).
BEHAVIOURS = {"swept": Swept(), "periodic": Periodic(), "read": Read(), "perturbed": Perturbed(), "absent": Absent()}


def behaviour(mode: str):
    """The in-step behaviour of the source mode ``mode``."""
    return BEHAVIOURS[mode]
