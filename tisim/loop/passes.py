"""What a kernel source does inside the step: its in-step behaviour, one template object per kind.

The step (:mod:`tisim.loop.step`) asks the source's behaviour for the kernel pass of each step
(``kernel_pass(parts, at, n, dx, step, params, arrays, transforms)``) and reads its compile-time answers: does the step run a kernel pass at all
(``kernel``), how many stored (cells) arrays per plant it reads (``stores``: 0, 1 the kernel, 2 the
kernel and a perturbed loop's phi) and whether the step writes the stored kernel back
(``rewrites``).  The pass itself is the plant class's (``plant.kernel_pass(layout, at, n, dx, how, change)``),
in one of the variants :data:`HOWS`:

    SWEEP           solve the kernel on the fly, with the transforms (nothing stored)
    SWEEP_STORE     solve it into the stored kernel, with the transforms
    SWEEP_ONLY      solve it into the stored kernel, no transforms; returns its sup-norm |k| (per lane)
                    in the place of the sum of w_hat^2
    LOAD            read the stored kernel, with the transforms
    GAINS_ONLY      read only what the control law needs (no transforms)
    LOAD_PERTURBED  read the stored kernel and phi, perturb each entry as it is read
                    (:func:`perturbed`, ``change`` = (eps, relative, eps ||k||_inf) per lane), write it back,
                    with the transforms: a perturbed loop's two passes (the sweep, then this) instead of four

A class's LOAD is its SWEEP with the recursion replaced by a load, so a stored kernel equal to the
solver's gives the solver's bits.

The behaviours (:data:`BEHAVIOURS`, by the name a :class:`tisim.loop.sources.KernelSource` gives as
its ``mode``): ``swept`` (fd every step), ``periodic`` (fd every ``update_every`` steps, read in
between), ``read`` (a fixed or supplied kernel), ``perturbed`` (fd, perturbed after each solve, then
read) and ``absent`` (no kernel: the plant step and the boundary input only).
"""

import taichi as ti

__all__ = ["HOWS", "SWEEP", "SWEEP_STORE", "SWEEP_ONLY", "LOAD", "GAINS_ONLY", "LOAD_PERTURBED", "BEHAVIOURS",
           "behaviour", "perturbed", "perturbation_of", "unchanged"]

HOWS = ("sweep", "sweep_store", "sweep_only", "load", "gains_only", "load_perturbed")
SWEEP, SWEEP_STORE, SWEEP_ONLY, LOAD, GAINS_ONLY, LOAD_PERTURBED = range(len(HOWS))


@ti.func
def perturbed(k, phi, change):
    """One stored entry k and its phi perturbed: k_hat = k + eps ||k||_inf phi, or with ``relative`` != 0
    k + eps k (phi = k / ||k||_inf); ``change`` = (eps, relative, eps ||k||_inf), per lane.  eps = 0 leaves
    every bit (k + 0 = k)."""
    eps, relative, scale = change
    return ti.select(relative != 0, k + eps * k, k + scale * phi)


@ti.func
def perturbation_of(parts: ti.template(), at, arrays: ti.template()):
    """Each running plant's eps and relative flag (``arrays.stored.perturb[b]``; 0 in absent and stopped lanes)."""
    eps, relative = parts.layout.vec(0.0), parts.layout.vec(0.0)
    for k in ti.static(range(parts.layout.lanes)):
        b = at[2] * parts.layout.lanes + k
        if b < arrays.state.u.shape[0]:
            if arrays.state.stopped[b] == 0:
                eps[k] = arrays.stored.perturb[b, 0]
                relative[k] = arrays.stored.perturb[b, 1]
    return eps, relative


@ti.func
def unchanged(layout: ti.template()):
    """The ``change`` of every pass but LOAD_PERTURBED (unread there)."""
    return layout.vec(0.0), layout.vec(0.0), layout.vec(0.0)


