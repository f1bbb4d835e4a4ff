"""The closed loop with plants across SIMD lanes: the fd backend, kernel swept every step.

The same step as :mod:`tisim.loop.kernels` (its docstring gives the order and the math), on a
different layout: a thread owns a *group* of plants (:func:`tisim.loop.simd.group_lanes`), and every value of the
loop at a node (lambda_hat, lambda, the sweep's factor, two rolling kernel rows, u, w_hat, A)
is a ``ti.Vector`` of the group's plants side by side.  One vector instruction then advances
every plant of the group (8 f64 or 16 f32 plants fill a 64-byte cache line and an AVX-512
register), where the one-plant-per-thread kernel runs the sweep as scalar code.

Per plant the arithmetic is the other path's, operation for operation (same partial sums,
same order; fast_math is off), so a plant gives the same bits on either path, alone or in any
group: Taichi's vector operations are elementwise.  Plants that are not there (padding up to
a whole group) and plants that stop (diverged) ride along as zero lanes: their state is copied
out when they stop, their lanes are zeroed, and zeros stay zeros (finite, never subnormal),
so the other plants of the group are neither changed nor slowed.

Layout (why a Taichi field and not an ndarray): the lanes live in one vector field indexed
``[node, component]`` that grows on demand (:func:`tisim.loop.simd.lane_field`).  On ndarrays
Taichi computes each element's address in i32 and reloads the base pointer after every store,
so LLVM cannot prove the lanes of a vector contiguous and emits gathers (measured: 0.32 vs
0.65 Gcell/s for the same sweep); the field's two nested dense levels put a node's components
at constant offsets from one address per node (another 1.2-1.5x against one flat index).

* CPU: node-major, a group's nodes one after another (:func:`nd`) -- a group's values are one
  contiguous block (about 50 kB at N = 101, mostly in L1) and its thread streams through it.
* CUDA: component-major, the groups' node j side by side, one plant per thread (lanes = 1) --
  the threads of a warp read neighbouring addresses (coalesced).  The kernels are the same
  code; only the node index, the field's level order and the lane count differ.

The state moves into the lanes at the start of each launch and back at its end (O(B N), once
per chunk of thousands of steps); the logs are written plant by plant as on the other path.
"""

import taichi as ti

from ..core.kernel import factor_of, first_diagonal_of, row_end_below, row_end_diagonal
from ..core.transforms import forward_weight
from .kernels import SCALARS

__all__ = ["COMPONENTS", "Lanes", "nd", "group_row", "evaluate_group", "update_law", "clear_adjoint", "control_law",
           "log_state", "load_group", "store_plant"]

#: Components of a node's lane vectors, in memory order: the row pass reads the first five.
COMPONENTS = ("factor", "row0", "row1", "u", "A", "w_hat", "lambda_hat", "lam")
_F, _R0, _R1, _U, _A, _W, _LH, _LAM = range(len(COMPONENTS))
_C = len(COMPONENTS)
_ROW = (_R0, _R1)  # kernel row i sits in _ROW[i % 2]: row i + 1 overwrites row i - 1 in place

_NS = len(SCALARS)
_COL = {name: SCALARS.index(name) for name in SCALARS}


class Lanes:
    """What the group functions know at compile time: the lane field, plants per group, their
    vector type and the layout (``gpu``: component-major)."""

    def __init__(self, field, lanes: int, precision: str, gpu: bool) -> None:
        self.field, self.lanes, self.gpu = field, lanes, gpu
        self.vec = ti.types.vector(lanes, ti.f64 if precision == "f64" else ti.f32)


@ti.func
def nd(lay: ti.template(), p, j):
    """Row in ``lay.field`` of node j of the group at ``p``: ``p = (g N, groups)`` on the CPU
    (a group's nodes one after another), ``(g, groups)`` on CUDA (the groups' node j side by side)."""
    row = p[0] + j
    if ti.static(lay.gpu):
        row = j * p[1] + p[0]
    return row


