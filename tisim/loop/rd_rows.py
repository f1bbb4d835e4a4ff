"""The reaction-diffusion class's kernel pass in the loop's step, on groups of plants side by side in
vector lanes (:mod:`tisim.loop.step` for the step, :mod:`tisim.loop.layout` for the layout): the
lane components, the row pass (swept, stored, or read: one code, :func:`group_row`) and the
control law's row alone (:func:`last_row_only`).
"""

import taichi as ti

from ..core.kernel import first_diagonal_of, row_end_below, row_end_diagonal
from ..core.transforms import forward_weight
from .layout import cell, node
from .passes import LOAD, LOAD_PERTURBED, SWEEP_ONLY, SWEEP_STORE, perturbed

__all__ = ["COMPONENTS", "tri", "group_row", "evaluate_group", "last_row_only"]

#: Components of a node's lane vectors, in memory order: the row pass reads the first five.
COMPONENTS = ("factor", "row0", "row1", "u", "A", "w_hat", "lambda_hat", "lam")
_FACTOR, _ROW0, _ROW1, _U, _ADJOINT, _W_HAT, _ESTIMATE, _TRUE = range(len(COMPONENTS))
_ROW = (_ROW0, _ROW1)  # kernel row i sits in _ROW[i % 2]: row i + 1 overwrites row i - 1 in place


@ti.func
def tri(layout: ti.template(), at, n, i, j):
    """Row in ``layout.kernels`` of the group's stored entry k(x_i, y_j): cell i N + j of N^2."""
    return cell(layout, at, n * n, i * n + j)


@ti.func
def _entry(layout: ti.template(), at, n, i, j, left, right, prev: ti.template(), how: ti.template(),
           change: ti.template()):
    """Entry (i, j), 0 < j < i - 1, of the row being made: swept, -k[i-2, j] + (left + right) f_j with
    k[i-2, j] in component ``prev``, loaded, or loaded perturbed (``change``); stored where ``how`` stores."""
    L, K = ti.static(layout.field, layout.kernels)
    value = layout.vec(0.0)
    if ti.static(how == LOAD):
        value = K[tri(layout, at, n, i, j), 0]
    elif ti.static(how == LOAD_PERTURBED):
        value = _perturb_entry(layout, at, n, i, j, change)
    else:
        value = -L[node(layout, at, j), prev] + (left + right) * L[node(layout, at, j), _FACTOR]
    if ti.static(how in (SWEEP_STORE, SWEEP_ONLY)):
        K[tri(layout, at, n, i, j), 0] = value
    return value


@ti.func
def _row_ends(layout: ti.template(), at, n, i, dx, cur: ti.template(), scheme: ti.template(), how: ti.template(),
              change: ti.template()):
    """Row i + 1's last two entries (i + 1, i) and (i + 1, i + 1) (:func:`tisim.core.kernel.kernel_row_ends`,
    row i in component ``cur``), loaded, or loaded perturbed; stored where ``how`` stores."""
    L, K = ti.static(layout.field, layout.kernels)
    end_below, end_diagonal = layout.vec(0.0), layout.vec(0.0)
    if ti.static(how == LOAD):
        end_below = K[tri(layout, at, n, i + 1, i), 0]
        end_diagonal = K[tri(layout, at, n, i + 1, i + 1), 0]
    elif ti.static(how == LOAD_PERTURBED):
        end_below = _perturb_entry(layout, at, n, i + 1, i, change)
        end_diagonal = _perturb_entry(layout, at, n, i + 1, i + 1, change)
    else:
        lambda_i = L[node(layout, at, i), _ESTIMATE]
        other = L[node(layout, at, i - 1 if ti.static(scheme == 0) else i + 1), _ESTIMATE]
        end_below = row_end_below(lambda_i, L[node(layout, at, i), cur], L[node(layout, at, i - 1), cur], dx, scheme)
        end_diagonal = row_end_diagonal(lambda_i, other, L[node(layout, at, i), cur], dx)
    if ti.static(how in (SWEEP_STORE, SWEEP_ONLY)):
        K[tri(layout, at, n, i + 1, i), 0] = end_below
        K[tri(layout, at, n, i + 1, i + 1), 0] = end_diagonal
    return end_below, end_diagonal


@ti.func
def _with_sup(sup, value, how: ti.template()):
    """SWEEP_ONLY's running max |k| with one more entry (the other passes carry the sum of w_hat^2 instead)."""
    result = sup
    if ti.static(how == SWEEP_ONLY):
        result = ti.max(sup, ti.abs(value))
    return result