class _Behaviour:
    kernel = True  #: the step runs a kernel pass
    stores = 0  #: stored arrays per plant the step reads
    rewrites = False  #: the step writes the stored kernel back to the host's array
    #: without the transforms (no log, no update law) the pass reads only the control law's gains, the
    #: stored kernel's last row (GAINS_ONLY): a launch that needs no transforms loads only that row
    gains_alone = False


@ti.data_oriented
class Swept(_Behaviour):
    """fd every step: solved on the fly, fused with the transforms, nothing stored."""

    @ti.func
    def kernel_pass(self, parts: ti.template(), at, n, dx, step, params, arrays: ti.template(), transforms):
        return parts.plant.kernel_pass(parts.layout, at, n, dx, SWEEP, unchanged(parts.layout))


@ti.data_oriented
class Periodic(_Behaviour):
    """fd every ``every`` steps into the stored kernel, read in between."""

    stores, rewrites = 1, True

    @ti.func
    def kernel_pass(self, parts: ti.template(), at, n, dx, step, params, arrays: ti.template(), transforms):
        layout, plant = ti.static((parts.layout, parts.plant))
        gains, w_end, w_norm = 0, layout.vec(0.0), layout.vec(0.0)
        if step % params.update_every == 0:
            gains, w_end, w_norm = plant.kernel_pass(layout, at, n, dx, SWEEP_STORE, unchanged(layout))
        else:
            gains, w_end, w_norm = plant.kernel_pass(layout, at, n, dx, LOAD, unchanged(layout))
        return gains, w_end, w_norm


@ti.data_oriented
class Read(_Behaviour):
    """A stored kernel (fixed or supplied), read; only the control law's gains where no transform is needed."""

    stores, gains_alone = 1, True

    @ti.func
    def kernel_pass(self, parts: ti.template(), at, n, dx, step, params, arrays: ti.template(), transforms):
        layout, plant = ti.static((parts.layout, parts.plant))
        gains, w_end, w_norm = 0, layout.vec(0.0), layout.vec(0.0)
        if transforms:
            gains, w_end, w_norm = plant.kernel_pass(layout, at, n, dx, LOAD, unchanged(layout))
        else:
            gains, w_end, w_norm = plant.kernel_pass(layout, at, n, dx, GAINS_ONLY, unchanged(layout))
        return gains, w_end, w_norm


@ti.data_oriented
class Perturbed(_Behaviour):
    """fd every ``every`` steps into the stored kernel (its sup-norm on the way), then read and perturbed
    entry by entry as the transforms read it (:func:`perturbed`), the perturbed kernel written back;
    read in between.  Two passes over the kernel where it is solved."""

    stores, rewrites = 2, True

    @ti.func
    def kernel_pass(self, parts: ti.template(), at, n, dx, step, params, arrays: ti.template(), transforms):
        layout, plant = ti.static((parts.layout, parts.plant))
        gains, w_end, w_norm = 0, layout.vec(0.0), layout.vec(0.0)
        if step % params.update_every == 0:
            swept, end, sup = plant.kernel_pass(layout, at, n, dx, SWEEP_ONLY, unchanged(layout))
            eps, relative = perturbation_of(parts, at, arrays)
            gains, w_end, w_norm = plant.kernel_pass(layout, at, n, dx, LOAD_PERTURBED, (eps, relative, eps * sup))
        else:
            gains, w_end, w_norm = plant.kernel_pass(layout, at, n, dx, LOAD, unchanged(layout))
        return gains, w_end, w_norm


@ti.data_oriented
class Absent(_Behaviour):
    """No kernel: U = 0 plus the boundary input."""

    kernel = False  #: the step skips the kernel pass and the update law


#: The behaviours by mode name (a source's ``mode``); one instance each (compile-time constants).
BEHAVIOURS = {"swept": Swept(), "periodic": Periodic(), "read": Read(), "perturbed": Perturbed(), "absent": Absent()}


def behaviour(mode: str):
    """The in-step behaviour of the source mode ``mode``."""
    return BEHAVIOURS[mode]
