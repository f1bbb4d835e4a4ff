"""The closed loop's Taichi kernels: B plants through a chunk of steps in one launch.

One step n -> n+1 (docs/math.md, section 3; the seed's order):

1. k_hat from lambda_hat^n (the kernel backend: a fresh sweep, or a stored kernel);
2. w_hat = u^n - int_0^x k_hat u^n and the adjoint A = int_x^1 k_hat(y, x) w_hat(y) dy,
   accumulated row by row as the kernel rows appear (:func:`evaluate_lanes`, :func:`evaluate_stored`);
3. the update law with projection (:func:`update_law`):
   phi = gain u^n (w_hat - A) / (1 + ||w_hat||^2), lambda_hat^{n+1} = lambda_hat^n + dt Proj(phi);
4. interior of u^{n+1} by FTCS from u^n, u_0 = 0, then the control law (:func:`control_law`)
   U = int_0^1 k_hat(1, y) u^{n+1}(y) dy at x = 1 (with the trapezoid rule U appears on both
   sides and is solved for), plus the plant's boundary input ``inputs[b]`` when the ``inputs`` flag
   is set (a residual on top of the controller's U; with the flag clear U is untouched, bit for bit).

Projection (bound ``lambda_bar``): the update is zeroed where |lambda_hat| >= lambda_bar and
phi lambda_hat > 0, and the discrete step is clipped to [-lambda_bar, lambda_bar].

Parallelism: one thread per plant (the spread outer loop of :mod:`tisim.core.spread`), each
thread running every step of a chunk for its plant.  Memory, per plant: with the ``fd`` backend
and ``update_every = 1`` no (N, N) kernel is stored; the sweep runs on N lane 8-vectors
(factor, three rolling kernel rows, u, w_hat, A, a spare) and leaves k(1, .), w_hat and A in the
flat scratch (:data:`SCRATCH_ROWS` rows of N).  Other backends keep one (N, N) kernel per plant
after the scratch and sweep or read it there.
"""

import taichi as ti

from ..core.kernel import kernel_factor, kernel_first_diagonal, kernel_row_ends
from ..core.launch import Variants
from ..core.plant import ftcs_interior
from ..core.spread import spread_factor
from ..core.transforms import forward_weight
from .stored import _ROW_A, _ROW_K_LAST, _ROW_W, SCRATCH_ROWS, evaluate_stored, scratch_row

__all__ = ["SCALARS", "SCRATCH_ROWS", "LANES", "FLOAT_PARAMS", "INT_PARAMS", "LOOP_SERIAL_BELOW", "loop_kernel",
           "loop_memory_per_plant"]

#: Logged scalar series, in column order; the log kernel writes each by its index here.
SCALARS = ("U", "u_l2", "u_max", "lambda_err_l2", "w_hat_l2", "lyapunov")
_COL_U, _COL_U_L2, _COL_U_MAX, _COL_LAMBDA_ERR, _COL_W_HAT, _COL_LYAPUNOV = (
    SCALARS.index(name) for name in ("U", "u_l2", "u_max", "lambda_err_l2", "w_hat_l2", "lyapunov"))
_NUM_SCALARS = len(SCALARS)

#: Slots of the float and int parameter arrays handed to the kernel.
FLOAT_PARAMS = ("dt", "gain", "lambda_bar", "divergence_bound")
#: ``no_logs = 1``: nothing is logged (persistent stepping); ``inputs = 1``: inputs[b] is added to U.
#: ``perturb = 1``: the stored kernel is perturbed after every sweep (:func:`tisim.loop.stored.perturb_kernel`).
INT_PARAMS = ("n0", "n1", "log_every", "update_every", "final", "adapt", "control", "field_plants", "sweep",
              "no_logs", "inputs", "perturb")
_F_DT, _F_GAIN, _F_BAR, _F_BOUND = range(len(FLOAT_PARAMS))
(_I_N0, _I_N1, _I_LOG_EVERY, _I_UPDATE_EVERY, _I_FINAL, _I_ADAPT, _I_CONTROL, _I_FIELD_PLANTS, _I_SWEEP,
 _I_NO_LOGS, _I_INPUTS, _I_PERTURB) = range(len(INT_PARAMS))

#: Components of a plant's lane vector at node j (the ``fd`` path): the sweep's factor
#: 1 + lambda_hat dx^2 / 2, three rolling kernel rows, u, w_hat, A, one spare.
LANES = 8
_LANE_FACTOR, _LANE_U, _LANE_W, _LANE_A = 0, 4, 5, 6
_LANE_ROW = (1, 2, 3)  # row i sits in _LANE_ROW[i % 3]