@ti.func
def group_row(layout: ti.template(), at, n, i, dx, w_cur, w2, parity: ti.template(), codes: ti.template(),
              change: ti.template()):
    """Row i -> i+1 of the group's kernel, the forward integral of row i+1 and the adjoint share of
    row i while both rows are in registers; row i+1 written over row i-1 in place (row i in component
    ``_ROW[(parity + 1) % 2]``, row i-1 and i+1 in ``_ROW[parity % 2]``).  ``codes`` = (scheme,
    quadrature, how), compile-time.

    ``how``: sweep row i+1 (k[i+1,j] = -k[i-1,j] + (k[i,j-1] + k[i,j+1]) (1 + lambda_hat_j dx^2 / 2)
    and the row ends of :func:`tisim.core.kernel.kernel_row_ends`), also store it, only store it
    (no integrals), or load it from the stored kernel (LOAD_PERTURBED: each entry perturbed as it is
    read, ``change``, and written back, column 0 too); the integrals are the same code in every
    case.  Two columns per iteration with two partial sums break the chain of dependent adds.
    Returns w_hat[i+1] and the update law's sum of w_hat^2 carried on to node i+1 (SWEEP_ONLY: the
    running max |k| of the rows written, in its place)."""
    L = ti.static(layout.field)
    K = ti.static(layout.kernels)
    scheme, quadrature, how = ti.static(codes)
    prev, cur = ti.static(_ROW[parity % 2], _ROW[(parity + 1) % 2])
    diagonal_weight = 1.0 if ti.static(quadrature == 0) else 0.5  # the adjoint's weight of node i
    last_weight = 0.0 if ti.static(quadrature == 0) else 0.5  # forward, node j = m
    left = L[node(layout, at, 0), cur]  # k[i, j-1], k[i, j] carried in registers along the row
    middle = L[node(layout, at, 1), cur]
    L[node(layout, at, 0), prev] = layout.vec(0.0)
    if ti.static(how in (SWEEP_STORE, SWEEP_ONLY)):
        K[tri(layout, at, n, i + 1, 0), 0] = layout.vec(0.0)
    if ti.static(how == LOAD_PERTURBED):  # k(x, 0) = 0 is not read, but its perturbed entry is stored
        _perturb_entry(layout, at, n, i + 1, 0, change)
    t0, t1 = layout.vec(0.0), layout.vec(0.0)
    for q in range((i - 1) // 2):
        j = 2 * q + 1
        r1 = L[node(layout, at, j + 1), cur]
        r2 = L[node(layout, at, j + 2), cur]
        v1 = _entry(layout, at, n, i + 1, j, left, r1, prev, how, change)
        v2 = _entry(layout, at, n, i + 1, j + 1, middle, r2, prev, how, change)
        w2 = _with_sup(_with_sup(w2, v1, how), v2, how)
        L[node(layout, at, j), prev] = v1
        L[node(layout, at, j + 1), prev] = v2
        if ti.static(how != SWEEP_ONLY):
            t0 += v1 * L[node(layout, at, j), _U]
            t1 += v2 * L[node(layout, at, j + 1), _U]
            L[node(layout, at, j), _ADJOINT] = L[node(layout, at, j), _ADJOINT] + middle * w_cur
            L[node(layout, at, j + 1), _ADJOINT] = L[node(layout, at, j + 1), _ADJOINT] + r1 * w_cur
        left = r1
        middle = r2
    if (i - 1) % 2 == 1:
        j = i - 1
        value = _entry(layout, at, n, i + 1, j, left, L[node(layout, at, j + 1), cur], prev, how, change)
        w2 = _with_sup(w2, value, how)
        L[node(layout, at, j), prev] = value
        if ti.static(how != SWEEP_ONLY):
            t0 += value * L[node(layout, at, j), _U]
            L[node(layout, at, j), _ADJOINT] = L[node(layout, at, j), _ADJOINT] + middle * w_cur
    diagonal = L[node(layout, at, i), cur]
    end_below, end_diagonal = _row_ends(layout, at, n, i, dx, cur, scheme, how, change)
    w2 = _with_sup(_with_sup(w2, end_below, how), end_diagonal, how)
    L[node(layout, at, i), prev] = end_below
    L[node(layout, at, i + 1), prev] = end_diagonal
    w_next = w_cur
    if ti.static(how != SWEEP_ONLY):
        L[node(layout, at, i), _ADJOINT] = L[node(layout, at, i), _ADJOINT] + diagonal_weight * diagonal * w_cur
        u_next = L[node(layout, at, i + 1), _U]
        total = (t0 + t1) + end_below * L[node(layout, at, i), _U] + last_weight * end_diagonal * u_next
        w_next = u_next - dx * total
        L[node(layout, at, i + 1), _W_HAT] = w_next
        w2 += forward_weight(i + 1, n - 1, quadrature) * w_next * w_next
    return w_next, w2


@ti.func
def _perturb_entry(layout: ti.template(), at, n, i, j, change: ti.template()):
    """The stored entry (i, j) perturbed (:func:`tisim.loop.passes.perturbed`), written back; returns it."""
    K = ti.static(layout.kernels)
    value = perturbed(K[tri(layout, at, n, i, j), 0], K[tri(layout, at, n, i, j), 1], change)
    K[tri(layout, at, n, i, j), 0] = value
    return value


@ti.func
def evaluate_group(layout: ti.template(), at, n, dx, scheme: ti.template(), quadrature: ti.template(),
                   how: ti.template(), change: ti.template()):
    """The group's kernel rows with w_hat and A (:func:`group_row`, ``how`` as there), on the factors
    and zeroed A that :func:`tisim.loop.step.load_group` or the last update law
    (:meth:`tisim.loop.reaction_diffusion.ReactionDiffusionStep.update_law`) left.

    Leaves w_hat and k(1, .) in the lanes and A short of the last row's share, which the update
    law adds as it reads A.  Returns the component holding k(1, .), w_hat(1) and
    the update law's sum of w_hat^2 (one pass fewer each; SWEEP_ONLY: the kernel's max |k| instead,
    entry by entry in the order of the rows, so the same value as any pass over the stored triangle)."""
    L = ti.static(layout.field)
    last_weight = 0.0 if ti.static(quadrature == 0) else 0.5  # forward, node j = m
    k11 = layout.vec(0.0)
    if ti.static(how == LOAD):
        k11 = layout.kernels[tri(layout, at, n, 1, 1), 0]
    elif ti.static(how == LOAD_PERTURBED):  # k(0, 0) and k(1, 0) are not read, but stored perturbed
        _perturb_entry(layout, at, n, 0, 0, change)
        _perturb_entry(layout, at, n, 1, 0, change)
        k11 = _perturb_entry(layout, at, n, 1, 1, change)
    else:
        k11 = first_diagonal_of(L[node(layout, at, 0), _ESTIMATE], L[node(layout, at, 1), _ESTIMATE], dx)
    if ti.static(how in (SWEEP_STORE, SWEEP_ONLY)):
        layout.kernels[tri(layout, at, n, 0, 0), 0] = layout.vec(0.0)
        layout.kernels[tri(layout, at, n, 1, 0), 0] = layout.vec(0.0)
        layout.kernels[tri(layout, at, n, 1, 1), 0] = k11
    L[node(layout, at, 0), _ROW[1]] = layout.vec(0.0)  # row 1 = (0, k11); no other entry is read before it is written
    L[node(layout, at, 1), _ROW[1]] = k11
    w0 = L[node(layout, at, 0), _U]  # k(0, 0) = 0: w(0) = u(0), no adjoint share
    u1 = L[node(layout, at, 1), _U]
    w_cur = u1 - dx * last_weight * k11 * u1
    w2 = layout.vec(0.0)
    if ti.static(how == SWEEP_ONLY):
        w2 = ti.abs(k11)  # the rows 0 and 1: zeros and k11
    if ti.static(how != SWEEP_ONLY):
        L[node(layout, at, 0), _W_HAT] = w0
        L[node(layout, at, 1), _W_HAT] = w_cur
        w2 += forward_weight(0, n - 1, quadrature) * w0 * w0
        w2 += forward_weight(1, n - 1, quadrature) * w_cur * w_cur
    i = 1
    while i < n - 1:  # i odd here: row i in _ROW[1], row i + 1 goes over row i - 1 in _ROW[0]
        for r in ti.static(range(2)):
            if i + r < n - 1:
                w_cur, w2 = group_row(layout, at, n, i + r, dx, w_cur, w2, r, ti.static((scheme, quadrature, how)),
                                      change)
        i += 2
    return _ROW[0] + (n - 1) % 2, w_cur, w2


@ti.func
def last_row_only(layout: ti.template(), at, n):
    """A stored kernel's k(1, .) into component row0 (all the control law needs where neither the
    update law nor a log reads w_hat and A: a fixed kernel between log steps).  Returns row0."""
    for j in range(n):
        layout.field[node(layout, at, j), _ROW0] = layout.kernels[tri(layout, at, n, n - 1, j), 0]
    return _ROW0
