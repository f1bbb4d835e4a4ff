"""The adaptive closed loop for B plants at once, in one Taichi kernel per chunk of steps.

One step n -> n+1 (SPEC section 3, the seed's order):

1. k_hat from lambda_hat^n (the kernel backend: a fresh sweep, or a stored kernel);
2. w_hat = u^n - int_0^x k_hat u^n and the adjoint A = int_x^1 k_hat(y, x) w_hat(y) dy,
   accumulated row by row as the kernel rows appear;
3. phi = gain u^n (w_hat - A) / (1 + ||w_hat||^2), lambda_hat^{n+1} = lambda_hat^n + dt Proj(phi);
4. interior of u^{n+1} by FTCS from u^n, u_0 = 0, then U = int_0^1 k_hat(1, y) u^{n+1}(y) dy at x = 1
   (with the trapezoid rule U appears on both sides and is solved for).

Projection (bound ``lambda_bar``): the update is zeroed where |lambda_hat| >= lambda_bar and
phi lambda_hat > 0, and the discrete step is clipped to [-lambda_bar, lambda_bar] so the
bound holds exactly at every step.

Parallelism: one thread per plant (spread outer loop), each thread running every
step of a chunk for its plant: sweep, integrals, update, plant step, control,
logging.  With the ``fd`` backend and ``update_every = 1`` no (N, N) kernel is
stored: a plant needs 3N state values (u, lambda, lambda_hat), N lane 8-vectors on which
the sweep runs (factor, three rolling kernel rows, u, w_hat, A, a spare) and 7N flat
scratch values (w_hat, A and k(1, .) for the rest of the step).  Other backends keep one
(N, N) kernel per plant and sweep or read it in the flat scratch.

Logs (every ``log_every`` steps, from t = 0 to the end inclusive) go into
preallocated arrays: the scalars for every plant, the fields u and lambda_hat
for the first ``field_plants`` plants.  A plant whose state becomes non-finite or
exceeds ``divergence_bound`` is stopped and flagged; its later log entries stay NaN.
"""

import math
from collections.abc import Callable
from dataclasses import dataclass

import numpy as np
import taichi as ti

from ..core import checks
from ..core.backend import ensure_initialized
from ..core.grid import Grid
from ..core.kernel import kernel_factor, kernel_first_diagonal, kernel_row_ends, scheme_code, solve_kernel, sweep_full
from ..core.launch import Variants
from ..core.metrics import triangle_rel_l2
from ..core.plant import ftcs_interior
from ..core.spread import spread_factor
from ..core.transforms import forward_weight, quadrature_code

__all__ = ["BACKENDS", "SCALARS", "ClosedLoop", "LoopLogs", "KernelFunction", "loop_memory_per_plant"]

#: Kernel backends: fd (sweep), frozen (k of lambda_hat(0)), exact (k of lambda), open (U = 0),
#: neural (a Python callable lambda_hat (B, N) -> kernels (B, N, N)).
BACKENDS = ("fd", "frozen", "exact", "open", "neural")

#: Logged scalar series, in column order.
SCALARS = ("U", "u_l2", "u_max", "lambda_err_l2", "w_hat_l2", "lyapunov")

KernelFunction = Callable[[np.ndarray], np.ndarray]

# parameter slots (float and int arrays handed to the kernel)
_F_DT, _F_GAIN, _F_BAR, _F_BOUND = range(4)
_I_N0, _I_N1, _I_LOG_EVERY, _I_UPDATE_EVERY, _I_FINAL, _I_ADAPT, _I_CONTROL, _I_FIELD_PLANTS, _I_SWEEP = range(9)
_WORK_ROWS = 7  # factor, three kernel rows, u copy, w_hat, A