#: Below this many plants the CPU backend runs the loop on one thread: a plant's chunk is long
#: (thousands of steps), so two plants already fill both cores (the kernel solve's threshold,
#: tisim.core.kernel.SOLVE_SERIAL_BELOW, is higher: one sweep is only a few microseconds).
LOOP_SERIAL_BELOW = 2


@ti.func
def lane_row(lanes: ti.template(), lb, lambda_hat: ti.template(), b, i, dx, w_cur, diagonal_weight, last_weight,
             scheme: ti.template(), prev: ti.template(), cur: ti.template(), nxt: ti.template()):
    """One pass over row i of plant b's kernel (``lanes[lb + j]``, rows in components prev/cur/nxt):

    row i+1 of the sweep (:func:`tisim.core.kernel.kernel_next_row`'s recursion and
    :func:`tisim.core.kernel.kernel_row_ends`), the forward integral of row i+1 and the adjoint
    share of row i (``A[j] += k[i, j] w_hat[i]``), while both rows are in registers.
    Returns w_hat[i+1].

    All of a node's values sit in one 8-vector, so an iteration computes one index
    instead of seven (Taichi indexes in i32 and reloads the base pointer after every
    store; this layout ran 1.4x faster), and two columns per iteration with two partial
    sums break the chain of dependent adds (another 1.3x).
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
    ends = kernel_row_ends(lambda_hat, b, i, on[cur], lanes[lb + i - 1][cur], dx, scheme)
    lanes[lb + i][nxt] = ends[0]
    lanes[lb + i + 1][nxt] = ends[1]
    lanes[lb + i][_LANE_A] = on[_LANE_A] + diagonal_weight * on[cur] * w_cur
    u_next = lanes[lb + i + 1][_LANE_U]
    total = (t0 + t1) + ends[0] * on[_LANE_U] + last_weight * ends[1] * u_next
    w_next = u_next - dx * total
    lanes[lb + i + 1][_LANE_W] = w_next
    return w_next


@ti.func
def evaluate_lanes(b, n, dx, u: ti.template(), lambda_hat: ti.template(), work: ti.template(),
                   lanes: ti.template(), scheme: ti.template(), quadrature: ti.template()):
    """The fd path: sweep plant b's kernel on its lane vectors, one pass per row (:func:`lane_row`),
    the forward integral of row i+1 and the adjoint share of row i accumulating as the rows appear
    (the weights of forward_weight / adjoint_weight, edge by edge).  Leaves k(1, .), w_hat and A in
    the flat scratch and returns the offset of k(1, .) there."""
    lb = b * n
    for j in range(n):  # rows 0 and 1 start at zero; A accumulates from zero
        lanes[lb + j] = ti.Vector([kernel_factor(lambda_hat, b, j, dx), 0.0, 0.0, 0.0, u[b, j], 0.0, 0.0, 0.0])
    diagonal_weight = 1.0 if ti.static(quadrature == 0) else 0.5  # adjoint, node m at x_m
    last_weight = 0.0 if ti.static(quadrature == 0) else 0.5  # forward, node j = m
    k11 = kernel_first_diagonal(lambda_hat, b, dx)
    lanes[lb + 1][_LANE_ROW[1]] = k11
    lanes[lb][_LANE_W] = u[b, 0]  # k(0, 0) = 0: w(0) = u(0), no adjoint share
    w_cur = u[b, 1] - dx * last_weight * k11 * u[b, 1]
    lanes[lb + 1][_LANE_W] = w_cur
    i = 1
    while i < n - 1:  # i = 1 mod 3 here; the three rotations of the rows, unrolled (static components)
        for r in ti.static(range(3)):
            if i + r < n - 1:
                w_cur = lane_row(lanes, lb, lambda_hat, b, i + r, dx, w_cur, diagonal_weight, last_weight,
                                 scheme, _LANE_ROW[r], _LANE_ROW[(r + 1) % 3], _LANE_ROW[(r + 2) % 3])
        i += 3
    # the last row's adjoint share (x_m = 1): seed weight 1 everywhere; trapezoid 1/2, none at
    # x = 1; then w_hat, A and k(1, .) out to the flat scratch the rest of the step reads
    scale = w_cur if ti.static(quadrature == 0) else 0.5 * w_cur
    which = (n - 1) % 3
    last, w_off, a_off = scratch_row(b, n, _ROW_K_LAST), scratch_row(b, n, _ROW_W), scratch_row(b, n, _ROW_A)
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
    return last


@ti.func
def update_law(b, n, dx, dt, gain, bar, u: ti.template(), lambda_hat: ti.template(), work: ti.template(),
               quadrature: ti.template()):
    """The Lyapunov update with projection, in place on plant b's lambda_hat (uses u^n, w_hat, A).

    phi = gain u (w_hat - A) / (1 + ||w_hat||^2); zeroed where |lambda_hat| >= bar pushes
    outward; the step clipped to [-bar, bar].  Returns sum |lambda_hat^{n+1}| (for the divergence test).
    """
    w_off, a_off = scratch_row(b, n, _ROW_W), scratch_row(b, n, _ROW_A)
    w2 = 0.0
    for j in range(n):
        w2 += forward_weight(j, n - 1, quadrature) * work[w_off + j] * work[w_off + j]
    if ti.static(quadrature == 0):
        w2 += work[w_off + n - 1] * work[w_off + n - 1]  # the seed sums every node
    scale = gain / (1.0 + dx * w2)
    size = 0.0
    for j in range(n):
        phi = scale * u[b, j] * (work[w_off + j] - dx * work[a_off + j])
        current = lambda_hat[b, j]
        if ti.abs(current) >= bar and phi * current > 0:
            phi = 0.0
        updated = ti.min(ti.max(current + dt * phi, -bar), bar)
        lambda_hat[b, j] = updated
        size += ti.abs(updated)
    return size


@ti.func
def control_law(b, n, dx, u: ti.template(), work: ti.template(), last, control, quadrature: ti.template(),
                with_inputs, inputs: ti.template()):
    """U = int_0^1 k(1, y) u(y) dy from the new interior (k(1, .) at ``work[last:]``), solved for U
    when the rule weights the node x = 1 itself; written to u[b, n-1].  ``control = 0``: U = 0.
    ``with_inputs``: the plant's residual ``inputs[b]`` is added to that U.

    Returns (max |u|, sum |u|) over the new state, the divergence test's sums, gathered in the same pass.
    """
    peak, size, integral = 0.0, 0.0, 0.0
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
    if with_inputs:
        boundary += inputs[b]
    u[b, n - 1] = boundary
    return ti.Vector([ti.max(peak, ti.abs(boundary)), size + ti.abs(boundary)])


@ti.func
def log_state(b, entry, n, dx, gain, u: ti.template(), lam: ti.template(), lambda_hat: ti.template(),
              work: ti.template(), log_scalars: ti.template(), log_u: ti.template(), log_lambda_hat: ti.template(),
              field_plants, batch):
    """Log entry ``entry`` of plant b: the :data:`SCALARS` columns, and its fields if it is a field plant."""
    w_off = scratch_row(b, n, _ROW_W)
    u2, umax, e2, w2 = 0.0, 0.0, 0.0, 0.0
    for j in range(n):
        u2 += u[b, j] * u[b, j]
        umax = ti.max(umax, ti.abs(u[b, j]))
        e = lam[b, j] - lambda_hat[b, j]
        e2 += e * e
        w2 += work[w_off + j] * work[w_off + j]
    u2 *= dx
    e2 *= dx
    w2 *= dx
    s = (entry * batch + b) * _NUM_SCALARS
    log_scalars[s + _COL_U] = u[b, n - 1]
    log_scalars[s + _COL_U_L2] = ti.sqrt(u2)
    log_scalars[s + _COL_U_MAX] = umax
    log_scalars[s + _COL_LAMBDA_ERR] = ti.sqrt(e2)
    log_scalars[s + _COL_W_HAT] = ti.sqrt(w2)
    log_scalars[s + _COL_LYAPUNOV] = 0.5 * ti.log(1.0 + w2) + e2 / (2.0 * gain)
    if b < field_plants:
        o = (entry * field_plants + b) * n
        for j in range(n):
            log_u[o + j] = u[b, j]
            log_lambda_hat[o + j] = lambda_hat[b, j]


def _make_loop_kernel(scheme: int, quadrature: int, stored: bool, precision: str) -> Variants:
    """The chunk kernel (serial and parallel) for one (scheme, quadrature, storage, precision)."""
    lane = ti.types.vector(LANES, ti.f64 if precision == "f64" else ti.f32)

    @ti.func
    def advance_plant(b, n, dx, fparams: ti.template(), iparams: ti.template(), u: ti.template(),
                      lam: ti.template(), lambda_hat: ti.template(), work: ti.template(), lanes: ti.template(),
                      status: ti.template(), log_scalars: ti.template(), log_u: ti.template(),
                      log_lambda_hat: ti.template(), inputs: ti.template(), batch):
        """Plant b through the steps [n0, n1) of the chunk (and the final evaluation)."""
        dt, gain, bar, bound = fparams[_F_DT], fparams[_F_GAIN], fparams[_F_BAR], fparams[_F_BOUND]
        n0, n1, log_every = iparams[_I_N0], iparams[_I_N1], iparams[_I_LOG_EVERY]
        update_every, final = iparams[_I_UPDATE_EVERY], iparams[_I_FINAL]
        adapt, control = iparams[_I_ADAPT], iparams[_I_CONTROL]
        field_plants, sweeps = iparams[_I_FIELD_PLANTS], iparams[_I_SWEEP]
        logging, with_inputs = iparams[_I_NO_LOGS] == 0, iparams[_I_INPUTS] != 0
        ratio = dt / (dx * dx)
        last_step = n1 + (1 if final != 0 else 0)
        for step in range(n0, last_step):
            if status[2 * b] == 0:
                due = logging and step % log_every == 0
                advancing = step < n1
                last = 0
                if ti.static(stored):
                    last = evaluate_stored(b, n, dx, u, lambda_hat, work, batch * SCRATCH_ROWS * n,
                                           sweeps != 0 and (step % update_every) == 0,
                                           due or (adapt != 0 and advancing), iparams[_I_PERTURB] != 0, batch,
                                           scheme, quadrature)
                else:
                    last = evaluate_lanes(b, n, dx, u, lambda_hat, work, lanes, scheme, quadrature)
                if due:
                    log_state(b, step // log_every, n, dx, gain, u, lam, lambda_hat, work,
                              log_scalars, log_u, log_lambda_hat, field_plants, batch)
                if advancing:
                    # the divergence test's sums ride along the update and control passes (a
                    # non-adapting backend keeps its checked, finite lambda_hat)
                    size = 0.0
                    if adapt != 0:
                        size = update_law(b, n, dx, dt, gain, bar, u, lambda_hat, work, quadrature)
                    ftcs_interior(u, lam, b, n, ratio, dt)
                    u[b, 0] = 0.0
                    sums = control_law(b, n, dx, u, work, last, control, quadrature, with_inputs, inputs)
                    size += sums[1]
                    if not (size == size and size < 1e300) or sums[0] > bound:  # NaN fails the equality
                        status[2 * b] = 1
                        status[2 * b + 1] = step + 1

    def make(serial: bool):
        @ti.kernel
        def run(u: ti.types.ndarray(ndim=2), lam: ti.types.ndarray(ndim=2), lambda_hat: ti.types.ndarray(ndim=2),
                work: ti.types.ndarray(ndim=1), lanes: ti.types.ndarray(dtype=lane, ndim=1),
                fparams: ti.types.ndarray(ndim=1), iparams: ti.types.ndarray(ndim=1),
                status: ti.types.ndarray(ndim=1), log_scalars: ti.types.ndarray(ndim=1),
                log_u: ti.types.ndarray(ndim=1), log_lambda_hat: ti.types.ndarray(ndim=1),
                inputs: ti.types.ndarray(ndim=1)):
            # Parallel over plants (spread outer loop), each thread running its plant through
            # every step of the chunk; or, for one plant, the same on one thread (a serialised
            # loop body runs faster than a parallel one, measured).
            batch, n = u.shape[0], u.shape[1]
            dx = 1.0 / (n - 1)
            if ti.static(serial):
                ti.loop_config(serialize=True)
                for b in range(batch):
                    advance_plant(b, n, dx, fparams, iparams, u, lam, lambda_hat, work, lanes, status,
                                  log_scalars, log_u, log_lambda_hat, inputs, batch)
            else:
                spread = spread_factor(batch)
                for task in range(batch * spread):
                    if task % spread == 0:
                        advance_plant(task // spread, n, dx, fparams, iparams, u, lam, lambda_hat, work, lanes,
                                      status, log_scalars, log_u, log_lambda_hat, inputs, batch)

        return run

    return Variants(make, LOOP_SERIAL_BELOW)


_LOOP_KERNELS: dict = {}


def loop_kernel(scheme: int, quadrature: int, stored: bool, precision: str) -> Variants:
    """The compiled chunk kernel for this combination (built once per process)."""
    key = (scheme, quadrature, stored, precision)
    if key not in _LOOP_KERNELS:
        _LOOP_KERNELS[key] = _make_loop_kernel(scheme, quadrature, stored, precision)
    return _LOOP_KERNELS[key]


def loop_memory_per_plant(nx: int, log_entries: int, *, stored: bool, field_fraction: float = 1.0,
                          itemsize: int = 8) -> int:
    """Bytes one plant needs in the loop: state (3N), scratch (SCRATCH_ROWS N, and LANES N for the fd
    path), a stored kernel (N^2 + N, if any) and its logs (the SCALARS per entry, plus u and
    lambda_hat for the field plants)."""
    logs = log_entries * (_NUM_SCALARS + 2 * nx * field_fraction)
    return int(itemsize * (3 * nx + SCRATCH_ROWS * nx + (nx * nx + nx if stored else LANES * nx) + logs))
