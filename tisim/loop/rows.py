"""The kernel rows of the loop's step, on groups of plants side by side in vector lanes (see
:mod:`tisim.loop.step` for the step and the layout): the group layout, the node and cell indices,
the row pass (swept, stored, or read: one code, :func:`group_row`), and the perturbation.
"""

import taichi as ti

from ..core.kernel import first_diagonal_of, row_end_below, row_end_diagonal
from ..core.transforms import forward_weight

__all__ = ["COMPONENTS", "GroupLayout", "nd", "kd", "group_row", "evaluate_group", "last_row_only", "perturb_group",
           "SWEEP", "SWEEP_STORE", "SWEEP_ONLY", "LOAD"]

# The row pass's variants: sweep (transforms fused), sweep and store, sweep and store only, read.
SWEEP, SWEEP_STORE, SWEEP_ONLY, LOAD = range(4)

#: Components of a node's lane vectors, in memory order: the row pass reads the first five.
COMPONENTS = ("factor", "row0", "row1", "u", "A", "w_hat", "lambda_hat", "lam")
_F, _R0, _R1, _U, _A, _W, _LH, _LAM = range(len(COMPONENTS))
_ROW = (_R0, _R1)  # kernel row i sits in _ROW[i % 2]: row i + 1 overwrites row i - 1 in place


class GroupLayout:
    """What the group functions know at compile time: the lane field (``[node, component]``), the
    stored-kernel field (``[cell, 0]`` the kernel, ``[cell, 1]`` a perturbed loop's phi; None where
    the mode stores nothing), plants per group (``lanes``), their vector type, the layout
    (``gpu``: component-major) and whether the launch writes the environment's outputs."""

    def __init__(self, field, kernels, lanes: int, precision: str, gpu: bool, outputs: bool = False) -> None:
        self.field, self.kernels, self.lanes, self.gpu, self.outputs = field, kernels, lanes, gpu, outputs
        self.vec = ti.types.vector(lanes, ti.f64 if precision == "f64" else ti.f32)


@ti.func
def nd(lay: ti.template(), p, j):
    """Row in ``lay.field`` of node j of the group at ``p``: ``p = (g N, groups, g)`` on the CPU
    (a group's nodes one after another), on CUDA the groups' node j side by side."""
    row = p[0] + j
    if ti.static(lay.gpu):
        row = j * p[1] + p[2]
    return row


@ti.func
def kd(lay: ti.template(), p, n, i, j):
    """Row in ``lay.kernels`` of the group's stored entry k(x_i, y_j) (same orders as :func:`nd`)."""
    cell = (p[0] + i) * n + j
    if ti.static(lay.gpu):
        cell = (i * n + j) * p[1] + p[2]
    return cell