@ti.func
def _process_row(work: ti.template(), off, u_off, w_off, a_off, m, n, dx, quadrature: ti.template()):
    """Row m of a stored kernel (at ``work[off:]``): w_hat[m] = u[m] - int_0^{x_m} k u, then the
    adjoint share A[j] += k[m, j] w_hat[m] (times the quadrature weights).

    The weights of :func:`tisim.transforms.forward_weight` / ``adjoint_weight``, written as a plain
    inner loop plus end corrections (branch-free inner loops run about twice as fast).
    """
    # four partial sums (a fixed order, so IEEE results stay reproducible): one running sum
    # would wait on the FP-add latency at every element
    s0, s1, s2, s3 = 0.0, 0.0, 0.0, 0.0
    for q in range(m // 4):
        j = 4 * q
        s0 += work[off + j] * work[u_off + j]
        s1 += work[off + j + 1] * work[u_off + j + 1]
        s2 += work[off + j + 2] * work[u_off + j + 2]
        s3 += work[off + j + 3] * work[u_off + j + 3]
    for j in range(m - m % 4, m):
        s0 += work[off + j] * work[u_off + j]
    total = (s0 + s1) + (s2 + s3)
    if ti.static(quadrature == 1):
        if m > 0:
            total += 0.5 * (work[off + m] * work[u_off + m] - work[off] * work[u_off])
    w_m = work[u_off + m] - dx * total
    work[w_off + m] = w_m
    scale, diagonal = w_m, w_m
    if ti.static(quadrature == 1):
        if m == n - 1:
            scale, diagonal = 0.5 * w_m, 0.0
        else:
            diagonal = 0.5 * w_m
    # plain stores, not `+=`: Taichi makes `+=` on global memory atomic inside parallel loops,
    # a CAS loop per element that made this 6x slower (each plant owns its row anyway)
    for j in range(m):
        work[a_off + j] = work[a_off + j] + work[off + j] * scale
    work[a_off + m] = work[a_off + m] + work[off + m] * diagonal


#: Below this many plants the CPU backend runs the loop on one thread.
SERIAL_BELOW = 2

#: Components of a plant's lane vector at node j (the ``fd`` path's scratch): the sweep's
#: factor 1 + lambda_hat dx^2 / 2, three rolling kernel rows, u, w_hat, A, one spare.
_LANE_FACTOR, _LANE_U, _LANE_W, _LANE_A = 0, 4, 5, 6
_LANE_ROW = (1, 2, 3)  # row i sits in _LANE_ROW[i % 3]
_LANES = 8


@ti.func
def _fused_row(lanes: ti.template(), lb, lam_hat: ti.template(), b, i, dx, w_cur, diagonal_weight, last_weight,
               scheme: ti.template(), prev: ti.template(), cur: ti.template(), nxt: ti.template()):
    """One pass over row i of plant b's kernel (``lanes[lb + j]``, rows in components prev/cur/nxt):

    row i+1 of the sweep (:func:`tisim.kernel.kernel_next_row`'s recursion and
    :func:`tisim.kernel.kernel_row_ends`), the forward integral of row i+1 and the adjoint
    share of row i (``A[j] += k[i, j] w_hat[i]``), while both rows are in registers.
    Returns w_hat[i+1].

    All of a node's values sit in one 8-vector, so an iteration computes one index
    instead of seven (Taichi indexes in i32 and reloads the base pointer after every
    store; this layout ran 1.4x faster), and two columns per iteration with two partial
    sums break the chain of dependent adds (another 1.3x).  Plain stores, not ``+=``:
    inside a parallel loop Taichi makes ``+=`` on global memory atomic.
    """
    left = lanes[lb][cur]  # k[i, j-1], k[i, j] carried in registers along the row
    middle = lanes[lb + 1][cur]
    lanes[lb][nxt] = 0.0
    t0, t1 = 0.0, 0.0
    for q in range((i - 1) // 2):
        j = 2 * q + 1
        e1 = lanes[lb + j]
        e2 = lanes[lb + j + 1]
        r1 = e2[cur]
        r2 = lanes[lb + j + 2][cur]
        v1 = -e1[prev] + (left + r1) * e1[_LANE_FACTOR]
        v2 = -e2[prev] + (middle + r2) * e2[_LANE_FACTOR]
        lanes[lb + j][nxt] = v1
        lanes[lb + j + 1][nxt] = v2
        t0 += v1 * e1[_LANE_U]
        t1 += v2 * e2[_LANE_U]
        lanes[lb + j][_LANE_A] = e1[_LANE_A] + middle * w_cur
        lanes[lb + j + 1][_LANE_A] = e2[_LANE_A] + r1 * w_cur
        left = r1
        middle = r2
    if (i - 1) % 2 == 1:
        j = i - 1
        e = lanes[lb + j]
        value = -e[prev] + (left + lanes[lb + j + 1][cur]) * e[_LANE_FACTOR]
        lanes[lb + j][nxt] = value
        t0 += value * e[_LANE_U]
        lanes[lb + j][_LANE_A] = e[_LANE_A] + middle * w_cur
    on = lanes[lb + i]
    ends = kernel_row_ends(lam_hat, b, i, on[cur], lanes[lb + i - 1][cur], dx, scheme)
    lanes[lb + i][nxt] = ends[0]
    lanes[lb + i + 1][nxt] = ends[1]
    lanes[lb + i][_LANE_A] = on[_LANE_A] + diagonal_weight * on[cur] * w_cur
    u_next = lanes[lb + i + 1][_LANE_U]
    total = (t0 + t1) + ends[0] * on[_LANE_U] + last_weight * ends[1] * u_next
    w_next = u_next - dx * total
    lanes[lb + i + 1][_LANE_W] = w_next
    return w_next


def _make_loop_kernel(scheme: int, quadrature: int, stored: bool, precision: str):
    """The chunk kernel for one (scheme, quadrature, storage, precision) combination."""
    lane = ti.types.vector(_LANES, ti.f64 if precision == "f64" else ti.f32)

    @ti.func
    def evaluate(b, n, dx, u: ti.template(), lam_hat: ti.template(), work: ti.template(), lanes: ti.template(),
                 store_base, sweep_now, transforms):
        """Kernel rows for plant b (sweep or stored), and w_hat, A if ``transforms``.

        The fd path sweeps on the plant's lane vectors; the stored path reads the one flat
        ``work`` array (per-plant scratch, then the stored kernels from ``store_base``: its inner
        loops run 3x faster reading one array than two).  Either leaves w_hat, A and k(1, .) in
        ``work`` and returns the offset of k(1, .) there.
        """
        wb = b * _WORK_ROWS * n
        base = wb + n
        u_off, w_off, a_off = wb + 4 * n, wb + 5 * n, wb + 6 * n
        last = 0
        if ti.static(not stored):
            # One pass per row (_fused_row) on the plant's lane vectors: the sweep makes row i+1
            # while the forward integral of row i+1 and the adjoint share of row i accumulate.
            # The weights are those of forward_weight / adjoint_weight, edge by edge.
            lb = b * n
            for j in range(n):  # rows 0 and 1 start at zero; A accumulates from zero
                lanes[lb + j] = ti.Vector([kernel_factor(lam_hat, b, j, dx), 0.0, 0.0, 0.0, u[b, j], 0.0, 0.0, 0.0])
            diagonal_weight = 1.0 if ti.static(quadrature == 0) else 0.5  # adjoint, node m at x_m
            last_weight = 0.0 if ti.static(quadrature == 0) else 0.5  # forward, node j = m
            k11 = kernel_first_diagonal(lam_hat, b, dx)
            lanes[lb + 1][_LANE_ROW[1]] = k11
            lanes[lb][_LANE_W] = u[b, 0]  # k(0, 0) = 0: w(0) = u(0), no adjoint share
            w_cur = u[b, 1] - dx * last_weight * k11 * u[b, 1]
            lanes[lb + 1][_LANE_W] = w_cur
            i = 1
            while i < n - 1:  # i = 1 mod 3 here; the three rotations of the rows, unrolled (static components)
                for r in ti.static(range(3)):
                    if i + r < n - 1:
                        w_cur = _fused_row(lanes, lb, lam_hat, b, i + r, dx, w_cur, diagonal_weight, last_weight,
                                           scheme, _LANE_ROW[r], _LANE_ROW[(r + 1) % 3], _LANE_ROW[(r + 2) % 3])
                i += 3
            # the last row's adjoint share (x_m = 1): seed weight 1 everywhere; trapezoid 1/2, none at
            # x = 1; then w_hat, A and k(1, .) out to the flat scratch the rest of the step reads
            scale = w_cur if ti.static(quadrature == 0) else 0.5 * w_cur
            which = (n - 1) % 3
            last = base
            for j in range(n):
                e = lanes[lb + j]
                k_last = e[_LANE_ROW[0]]
                if which == 1:
                    k_last = e[_LANE_ROW[1]]
                elif which == 2:
                    k_last = e[_LANE_ROW[2]]
                adjoint = e[_LANE_A]
                if 0 < j < n - 1:
                    adjoint += k_last * scale
                if ti.static(quadrature == 0):
                    if j == n - 1:
                        adjoint += k_last * w_cur
                work[w_off + j] = e[_LANE_W]
                work[a_off + j] = adjoint
                work[last + j] = k_last
        else:
            for j in range(n):
                work[u_off + j] = u[b, j]
                work[a_off + j] = 0.0
            kb = store_base + b * n * n
            if sweep_now:
                sweep_full(lam_hat, work, store_base, b, n, dx, scheme)  # B kernels, then B factor rows
            if transforms:
                for m in range(n):
                    _process_row(work, kb + m * n, u_off, w_off, a_off, m, n, dx, quadrature)
            last = kb + (n - 1) * n
        return last

    @ti.func
    def log_state(b, entry, n, dx, gain, u: ti.template(), lam: ti.template(), lam_hat: ti.template(),
                  work: ti.template(), log_scalars: ti.template(), log_u: ti.template(), log_lam_hat: ti.template(),
                  field_plants, batch):
        wb = b * _WORK_ROWS * n
        w_off = wb + 5 * n
        u2, umax, e2, w2 = 0.0, 0.0, 0.0, 0.0
        for j in range(n):
            u2 += u[b, j] * u[b, j]
            umax = ti.max(umax, ti.abs(u[b, j]))
            e = lam[b, j] - lam_hat[b, j]
            e2 += e * e
            w2 += work[w_off + j] * work[w_off + j]
        u2 *= dx
        e2 *= dx
        w2 *= dx
        s = (entry * batch + b) * 6
        log_scalars[s + 0] = u[b, n - 1]
        log_scalars[s + 1] = ti.sqrt(u2)
        log_scalars[s + 2] = umax
        log_scalars[s + 3] = ti.sqrt(e2)
        log_scalars[s + 4] = ti.sqrt(w2)
        log_scalars[s + 5] = 0.5 * ti.log(1.0 + w2) + e2 / (2.0 * gain)
        if b < field_plants:
            o = (entry * field_plants + b) * n
            for j in range(n):
                log_u[o + j] = u[b, j]
                log_lam_hat[o + j] = lam_hat[b, j]

    @ti.func
    def advance_plant(b, n, dx, fparams: ti.template(), iparams: ti.template(), u: ti.template(),
                      lam: ti.template(), lam_hat: ti.template(), work: ti.template(), lanes: ti.template(),
                      status: ti.template(), log_scalars: ti.template(), log_u: ti.template(),
                      log_lam_hat: ti.template(), batch):
        """Plant b through the steps [n0, n1) of the chunk (and the final evaluation)."""
        dt, gain, bar, bound = fparams[_F_DT], fparams[_F_GAIN], fparams[_F_BAR], fparams[_F_BOUND]
        n0, n1, log_every = iparams[_I_N0], iparams[_I_N1], iparams[_I_LOG_EVERY]
        update_every, final = iparams[_I_UPDATE_EVERY], iparams[_I_FINAL]
        adapt, control = iparams[_I_ADAPT], iparams[_I_CONTROL]
        field_plants, sweeps = iparams[_I_FIELD_PLANTS], iparams[_I_SWEEP]
        ratio = dt / (dx * dx)
        wb = b * _WORK_ROWS * n
        w_off, a_off = wb + 5 * n, wb + 6 * n
        last_step = n1 + (1 if final != 0 else 0)
        for step in range(n0, last_step):
            if status[2 * b] == 0:
                due = step % log_every == 0
                advancing = step < n1
                sweep_now = sweeps != 0 and (step % update_every) == 0
                last = evaluate(b, n, dx, u, lam_hat, work, lanes, batch * _WORK_ROWS * n, sweep_now,
                                due or (adapt != 0 and advancing))
                if due:
                    log_state(b, step // log_every, n, dx, gain, u, lam, lam_hat, work,
                              log_scalars, log_u, log_lam_hat, field_plants, batch)
                if advancing:
                    # the divergence test's sums ride along the passes below: |lambda_hat| in the
                    # update (a non-adapting backend keeps its checked, finite lambda_hat), |u| in the control
                    peak, size = 0.0, 0.0
                    # 3. update law with projection (uses u^n, w_hat, A)
                    if adapt != 0:
                        w2 = 0.0
                        for j in range(n):
                            w2 += forward_weight(j, n - 1, quadrature) * work[w_off + j] * work[w_off + j]
                        if ti.static(quadrature == 0):
                            w2 += work[w_off + n - 1] * work[w_off + n - 1]  # the seed sums every node
                        scale = gain / (1.0 + dx * w2)
                        for j in range(n):
                            phi = scale * u[b, j] * (work[w_off + j] - dx * work[a_off + j])
                            current = lam_hat[b, j]
                            if ti.abs(current) >= bar and phi * current > 0:
                                phi = 0.0
                            updated = ti.min(ti.max(current + dt * phi, -bar), bar)
                            lam_hat[b, j] = updated
                            size += ti.abs(updated)
                    # 4. plant step, then the control law with the new interior
                    ftcs_interior(u, lam, b, n, ratio, dt)
                    u[b, 0] = 0.0
                    integral = 0.0
                    for j in range(n - 1):
                        value = u[b, j]
                        peak = ti.max(peak, ti.abs(value))
                        size += ti.abs(value)
                        if control != 0:
                            integral += forward_weight(j, n - 1, quadrature) * work[last + j] * value
                    boundary = 0.0
                    if control != 0:
                        k_end = work[last + n - 1]
                        boundary = dx * integral / (1.0 - dx * forward_weight(n - 1, n - 1, quadrature) * k_end)
                    u[b, n - 1] = boundary
                    peak = ti.max(peak, ti.abs(boundary))
                    size += ti.abs(boundary)
                    # NaN fails the equality, inf the size test
                    if not (size == size and size < 1e300) or peak > bound:
                        status[2 * b] = 1
                        status[2 * b + 1] = step + 1

    def make(serial: bool):
        @ti.kernel
        def run(u: ti.types.ndarray(ndim=2), lam: ti.types.ndarray(ndim=2), lam_hat: ti.types.ndarray(ndim=2),
                work: ti.types.ndarray(ndim=1), lanes: ti.types.ndarray(dtype=lane, ndim=1),
                fparams: ti.types.ndarray(ndim=1),
                iparams: ti.types.ndarray(ndim=1), status: ti.types.ndarray(ndim=1),
                log_scalars: ti.types.ndarray(ndim=1), log_u: ti.types.ndarray(ndim=1),
                log_lam_hat: ti.types.ndarray(ndim=1)):
            # Parallel over plants (spread outer loop), each thread running its plant through
            # every step of the chunk; or, for one plant, the same on one thread (a serialised
            # loop body runs faster than a parallel one, measured).
            batch, n = u.shape[0], u.shape[1]
            dx = 1.0 / (n - 1)
            if ti.static(serial):
                ti.loop_config(serialize=True)
                for b in range(batch):
                    advance_plant(b, n, dx, fparams, iparams, u, lam, lam_hat, work, lanes, status, log_scalars,
                                  log_u, log_lam_hat, batch)
            else:
                spread = spread_factor(batch)
                for task in range(batch * spread):
                    if task % spread == 0:
                        advance_plant(task // spread, n, dx, fparams, iparams, u, lam, lam_hat, work, lanes,
                                      status, log_scalars, log_u, log_lam_hat, batch)

        return run

    return Variants(make, SERIAL_BELOW)


_LOOP_KERNELS: dict = {}




def _loop_kernel(scheme: int, quadrature: int, stored: bool, precision: str):
    key = (scheme, quadrature, stored, precision)
    if key not in _LOOP_KERNELS:
        _LOOP_KERNELS[key] = _make_loop_kernel(scheme, quadrature, stored, precision)
    return _LOOP_KERNELS[key]


@dataclass
class LoopLogs:
    """What a run logged.  ``time`` (L,), ``scalars`` (L, B, len(SCALARS)), fields (L, Bf, N)."""

    time: np.ndarray
    scalars: np.ndarray
    u: np.ndarray
    lambda_hat: np.ndarray
    diverged: np.ndarray
    diverged_time: np.ndarray
    final_u: np.ndarray  # (B, N) state at the end of the run
    final_lambda_hat: np.ndarray  # (B, N)
    kernel_error: np.ndarray | None = None  # (L, field plants) rel. L2 of the backend's kernel vs FD, when asked

    def series(self, name: str) -> np.ndarray:
        """One logged scalar, shape (L, B)."""
        return self.scalars[:, :, SCALARS.index(name)]


def loop_memory_per_plant(nx: int, log_entries: int, *, stored: bool, field_fraction: float = 1.0,
                          itemsize: int = 8) -> int:
    """Bytes one plant needs in the loop: state (3N), scratch (7N, and 8N lanes for the fd path), a
    stored kernel (N^2 + N, if any) and its logs (6 scalars per entry, plus u and lambda_hat for
    the field plants)."""
    logs = log_entries * (len(SCALARS) + 2 * nx * field_fraction)
    return int(itemsize * (3 * nx + _WORK_ROWS * nx + (nx * nx + nx if stored else _LANES * nx) + logs))


class ClosedLoop:
    """B adaptive closed loops built once from the physics and the grid, then run.

    Args:
        grid: :class:`Grid` with dt (checked against the stability bound of ``lam``).
        lam: true reaction coefficients, (N,) or (B, N).
        lambda_hat0: initial estimates, a number, (N,) or (B, N).
        u0: initial states, a number, (N,) or (B, N).
        gain: adaptation gain (the paper's gamma), > 0.
        lambda_bar: projection bound (None: no projection, the seed's choice).
        backend: one of :data:`BACKENDS`; for "neural" pass ``kernel_function``.
        scheme, quadrature: kernel scheme and quadrature rule (see :mod:`tisim.kernel`,
            :mod:`tisim.transforms`).
        update_every: steps between kernel updates (fd and neural).
        log_every: steps between log entries.
        field_plants: how many plants (the first ones) get u and lambda_hat logged (default min(B, 64)).
        divergence_bound: max |u| above which a plant is stopped and flagged.

    Good values (the seed): ``ClosedLoop(Grid(101, dt=1e-5), chebyshev(101, 9.0), lambda_hat0=25.0,
    u0=20.0, gain=50.0, scheme="seed", quadrature="seed")`` run for 50000 steps.
    """

    def __init__(self, grid: Grid, lam, *, lambda_hat0=25.0, u0=20.0, gain: float = 50.0,
                 lambda_bar: float | None = None, backend: str = "fd", scheme: str = "second_order",
                 quadrature: str = "trapezoid", update_every: int = 1, log_every: int = 100,
                 field_plants: int | None = None, divergence_bound: float = 1e8,
                 kernel_function: KernelFunction | None = None) -> None:
        runtime = ensure_initialized()
        self._dtype = runtime.dtype
        if grid.dt is None:
            raise ValueError("the closed loop needs a Grid with dt")
        self.grid = grid
        n = grid.nx
        self.lam, _ = checks.as_profile_batch(lam, "lambda", self._dtype, nx=n)
        batch = self.lam.shape[0]
        self.lambda_hat0 = self._broadcast(lambda_hat0, "lambda_hat0", batch)
        self.u0 = self._broadcast(u0, "u0", batch)
        batch = max(batch, self.lambda_hat0.shape[0], self.u0.shape[0])
        self.lam = np.ascontiguousarray(np.broadcast_to(self.lam, (batch, n)))
        self.lambda_hat0 = np.ascontiguousarray(np.broadcast_to(self.lambda_hat0, (batch, n)))
        self.u0 = np.ascontiguousarray(np.broadcast_to(self.u0, (batch, n)))
        self.batch = batch
        grid.check_dt(lambda_min=float(self.lam.min()))
        if not (isinstance(gain, (int, float)) and math.isfinite(gain) and gain > 0):
            raise ValueError(f"gain must be a positive finite number, got {gain!r}")
        self.gain = float(gain)
        if lambda_bar is not None:
            if not (math.isfinite(lambda_bar) and lambda_bar > 0):
                raise ValueError(f"lambda_bar must be a positive finite number or None, got {lambda_bar!r}")
            if np.abs(self.lambda_hat0).max() > lambda_bar:
                raise ValueError(f"|lambda_hat0| reaches {np.abs(self.lambda_hat0).max():.4g}, above lambda_bar = {lambda_bar}")
        self.lambda_bar = None if lambda_bar is None else float(lambda_bar)
        if backend not in BACKENDS:
            raise ValueError(f"unknown kernel backend {backend!r}; expected one of {list(BACKENDS)}")
        if backend == "neural" and kernel_function is None:
            raise ValueError("backend 'neural' needs kernel_function (lambda_hat (B, N) -> kernels (B, N, N))")
        self.backend = backend
        self.kernel_function = kernel_function
        self.scheme, self.quadrature = scheme, quadrature
        self._scheme_id, self._quadrature_id = scheme_code(scheme), quadrature_code(quadrature)
        for name, value in (("update_every", update_every), ("log_every", log_every)):
            if isinstance(value, bool) or not isinstance(value, (int, np.integer)) or value < 1:
                raise ValueError(f"{name} must be an integer >= 1, got {value!r}")
        self.update_every, self.log_every = int(update_every), int(log_every)
        self.field_plants = min(batch, 64) if field_plants is None else int(field_plants)
        if not 0 <= self.field_plants <= batch:
            raise ValueError(f"field_plants must be in [0, {batch}], got {field_plants}")
        if not divergence_bound > 0:
            raise ValueError("divergence_bound must be positive")
        self.divergence_bound = float(divergence_bound)

    def _broadcast(self, value, name, batch):
        array = checks.as_real_array(value, name, self._dtype)
        if array.ndim == 0:
            return np.full((1, self.grid.nx), array, dtype=self._dtype)
        array, _ = checks.as_profile_batch(array, name, self._dtype, nx=self.grid.nx)
        if array.shape[0] not in (1, batch) and batch != 1:
            raise ValueError(f"{name} has batch {array.shape[0]}, expected 1 or {batch}")
        return array

    @property
    def stored(self) -> bool:
        """Whether a full (N, N) kernel is kept per plant (all but fd with update_every = 1)."""
        return not (self.backend == "fd" and self.update_every == 1)

    def memory_per_plant_bytes(self, steps: int) -> int:
        """State, scratch, stored kernel and logs of one plant for a run of ``steps`` steps."""
        return loop_memory_per_plant(self.grid.nx, steps // self.log_every + 1, stored=self.stored,
                                     field_fraction=self.field_plants / self.batch,
                                     itemsize=np.dtype(self._dtype).itemsize)

    def run(self, steps: int, *, progress: Callable[[int], None] | None = None,
            reference_kernels: bool = False, chunk_steps: int = 5000) -> LoopLogs:
        """Run ``steps`` steps from the initial state; returns the :class:`LoopLogs`.

        ``reference_kernels=True`` also solves the FD kernel (``scheme``) for lambda_hat at
        each log time and records the backend kernel's relative L2 error on the triangle.
        ``progress(steps_done)`` is called after every chunk.
        """
        if isinstance(steps, bool) or not isinstance(steps, (int, np.integer)) or steps < 0:
            raise ValueError(f"steps must be a non-negative integer, got {steps!r}")
        batch, n = self.batch, self.grid.nx
        dtype = self._dtype
        u = self.u0.copy()
        lam_hat = self.lambda_hat0.copy()
        scratch = batch * _WORK_ROWS * n
        # per-plant scratch, then (stored backends) the B kernels and the sweep's factor rows
        work = np.zeros(scratch + (batch * (n * n + n) if self.stored else 0), dtype=dtype)
        entries = steps // self.log_every + 1
        log_scalars = np.full(entries * batch * len(SCALARS), np.nan, dtype=dtype)
        log_u = np.full(max(entries * self.field_plants * n, 1), np.nan, dtype=dtype)
        log_lam_hat = np.full_like(log_u, np.nan)
        status = np.zeros(2 * batch, dtype=np.int32)
        adapt = self.backend in ("fd", "neural")
        bar = self.lambda_bar if self.lambda_bar is not None else np.finfo(dtype).max  # no projection
        fparams = np.array([self.grid.dt, self.gain, bar, self.divergence_bound], dtype=dtype)
        iparams = np.zeros(9, dtype=np.int32)
        iparams[_I_LOG_EVERY] = self.log_every
        iparams[_I_ADAPT] = int(adapt)
        iparams[_I_CONTROL] = int(self.backend != "open")
        iparams[_I_FIELD_PLANTS] = self.field_plants
        iparams[_I_UPDATE_EVERY] = self.update_every
        iparams[_I_SWEEP] = int(self.backend == "fd")
        kernel = _loop_kernel(self._scheme_id, self._quadrature_id, self.stored, ensure_initialized().precision)
        lanes = np.zeros((1 if self.stored else batch * n, _LANES), dtype=dtype)  # the fd path's scratch
        kernel_view = work[scratch : scratch + batch * n * n].reshape(batch, n, n) if self.stored else None
        if self.backend in ("frozen", "exact"):
            kernel_view[:] = solve_kernel(self.lambda_hat0 if self.backend == "frozen" else self.lam, self.scheme)
        if self.backend == "exact":
            lam_hat[:] = self.lam
        # chunk boundaries: the neural backend returns to Python every update_every steps
        chunk = self.update_every if self.backend == "neural" else max(1, int(chunk_steps))
        done = 0
        while True:
            end = min(steps, done + chunk)
            if self.backend == "neural":  # stopped plants get the kernel of their lambda_hat(0)
                stopped = status[0::2, None] == 1
                self._neural_kernels(np.where(stopped, self.lambda_hat0, lam_hat) if stopped.any() else lam_hat,
                                     out=kernel_view)
            iparams[_I_N0], iparams[_I_N1], iparams[_I_FINAL] = done, end, int(end == steps)
            kernel(batch, u, self.lam, lam_hat, work, lanes, fparams, iparams, status, log_scalars, log_u, log_lam_hat)
            done = end
            if progress is not None:
                progress(done)
            if done >= steps:
                break
        time = np.arange(entries) * self.log_every * self.grid.dt
        logs = LoopLogs(
            time=time,
            scalars=log_scalars.reshape(entries, batch, len(SCALARS)).astype(np.float64),
            u=log_u[: entries * self.field_plants * n].reshape(entries, self.field_plants, n),
            lambda_hat=log_lam_hat[: entries * self.field_plants * n].reshape(entries, self.field_plants, n),
            diverged=status[0::2].astype(bool),
            diverged_time=np.where(status[0::2] == 1, status[1::2] * self.grid.dt, np.nan),
            final_u=u,
            final_lambda_hat=lam_hat,
        )
        if reference_kernels:
            logs.kernel_error = self._kernel_errors(logs)
        return logs

    def _neural_kernels(self, lam_hat: np.ndarray, out: np.ndarray | None = None) -> np.ndarray:
        """The plug-in's kernels for ``lam_hat``, checked; written into ``out`` when given.

        A plug-in with an ``into(lambda_hat, out)`` method (:class:`tisim.operator.NeuralKernels`)
        writes straight into ``out``; any other callable's result is checked and copied.
        """
        writer = getattr(self.kernel_function, "into", None)
        if out is not None and writer is not None:
            writer(lam_hat, out)
            kernels = out
        else:
            kernels = np.asarray(self.kernel_function(lam_hat))
            expected = (self.batch, self.grid.nx, self.grid.nx)
            if kernels.shape != expected:
                raise ValueError(f"kernel_function returned shape {kernels.shape}, expected {expected}")
        if not np.isfinite(kernels).all():
            raise ValueError("kernel_function returned non-finite kernels")
        if out is not None and kernels is not out:
            out[:] = kernels
        return kernels

    def backend_kernels(self, lambda_hat: np.ndarray, plants: np.ndarray) -> np.ndarray:
        """The kernels (len(plants), N, N) this backend uses when the estimates of ``plants`` are ``lambda_hat``."""
        plants = np.asarray(plants)
        if self.backend == "fd":
            return solve_kernel(lambda_hat, self.scheme)
        if self.backend == "frozen":
            return solve_kernel(self.lambda_hat0[plants], self.scheme)
        if self.backend == "exact":
            return solve_kernel(self.lam[plants], self.scheme)
        if self.backend == "open":
            return np.zeros((len(plants), self.grid.nx, self.grid.nx))
        full = np.repeat(self.lambda_hat0[:1], self.batch, axis=0)  # the function takes the whole batch
        full[plants] = lambda_hat
        return self._neural_kernels(full)[plants]

    def _kernel_errors(self, logs: LoopLogs) -> np.ndarray:
        """Relative L2 error on the triangle of the backend's kernel against FD, at the log times (field plants)."""
        errors = np.full((len(logs.time), self.field_plants), np.nan)
        for entry in range(len(logs.time)):
            lam_hat = logs.lambda_hat[entry]
            ok = np.flatnonzero(np.isfinite(lam_hat).all(axis=1))
            if len(ok) and self.backend == "fd":
                errors[entry, ok] = 0.0  # the backend is the reference
            elif len(ok):
                errors[entry, ok] = triangle_rel_l2(self.backend_kernels(lam_hat[ok], ok),
                                                    solve_kernel(lam_hat[ok], self.scheme))
        return errors