@ti.func
def group_row(lay: ti.template(), p, n, i, dx, w_cur, w2, diagonal_weight, last_weight, prev: ti.template(),
              cur: ti.template(), scheme: ti.template(), quadrature: ti.template()):
    """Row i -> i+1 of the group's sweep, the forward integral of row i+1 and the adjoint share of
    row i: :func:`tisim.loop.kernels.lane_row` on vectors of plants (same operations, same
    order), row i+1 written over row i-1 (``prev``) in place.  Returns w_hat[i+1] and the update
    law's sum of w_hat^2 carried on to node i+1 (the order of :func:`tisim.loop.kernels.update_law`)."""
    L = ti.static(lay.field)
    left = L[nd(lay, p, 0), cur]  # k[i, j-1], k[i, j] carried in registers along the row
    middle = L[nd(lay, p, 1), cur]
    L[nd(lay, p, 0), prev] = lay.vec(0.0)
    t0, t1 = lay.vec(0.0), lay.vec(0.0)
    for q in range((i - 1) // 2):
        j = 2 * q + 1
        r1 = L[nd(lay, p, j + 1), cur]
        r2 = L[nd(lay, p, j + 2), cur]
        v1 = -L[nd(lay, p, j), prev] + (left + r1) * L[nd(lay, p, j), _F]
        v2 = -L[nd(lay, p, j + 1), prev] + (middle + r2) * L[nd(lay, p, j + 1), _F]
        L[nd(lay, p, j), prev] = v1
        L[nd(lay, p, j + 1), prev] = v2
        t0 += v1 * L[nd(lay, p, j), _U]
        t1 += v2 * L[nd(lay, p, j + 1), _U]
        L[nd(lay, p, j), _A] = L[nd(lay, p, j), _A] + middle * w_cur
        L[nd(lay, p, j + 1), _A] = L[nd(lay, p, j + 1), _A] + r1 * w_cur
        left = r1
        middle = r2
    if (i - 1) % 2 == 1:
        j = i - 1
        value = -L[nd(lay, p, j), prev] + (left + L[nd(lay, p, j + 1), cur]) * L[nd(lay, p, j), _F]
        L[nd(lay, p, j), prev] = value
        t0 += value * L[nd(lay, p, j), _U]
        L[nd(lay, p, j), _A] = L[nd(lay, p, j), _A] + middle * w_cur
    diagonal = L[nd(lay, p, i), cur]
    lambda_i = L[nd(lay, p, i), _LH]
    other = L[nd(lay, p, i - 1 if ti.static(scheme == 0) else i + 1), _LH]
    end_below = row_end_below(lambda_i, diagonal, L[nd(lay, p, i - 1), cur], dx, scheme)
    end_diagonal = row_end_diagonal(lambda_i, other, diagonal, dx)
    L[nd(lay, p, i), prev] = end_below
    L[nd(lay, p, i + 1), prev] = end_diagonal
    L[nd(lay, p, i), _A] = L[nd(lay, p, i), _A] + diagonal_weight * diagonal * w_cur
    u_next = L[nd(lay, p, i + 1), _U]
    total = (t0 + t1) + end_below * L[nd(lay, p, i), _U] + last_weight * end_diagonal * u_next
    w_next = u_next - dx * total
    L[nd(lay, p, i + 1), _W] = w_next
    return w_next, w2 + forward_weight(i + 1, n - 1, quadrature) * w_next * w_next


@ti.func
def evaluate_group(lay: ti.template(), p, n, dx, scheme: ti.template(), quadrature: ti.template()):
    """The group's sweep with w_hat and A (:func:`tisim.loop.kernels.evaluate_lanes` on vectors),
    on the factors and zeroed A that :func:`load_group` or the last :func:`update_law` left.

    Leaves w_hat and k(1, .) in the lanes and A short of the last row's share, which
    :func:`update_law` adds as it reads A.  Returns the component holding k(1, .), w_hat(1) and
    the update law's sum of w_hat^2 (one pass fewer each)."""
    L = ti.static(lay.field)
    last_weight = 0.0 if ti.static(quadrature == 0) else 0.5  # forward, node j = m
    k11 = first_diagonal_of(L[nd(lay, p, 0), _LH], L[nd(lay, p, 1), _LH], dx)
    L[nd(lay, p, 0), _ROW[1]] = lay.vec(0.0)  # row 1 = (0, k11); no other entry is read before it is written
    L[nd(lay, p, 1), _ROW[1]] = k11
    w0 = L[nd(lay, p, 0), _U]  # k(0, 0) = 0: w(0) = u(0), no adjoint share
    L[nd(lay, p, 0), _W] = w0
    u1 = L[nd(lay, p, 1), _U]
    w_cur = u1 - dx * last_weight * k11 * u1
    L[nd(lay, p, 1), _W] = w_cur
    w2 = lay.vec(0.0)
    w2 += forward_weight(0, n - 1, quadrature) * w0 * w0
    w2 += forward_weight(1, n - 1, quadrature) * w_cur * w_cur
    i = 1
    while i < n - 1:  # i odd here: row i in _ROW[1], row i + 1 goes over row i - 1 in _ROW[0]
        for r in ti.static(range(2)):
            if i + r < n - 1:
                w_cur, w2 = group_row(lay, p, n, i + r, dx, w_cur, w2, 1.0 if ti.static(quadrature == 0) else 0.5,
                                      last_weight, _ROW[r % 2], _ROW[(r + 1) % 2], scheme, quadrature)
        i += 2
    return _ROW[0] + (n - 1) % 2, w_cur, w2


@ti.func
def update_law(lay: ti.template(), p, n, dx, dt, gain, bar, last, w_last, w2, quadrature: ti.template()):
    """:func:`tisim.loop.kernels.update_law` on vectors, in place on the lanes' lambda_hat, in one pass
    with the last row's adjoint share (``evaluate_lanes``' closing pass: k(1, .) in component
    ``last``, w_hat(1) = ``w_last``) and the next sweep's factors and zeroed A.  ``w2``: the sum of
    w_hat^2 from the sweep.  Returns sum |lambda_hat^{n+1}| per plant."""
    L = ti.static(lay.field)
    if ti.static(quadrature == 0):
        w2 += L[nd(lay, p, n - 1), _W] * L[nd(lay, p, n - 1), _W]  # the seed sums every node
    scale = gain / (1.0 + dx * w2)
    share = w_last if ti.static(quadrature == 0) else 0.5 * w_last  # last row: seed 1; trapezoid 1/2, 0 at x = 1
    size = lay.vec(0.0)
    for j in range(n):
        adjoint = L[nd(lay, p, j), _A]
        if 0 < j < n - 1:
            adjoint += L[nd(lay, p, j), last] * share
        if ti.static(quadrature == 0):
            if j == n - 1:
                adjoint += L[nd(lay, p, j), last] * w_last
        phi = scale * L[nd(lay, p, j), _U] * (L[nd(lay, p, j), _W] - dx * adjoint)
        current = L[nd(lay, p, j), _LH]
        phi = ti.select((ti.abs(current) >= bar) & (phi * current > 0), 0.0, phi)
        updated = ti.min(ti.max(current + dt * phi, -bar), bar)
        L[nd(lay, p, j), _LH] = updated
        L[nd(lay, p, j), _F] = factor_of(updated, dx)
        L[nd(lay, p, j), _A] = lay.vec(0.0)
        size += ti.abs(updated)
    return size


@ti.func
def clear_adjoint(lay: ti.template(), p, n):
    """A = 0 for the next sweep, where no update law ran (lambda_hat, so the factors, unchanged)."""
    for j in range(n):
        lay.field[nd(lay, p, j), _A] = lay.vec(0.0)


@ti.func
def control_law(lay: ti.template(), p, n, dx, ratio, dt, last, control, with_inputs, residual,
                quadrature: ti.template()):
    """The FTCS step of the interior (:func:`tisim.core.plant.ftcs_interior`), u_0 = 0, and the control
    law (:func:`tisim.loop.kernels.control_law`: U from k(1, .) in component ``last``, plus each
    plant's boundary input ``residual`` when ``with_inputs``, written to u_{N-1}) in one pass, on
    vectors.  Returns (max |u|, sum |u|) per plant."""
    L = ti.static(lay.field)
    left = L[nd(lay, p, 0), _U]
    middle = L[nd(lay, p, 1), _U]
    zero = lay.vec(0.0)
    L[nd(lay, p, 0), _U] = zero
    peak, size, integral = ti.max(zero, ti.abs(zero)), zero + ti.abs(zero), zero  # node 0 of the control sums
    if control != 0:
        integral += forward_weight(0, n - 1, quadrature) * L[nd(lay, p, 0), last] * zero
    for j in range(1, n - 1):
        right = L[nd(lay, p, j + 1), _U]
        value = middle + ratio * (left - 2.0 * middle + right) + dt * L[nd(lay, p, j), _LAM] * middle
        L[nd(lay, p, j), _U] = value
        left = middle
        middle = right
        peak = ti.max(peak, ti.abs(value))
        size += ti.abs(value)
        if control != 0:
            integral += forward_weight(j, n - 1, quadrature) * L[nd(lay, p, j), last] * value
    boundary = lay.vec(0.0)
    if control != 0:
        k_end = L[nd(lay, p, n - 1), last]
        boundary = dx * integral / (1.0 - dx * forward_weight(n - 1, n - 1, quadrature) * k_end)
    if with_inputs:
        boundary += residual
    L[nd(lay, p, n - 1), _U] = boundary
    return ti.max(peak, ti.abs(boundary)), size + ti.abs(boundary)


@ti.func
def log_state(lay: ti.template(), p, g, entry, n, dx, gain, status: ti.template(), log_scalars: ti.template(),
              log_u: ti.template(), log_lambda_hat: ti.template(), field_plants, batch):
    """Log entry ``entry`` of the group's running plants (:func:`tisim.loop.kernels.log_state`:
    the sums on vectors, then each plant's columns, and its fields if it is a field plant)."""
    L = ti.static(lay.field)
    u2, umax, e2, w2 = lay.vec(0.0), lay.vec(0.0), lay.vec(0.0), lay.vec(0.0)
    for j in range(n):
        u = L[nd(lay, p, j), _U]
        u2 += u * u
        umax = ti.max(umax, ti.abs(u))
        e = L[nd(lay, p, j), _LAM] - L[nd(lay, p, j), _LH]
        e2 += e * e
        w2 += L[nd(lay, p, j), _W] * L[nd(lay, p, j), _W]
    u2 *= dx
    e2 *= dx
    w2 *= dx
    boundary = L[nd(lay, p, n - 1), _U]
    fields = 0
    for k in range(lay.lanes):
        b = g * lay.lanes + k
        if b < batch:
            if status[2 * b] == 0:
                s = (entry * batch + b) * _NS
                log_scalars[s + _COL["U"]] = boundary[k]
                log_scalars[s + _COL["u_l2"]] = ti.sqrt(u2[k])
                log_scalars[s + _COL["u_max"]] = umax[k]
                log_scalars[s + _COL["lambda_err_l2"]] = ti.sqrt(e2[k])
                log_scalars[s + _COL["w_hat_l2"]] = ti.sqrt(w2[k])
                log_scalars[s + _COL["lyapunov"]] = 0.5 * ti.log(1.0 + w2[k]) + e2[k] / (2.0 * gain)
                if b < field_plants:
                    fields += 1
    if fields > 0:
        for j in range(n):
            u, lambda_hat = L[nd(lay, p, j), _U], L[nd(lay, p, j), _LH]
            for k in range(lay.lanes):
                b = g * lay.lanes + k
                if b < field_plants:
                    if status[2 * b] == 0:
                        o = (entry * field_plants + b) * n
                        log_u[o + j] = u[k]
                        log_lambda_hat[o + j] = lambda_hat[k]


@ti.func
def load_group(lay: ti.template(), p, g, n, dx, u: ti.template(), lam: ti.template(), lambda_hat: ti.template(),
               status: ti.template(), batch):
    """The group's running plants into the lanes (absent and stopped ones as zeros), with the first
    sweep's factors and zeroed A; returns how many run."""
    L = ti.static(lay.field)
    alive = 0
    for k in range(lay.lanes):
        b = g * lay.lanes + k
        if b < batch:
            if status[2 * b] == 0:
                alive += 1
    for j in range(n):
        vu, vlam, vlh = lay.vec(0.0), lay.vec(0.0), lay.vec(0.0)
        for k in range(lay.lanes):
            b = g * lay.lanes + k
            if b < batch:
                if status[2 * b] == 0:
                    vu[k] = u[b, j]
                    vlam[k] = lam[b, j]
                    vlh[k] = lambda_hat[b, j]
        L[nd(lay, p, j), _U] = vu
        L[nd(lay, p, j), _LAM] = vlam
        L[nd(lay, p, j), _LH] = vlh
        L[nd(lay, p, j), _F] = factor_of(vlh, dx)
        L[nd(lay, p, j), _A] = lay.vec(0.0)
    return alive


@ti.func
def store_plant(lay: ti.template(), p, k, b, n, u: ti.template(), lambda_hat: ti.template(),
                clear):
    """Plant b (lane k) back to ``u`` and ``lambda_hat``; ``clear``: its lanes become zeros (it stopped)."""
    L = ti.static(lay.field)
    for j in range(n):
        u[b, j] = L[nd(lay, p, j), _U][k]
        lambda_hat[b, j] = L[nd(lay, p, j), _LH][k]
        if clear:  # a zero plant: lambda_hat = 0, factor 1, so every value it computes is 0
            L[nd(lay, p, j), _U][k] = 0.0
            L[nd(lay, p, j), _LH][k] = 0.0
            L[nd(lay, p, j), _LAM][k] = 0.0
            L[nd(lay, p, j), _F][k] = 1.0
