"""Where a group's values sit in the lane fields: the layout every plant class's step shares.

A thread owns a *group* of plants (``layout.lanes`` plants side by side in a ``ti.Vector``), and
every value of the loop at a node is one such vector in ``layout.field[row, component]``; a
plant class names its components (:attr:`tisim.loop.plants.PlantClass.components`).  Stored
kernels sit in ``layout.kernels[row, 0]`` (``[row, 1]``: a perturbed loop's phi), a plant's
``cells`` stored values per group: cell ``c`` of a class with N x N kernels is ``c = i N + j``,
of a class with kernels of one variable ``c = j``.

* CPU: node-major, a group's nodes one after another, then its cells one after another.
* CUDA (``layout.gpu``): component-major, the groups' node j (cell c) side by side, one plant per
  thread: the threads of a warp read neighbouring addresses.

``at`` is where the group sits, ``ti.Vector([g N, groups, g])`` (its first node row on the CPU,
the number of groups, its index), built once per group by :func:`group_at`.
"""

import taichi as ti

__all__ = ["GroupLayout", "group_at", "node", "cell", "plant_of", "running"]


class GroupLayout:
    """What the group functions know at compile time: the lane field (``[node row, component]``), the
    stored-kernel field (``[cell row, 0]`` the kernel, ``[cell row, 1]`` a perturbed loop's phi; None
    where the source stores nothing), plants per group (``lanes``), their vector type, the layout
    (``gpu``: component-major) and whether the launch writes the environment's outputs."""

    def __init__(self, field, kernels, lanes: int, precision: str, gpu: bool, outputs: bool = False) -> None:
        self.field, self.kernels, self.lanes, self.gpu, self.outputs = field, kernels, lanes, gpu, outputs
        self.vec = ti.types.vector(lanes, ti.f64 if precision == "f64" else ti.f32)


@ti.func
def group_at(g, n, groups):
    """Where group g sits: (its first node row on the CPU, the number of groups, g)."""
    return ti.Vector([g * n, groups, g])


@ti.func
def node(layout: ti.template(), at, j):
    """Row in ``layout.field`` of node j of the group ``at`` (CPU: its nodes one after another; CUDA:
    the groups' node j side by side)."""
    row = at[0] + j
    if ti.static(layout.gpu):
        row = j * at[1] + at[2]
    return row


@ti.func
def cell(layout: ti.template(), at, cells, c):
    """Row in ``layout.kernels`` of stored cell ``c`` of the group ``at`` (``cells`` per plant; the
    same orders as :func:`node`)."""
    row = at[2] * cells + c
    if ti.static(layout.gpu):
        row = c * at[1] + at[2]
    return row


@ti.func
def plant_of(layout: ti.template(), at, k):
    """The batch index of lane k of the group ``at``."""
    return at[2] * layout.lanes + k


@ti.func
def running(layout: ti.template(), at, k, batch, stopped: ti.template()):
    """Whether lane k of the group ``at`` holds a plant that is there and has not stopped."""
    b = plant_of(layout, at, k)
    result = False
    if b < batch:
        result = stopped[b] == 0
    return result