@ti.func
def group_row(lay: ti.template(), p, n, i, dx, w_cur, w2, diagonal_weight, last_weight, prev: ti.template(),
              cur: ti.template(), scheme: ti.template(), quadrature: ti.template(), how: ti.template()):
    """Row i -> i+1 of the group's kernel, the forward integral of row i+1 and the adjoint share of
    row i while both rows are in registers; row i+1 written over row i-1 (``prev``) in place.

    ``how``: sweep row i+1 (k[i+1,j] = -k[i-1,j] + (k[i,j-1] + k[i,j+1]) (1 + lambda_hat_j dx^2 / 2)
    and the row ends of :func:`tisim.core.kernel.kernel_row_ends`), also store it, only store it
    (no integrals), or load it from the stored kernel; the integrals are the same code in every
    case.  Two columns per iteration with two partial sums break the chain of dependent adds.
    Returns w_hat[i+1] and the update law's sum of w_hat^2 carried on to node i+1."""
    L = ti.static(lay.field)
    K = ti.static(lay.kernels)
    left = L[nd(lay, p, 0), cur]  # k[i, j-1], k[i, j] carried in registers along the row
    middle = L[nd(lay, p, 1), cur]
    L[nd(lay, p, 0), prev] = lay.vec(0.0)
    if ti.static(how in (SWEEP_STORE, SWEEP_ONLY)):
        K[kd(lay, p, n, i + 1, 0), 0] = lay.vec(0.0)
    t0, t1 = lay.vec(0.0), lay.vec(0.0)
    for q in range((i - 1) // 2):
        j = 2 * q + 1
        r1 = L[nd(lay, p, j + 1), cur]
        r2 = L[nd(lay, p, j + 2), cur]
        v1, v2 = lay.vec(0.0), lay.vec(0.0)
        if ti.static(how == LOAD):
            v1 = K[kd(lay, p, n, i + 1, j), 0]
            v2 = K[kd(lay, p, n, i + 1, j + 1), 0]
        else:
            v1 = -L[nd(lay, p, j), prev] + (left + r1) * L[nd(lay, p, j), _F]
            v2 = -L[nd(lay, p, j + 1), prev] + (middle + r2) * L[nd(lay, p, j + 1), _F]
        if ti.static(how in (SWEEP_STORE, SWEEP_ONLY)):
            K[kd(lay, p, n, i + 1, j), 0] = v1
            K[kd(lay, p, n, i + 1, j + 1), 0] = v2
        L[nd(lay, p, j), prev] = v1
        L[nd(lay, p, j + 1), prev] = v2
        if ti.static(how != SWEEP_ONLY):
            t0 += v1 * L[nd(lay, p, j), _U]
            t1 += v2 * L[nd(lay, p, j + 1), _U]
            L[nd(lay, p, j), _A] = L[nd(lay, p, j), _A] + middle * w_cur
            L[nd(lay, p, j + 1), _A] = L[nd(lay, p, j + 1), _A] + r1 * w_cur
        left = r1
        middle = r2
    if (i - 1) % 2 == 1:
        j = i - 1
        value = lay.vec(0.0)
        if ti.static(how == LOAD):
            value = K[kd(lay, p, n, i + 1, j), 0]
        else:
            value = -L[nd(lay, p, j), prev] + (left + L[nd(lay, p, j + 1), cur]) * L[nd(lay, p, j), _F]
        if ti.static(how in (SWEEP_STORE, SWEEP_ONLY)):
            K[kd(lay, p, n, i + 1, j), 0] = value
        L[nd(lay, p, j), prev] = value
        if ti.static(how != SWEEP_ONLY):
            t0 += value * L[nd(lay, p, j), _U]
            L[nd(lay, p, j), _A] = L[nd(lay, p, j), _A] + middle * w_cur
    diagonal = L[nd(lay, p, i), cur]
    end_below, end_diagonal = lay.vec(0.0), lay.vec(0.0)
    if ti.static(how == LOAD):
        end_below = K[kd(lay, p, n, i + 1, i), 0]
        end_diagonal = K[kd(lay, p, n, i + 1, i + 1), 0]
    else:
        lambda_i = L[nd(lay, p, i), _LH]
        other = L[nd(lay, p, i - 1 if ti.static(scheme == 0) else i + 1), _LH]
        end_below = row_end_below(lambda_i, diagonal, L[nd(lay, p, i - 1), cur], dx, scheme)
        end_diagonal = row_end_diagonal(lambda_i, other, diagonal, dx)
    if ti.static(how in (SWEEP_STORE, SWEEP_ONLY)):
        K[kd(lay, p, n, i + 1, i), 0] = end_below
        K[kd(lay, p, n, i + 1, i + 1), 0] = end_diagonal
    L[nd(lay, p, i), prev] = end_below
    L[nd(lay, p, i + 1), prev] = end_diagonal
    w_next = w_cur
    if ti.static(how != SWEEP_ONLY):
        L[nd(lay, p, i), _A] = L[nd(lay, p, i), _A] + diagonal_weight * diagonal * w_cur
        u_next = L[nd(lay, p, i + 1), _U]
        total = (t0 + t1) + end_below * L[nd(lay, p, i), _U] + last_weight * end_diagonal * u_next
        w_next = u_next - dx * total
        L[nd(lay, p, i + 1), _W] = w_next
        w2 += forward_weight(i + 1, n - 1, quadrature) * w_next * w_next
    return w_next, w2


@ti.func
def evaluate_group(lay: ti.template(), p, n, dx, scheme: ti.template(), quadrature: ti.template(),
                   how: ti.template()):
    """The group's kernel rows with w_hat and A (:func:`group_row`, ``how`` as there), on the factors
    and zeroed A that :func:`load_group` or the last :func:`update_law` left.

    Leaves w_hat and k(1, .) in the lanes and A short of the last row's share, which
    :func:`update_law` adds as it reads A.  Returns the component holding k(1, .), w_hat(1) and
    the update law's sum of w_hat^2 (one pass fewer each)."""
    L = ti.static(lay.field)
    last_weight = 0.0 if ti.static(quadrature == 0) else 0.5  # forward, node j = m
    k11 = lay.vec(0.0)
    if ti.static(how == LOAD):
        k11 = lay.kernels[kd(lay, p, n, 1, 1), 0]
    else:
        k11 = first_diagonal_of(L[nd(lay, p, 0), _LH], L[nd(lay, p, 1), _LH], dx)
    if ti.static(how in (SWEEP_STORE, SWEEP_ONLY)):
        lay.kernels[kd(lay, p, n, 0, 0), 0] = lay.vec(0.0)
        lay.kernels[kd(lay, p, n, 1, 0), 0] = lay.vec(0.0)
        lay.kernels[kd(lay, p, n, 1, 1), 0] = k11
    L[nd(lay, p, 0), _ROW[1]] = lay.vec(0.0)  # row 1 = (0, k11); no other entry is read before it is written
    L[nd(lay, p, 1), _ROW[1]] = k11
    w0 = L[nd(lay, p, 0), _U]  # k(0, 0) = 0: w(0) = u(0), no adjoint share
    u1 = L[nd(lay, p, 1), _U]
    w_cur = u1 - dx * last_weight * k11 * u1
    w2 = lay.vec(0.0)
    if ti.static(how != SWEEP_ONLY):
        L[nd(lay, p, 0), _W] = w0
        L[nd(lay, p, 1), _W] = w_cur
        w2 += forward_weight(0, n - 1, quadrature) * w0 * w0
        w2 += forward_weight(1, n - 1, quadrature) * w_cur * w_cur
    i = 1
    while i < n - 1:  # i odd here: row i in _ROW[1], row i + 1 goes over row i - 1 in _ROW[0]
        for r in ti.static(range(2)):
            if i + r < n - 1:
                w_cur, w2 = group_row(lay, p, n, i + r, dx, w_cur, w2, 1.0 if ti.static(quadrature == 0) else 0.5,
                                      last_weight, _ROW[r % 2], _ROW[(r + 1) % 2], scheme, quadrature, how)
        i += 2
    return _ROW[0] + (n - 1) % 2, w_cur, w2


@ti.func
def last_row_only(lay: ti.template(), p, n):
    """A stored kernel's k(1, .) into component row0 (all the control law needs where neither the
    update law nor a log reads w_hat and A: a fixed kernel between log steps).  Returns row0."""
    for j in range(n):
        lay.field[nd(lay, p, j), _R0] = lay.kernels[kd(lay, p, n, n - 1, j), 0]
    return _R0


@ti.func
def perturb_group(lay: ti.template(), p, n, eps, relative):
    """k_hat = k + eps ||k||_inf phi on the group's stored triangles (lane by lane: ``eps``, and
    ``relative`` != 0 for phi = k / ||k||_inf, i.e. k_hat = k + eps k; otherwise phi is component 1
    of the stored kernel).  eps = 0 leaves every bit (k + 0 = k)."""
    K = ti.static(lay.kernels)
    sup = lay.vec(0.0)
    for i in range(n):
        for j in range(i + 1):
            sup = ti.max(sup, ti.abs(K[kd(lay, p, n, i, j), 0]))
    scale = eps * sup
    for i in range(n):
        for j in range(i + 1):
            k = K[kd(lay, p, n, i, j), 0]
            K[kd(lay, p, n, i, j), 0] = ti.select(relative != 0, k + eps * k, k + scale * K[kd(lay, p, n, i, j), 1])
