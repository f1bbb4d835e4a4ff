"""The closed loop's one step (Taichi functions), on groups of plants side by side in vector lanes.

One step n -> n+1 (docs/math.md, section 3; the seed's order):

1. k_hat from lambda_hat^n (the kernel source: a fresh sweep, a stored kernel, or none);
2. w_hat = u^n - int_0^x k_hat u^n and the adjoint A = int_x^1 k_hat(y, x) w_hat(y) dy,
   accumulated row by row as the kernel rows appear (:func:`group_row`);
3. the update law with projection (:func:`update_law`):
   phi = gain u^n (w_hat - A) / (1 + ||w_hat||^2), lambda_hat^{n+1} = lambda_hat^n + dt Proj(phi);
4. interior of u^{n+1} by FTCS from u^n, u_0 = 0, then the control law (:func:`control_law`)
   U = int_0^1 k_hat(1, y) u^{n+1}(y) dy at x = 1 (with the trapezoid rule U appears on both
   sides and is solved for), plus the plant's boundary input when the ``inputs`` flag is set
   (a residual on top of the controller's U; with the flag clear U is untouched, bit for bit).

Projection (bound ``lambda_bar``): the update is zeroed where |lambda_hat| >= lambda_bar and
phi lambda_hat > 0, and the discrete step is clipped to [-lambda_bar, lambda_bar].

Layout: a thread owns a *group* of plants (:class:`GroupLayout`: ``lanes`` plants per group),
and every value of the loop at a node (lambda_hat, lambda, the sweep's factor, two rolling
kernel rows, u, w_hat, A) is a ``ti.Vector`` of the group's plants side by side, so one vector
instruction advances every plant of the group.  Taichi's vector operations are elementwise
(fast_math off), so a plant gives the same bits alone or in any group, at any lane count.
Plants that are not there (padding) and plants that stop ride along as zero lanes.

* CPU: node-major, a group's nodes one after another (:func:`nd`), 8 f64 / 16 f32 lanes (one
  plant alone: 1 lane, no wasted width).
* CUDA: component-major, the groups' node j side by side, one plant per thread (lanes = 1):
  the threads of a warp read neighbouring addresses.

The compile-time variant axes (``ti.template()`` / ``ti.static``): the scheme, the quadrature,
the precision and lane count (the layout), and what the step does with the kernel
(:data:`KERNEL_MODES`): sweep it on the fly (``SWEPT``), sweep it into the stored kernel at
update steps and read it in between (``PERIODIC``), read a stored kernel (``READ``: fixed or
supplied kernels), sweep, perturb and read (``PERTURBED``), or no kernel at all (``ABSENT``:
FTCS and the boundary input only).  Reading a stored row is the sweep's own row pass with the
recursion replaced by a load (:func:`group_row`), so a stored kernel equal to the sweep's gives
the sweep's bits.  A stored kernel's column y = 0 is not read: it is the boundary condition
k(x, 0) = 0 (it would only meet u(0) at t = 0: u_0 = 0 from the first step on).
"""

import taichi as ti

from ..core.kernel import factor_of
from ..core.transforms import forward_weight
from .plain import advance_open_plant, env_outputs
from .rows import (
    _A,
    _F,
    _LAM,
    _LH,
    _R0,
    _U,
    _W,
    COMPONENTS,
    LOAD,
    SWEEP,
    SWEEP_ONLY,
    SWEEP_STORE,
    GroupLayout,
    evaluate_group,
    kd,
    last_row_only,
    nd,
    perturb_group,
)

__all__ = ["SCALARS", "FLOAT_PARAMS", "INT_PARAMS", "KERNEL_MODES", "SWEPT", "PERIODIC", "READ", "PERTURBED",
           "ABSENT", "COMPONENTS", "GroupLayout", "advance_group"]

#: Logged scalar series, in column order; the log functions write each by its index here.
SCALARS = ("U", "u_l2", "u_max", "lambda_err_l2", "w_hat_l2", "lyapunov")
_NS = len(SCALARS)
_COL = {name: SCALARS.index(name) for name in SCALARS}

#: Slots of the float and int parameter arrays handed to the chunk kernel.
FLOAT_PARAMS = ("dt", "gain", "lambda_bar", "divergence_bound")
#: ``no_logs = 1``: nothing is logged (persistent stepping); ``inputs = 1``: inputs[b] is added to U.
INT_PARAMS = ("n0", "n1", "log_every", "update_every", "final", "adapt", "control", "field_plants", "no_logs",
              "inputs")
_FP = {name: FLOAT_PARAMS.index(name) for name in FLOAT_PARAMS}
_IP = {name: INT_PARAMS.index(name) for name in INT_PARAMS}

#: What the step does with the kernel, chosen at compile time (see the module docstring).
KERNEL_MODES = ("swept", "periodic", "read", "perturbed", "absent")
SWEPT, PERIODIC, READ, PERTURBED, ABSENT = range(len(KERNEL_MODES))
_STORED = (PERIODIC, READ, PERTURBED)

#: Without a kernel, chunks shorter than this run on the state itself, not in the lanes (measured at
#: B = 4096, N = 101: one step in the lanes costs about 3x the plant-by-plant step in copies; from
#: about 8 steps on, the vector FTCS step wins).
DIRECT_STEPS_BELOW = 8

@ti.func
def update_law(lay: ti.template(), p, n, dx, dt, gain, bar, last, w_last, w2, quadrature: ti.template()):
    """The Lyapunov update with projection, in place on the lanes' lambda_hat, in one pass with the
    last row's adjoint share (k(1, .) in component ``last``, w_hat(1) = ``w_last``) and the next
    sweep's factors and zeroed A.  ``w2``: the sum of w_hat^2 from the rows.

    phi = gain u (w_hat - A) / (1 + ||w_hat||^2); zeroed where |lambda_hat| >= bar pushes
    outward; the step clipped to [-bar, bar].  Returns sum |lambda_hat^{n+1}| per plant."""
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
    """A = 0 for the next rows, where no update law ran (lambda_hat, so the factors, unchanged)."""
    for j in range(n):
        lay.field[nd(lay, p, j), _A] = lay.vec(0.0)


@ti.func
def control_law(lay: ti.template(), p, n, dx, ratio, dt, last, control, with_inputs, residual,
                quadrature: ti.template()):
    """The FTCS step of the interior (``u_j + dt/dx^2 (u_{j-1} - 2 u_j + u_{j+1}) + dt lambda_j u_j``),
    u_0 = 0, and the control law (U from k(1, .) in component ``last``, plus each plant's boundary
    input ``residual`` when ``with_inputs``, written to u_{N-1}) in one pass.  ``control = 0``:
    U = 0 (k(1, .) is not read).  Returns (max |u|, sum |u|) per plant."""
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
              log_u: ti.template(), log_lambda_hat: ti.template(), field_plants, batch, mode: ti.template()):
    """Log entry ``entry`` of the group's running plants: the :data:`SCALARS` columns, and their
    fields for the field plants (without a kernel, w_hat = u)."""
    L = ti.static(lay.field)
    u2, umax, e2, w2 = lay.vec(0.0), lay.vec(0.0), lay.vec(0.0), lay.vec(0.0)
    for j in range(n):
        u = L[nd(lay, p, j), _U]
        u2 += u * u
        umax = ti.max(umax, ti.abs(u))
        e = L[nd(lay, p, j), _LAM] - L[nd(lay, p, j), _LH]
        e2 += e * e
        if ti.static(mode == ABSENT):
            w2 += u * u  # w_hat = u
        else:
            w2 += L[nd(lay, p, j), _W] * L[nd(lay, p, j), _W]
    u2 *= dx
    e2 *= dx
    w2 *= dx
    boundary = L[nd(lay, p, n - 1), _U]
    fields = 0
    for k in ti.static(range(lay.lanes)):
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
            for k in ti.static(range(lay.lanes)):
                b = g * lay.lanes + k
                if b < field_plants:
                    if status[2 * b] == 0:
                        o = (entry * field_plants + b) * n
                        log_u[o + j] = u[k]
                        log_lambda_hat[o + j] = lambda_hat[k]


@ti.func
def load_group(lay: ti.template(), p, g, n, dx, u: ti.template(), lam: ti.template(), lambda_hat: ti.template(),
               kernels: ti.template(), phi: ti.template(), status: ti.template(), batch, logging, mode: ti.template()):
    """The group's running plants into the lanes (absent and stopped ones as zeros), with the first
    rows' factors and zeroed A, and (stored modes) their kernels' triangles (and a perturbed loop's
    phi); returns how many run.  Without a kernel only u and lambda are loaded (and lambda_hat for
    the logs): a launch of a few steps is bound by these copies."""
    L = ti.static(lay.field)
    alive = 0
    for k in ti.static(range(lay.lanes)):
        b = g * lay.lanes + k
        if b < batch:
            if status[2 * b] == 0:
                alive += 1
    estimate = ti.static(mode != ABSENT) or logging
    for j in range(n):
        vu, vlam, vlh = lay.vec(0.0), lay.vec(0.0), lay.vec(0.0)
        for k in ti.static(range(lay.lanes)):
            b = g * lay.lanes + k
            if b < batch:
                if status[2 * b] == 0:
                    vu[k] = u[b, j]
                    vlam[k] = lam[b, j]
                    if estimate:
                        vlh[k] = lambda_hat[b, j]
        L[nd(lay, p, j), _U] = vu
        L[nd(lay, p, j), _LAM] = vlam
        if estimate:
            L[nd(lay, p, j), _LH] = vlh
        if ti.static(mode != ABSENT):  # no rows: no factors, no adjoint
            L[nd(lay, p, j), _F] = factor_of(vlh, dx)
            L[nd(lay, p, j), _A] = lay.vec(0.0)
    if ti.static(mode in _STORED):
        for i in range(n):
            for j in range(i + 1):
                vk, vphi = lay.vec(0.0), lay.vec(0.0)
                for k in ti.static(range(lay.lanes)):
                    b = g * lay.lanes + k
                    if b < batch:
                        if status[2 * b] == 0:
                            vk[k] = kernels[b, i, j]
                            if ti.static(mode == PERTURBED):
                                vphi[k] = phi[b, i, j]
                lay.kernels[kd(lay, p, n, i, j), 0] = vk
                if ti.static(mode == PERTURBED):
                    lay.kernels[kd(lay, p, n, i, j), 1] = vphi
    return alive


@ti.func
def store_plant(lay: ti.template(), p, k, b, n, u: ti.template(), lambda_hat: ti.template(), kernels: ti.template(),
                clear, mode: ti.template()):
    """Plant b (lane k) back to ``u``, ``lambda_hat`` and (where the step rewrites the stored kernel)
    ``kernels``; ``clear``: its lanes become zeros (it stopped)."""
    L = ti.static(lay.field)
    for j in range(n):
        u[b, j] = L[nd(lay, p, j), _U][k]
        if ti.static(mode != ABSENT):  # an open loop does not adapt
            lambda_hat[b, j] = L[nd(lay, p, j), _LH][k]
        if clear:  # a zero plant: lambda_hat = 0, factor 1, so every value it computes is 0
            L[nd(lay, p, j), _U][k] = 0.0
            L[nd(lay, p, j), _LH][k] = 0.0
            L[nd(lay, p, j), _LAM][k] = 0.0
            L[nd(lay, p, j), _F][k] = 1.0
    if ti.static(mode in (PERIODIC, PERTURBED)):
        for i in range(n):
            for j in range(i + 1):
                kernels[b, i, j] = lay.kernels[kd(lay, p, n, i, j), 0][k]
                if clear:
                    lay.kernels[kd(lay, p, n, i, j), 0][k] = 0.0


@ti.func
def kernel_rows(lay: ti.template(), p, n, dx, step, every, transforms, eps, relative, scheme: ti.template(),
                quadrature: ti.template(), mode: ti.template()):
    """Step 1-2 for the kernel ``mode``: the rows (swept, stored, perturbed or read) with w_hat and A
    where ``transforms`` (or wherever the mode computes them anyway).  Returns what
    :func:`evaluate_group` returns (a fixed kernel without transforms: k(1, .) alone)."""
    last, w_last, w2 = _R0, lay.vec(0.0), lay.vec(0.0)
    if ti.static(mode == SWEPT):
        last, w_last, w2 = evaluate_group(lay, p, n, dx, scheme, quadrature, SWEEP)
    elif ti.static(mode == PERIODIC):
        if step % every == 0:
            last, w_last, w2 = evaluate_group(lay, p, n, dx, scheme, quadrature, SWEEP_STORE)
        else:
            last, w_last, w2 = evaluate_group(lay, p, n, dx, scheme, quadrature, LOAD)
    elif ti.static(mode == PERTURBED):
        if step % every == 0:
            evaluate_group(lay, p, n, dx, scheme, quadrature, SWEEP_ONLY)
            perturb_group(lay, p, n, eps, relative)
        last, w_last, w2 = evaluate_group(lay, p, n, dx, scheme, quadrature, LOAD)
    elif ti.static(mode == READ):
        if transforms:
            last, w_last, w2 = evaluate_group(lay, p, n, dx, scheme, quadrature, LOAD)
        else:
            last = last_row_only(lay, p, n)
    return last, w_last, w2


@ti.func
def advance_lanes(lay: ti.template(), g, n, dx, fparams: ti.template(), iparams: ti.template(), u: ti.template(),
                  lam: ti.template(), lambda_hat: ti.template(), kernels: ti.template(), phi: ti.template(),
                  perturb: ti.template(), status: ti.template(), log_scalars: ti.template(),
                  log_u: ti.template(), log_lambda_hat: ti.template(), inputs: ti.template(), batch, groups,
                  scheme: ti.template(), quadrature: ti.template(), mode: ti.template()):
    """Group g through the steps [n0, n1) of the chunk (and the final evaluation) in the lanes, each
    plant's stop test (a non-finite or too large state) lane by lane: a stopping plant's state (and
    kernel) is copied out at once and its lanes zeroed."""
    dt, gain, bar, bound = fparams[_FP["dt"]], fparams[_FP["gain"]], fparams[_FP["lambda_bar"]], \
        fparams[_FP["divergence_bound"]]
    n0, n1, log_every, final = iparams[_IP["n0"]], iparams[_IP["n1"]], iparams[_IP["log_every"]], iparams[_IP["final"]]
    adapt, control, field_plants = iparams[_IP["adapt"]], iparams[_IP["control"]], iparams[_IP["field_plants"]]
    every = iparams[_IP["update_every"]]
    logging, with_inputs = iparams[_IP["no_logs"]] == 0, iparams[_IP["inputs"]] != 0
    ratio = dt / (dx * dx)
    p = ti.Vector([g * n, groups, g])
    alive = load_group(lay, p, g, n, dx, u, lam, lambda_hat, kernels, phi, status, batch, logging, mode)
    residual, eps, relative = lay.vec(0.0), lay.vec(0.0), lay.vec(0.0)  # per lane; stopped and absent: 0
    for k in ti.static(range(lay.lanes)):
        b = g * lay.lanes + k
        if b < batch:
            if status[2 * b] == 0:
                if with_inputs:
                    residual[k] = inputs[b]
                if ti.static(mode == PERTURBED):
                    eps[k] = perturb[b, 0]
                    relative[k] = perturb[b, 1]
    last_step = n1 + (1 if final != 0 else 0)
    for step in range(n0, last_step):
        if alive > 0:
            due = logging and step % log_every == 0
            advancing = step < n1
            last, w_last, w2 = _R0, lay.vec(0.0), lay.vec(0.0)
            if ti.static(mode != ABSENT):
                last, w_last, w2 = kernel_rows(lay, p, n, dx, step, every, due or (adapt != 0 and advancing), eps,
                                               relative, scheme, quadrature, mode)
            if due:
                log_state(lay, p, g, step // log_every, n, dx, gain, status, log_scalars, log_u, log_lambda_hat,
                          field_plants, batch, mode)
            if advancing:
                size = lay.vec(0.0)
                if ti.static(mode == ABSENT):
                    pass  # no rows ran: nothing to update or clear (an open loop does not adapt)
                elif adapt != 0:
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
                                store_plant(lay, p, k, b, n, u, lambda_hat, kernels, True, mode)
                                residual[k] = 0.0
                                alive -= 1
    for k in range(lay.lanes):
        b = g * lay.lanes + k
        if b < batch:
            if status[2 * b] == 0:
                store_plant(lay, p, k, b, n, u, lambda_hat, kernels, False, mode)


@ti.func
def advance_group(lay: ti.template(), g, n, dx, fparams: ti.template(), iparams: ti.template(), u: ti.template(),
                  lam: ti.template(), lambda_hat: ti.template(), kernels: ti.template(), phi: ti.template(),
                  perturb: ti.template(), status: ti.template(), log_scalars: ti.template(),
                  log_u: ti.template(), log_lambda_hat: ti.template(), inputs: ti.template(), outputs: ti.template(),
                  batch, groups, scheme: ti.template(), quadrature: ti.template(), mode: ti.template()):
    """Group g through a chunk: in the lanes (:func:`advance_lanes`), or, without a kernel and without
    logs for fewer than :data:`DIRECT_STEPS_BELOW` steps, plant by plant on the state itself
    (:func:`advance_open_plant`: the same bits).  With ``lay.outputs``
    (the environment), each plant's observation, reward and stopped flag are then written
    (:func:`env_outputs`; ``outputs`` = obs, reward, done, sensors, env_params)."""
    direct = False
    if ti.static(mode == ABSENT):  # a short chunk costs more in copies to the lanes and back than in steps
        direct = iparams[_IP["no_logs"]] != 0 and iparams[_IP["n1"]] - iparams[_IP["n0"]] < DIRECT_STEPS_BELOW
    if direct:
        dt, bound = fparams[_FP["dt"]], fparams[_FP["divergence_bound"]]
        for k in range(lay.lanes):
            b = g * lay.lanes + k
            if b < batch:
                advance_open_plant(b, n, dt, dt / (dx * dx), bound, iparams[_IP["n0"]], iparams[_IP["n1"]], u, lam,
                                   status, inputs, iparams[_IP["inputs"]] != 0)
    else:
        advance_lanes(lay, g, n, dx, fparams, iparams, u, lam, lambda_hat, kernels, phi, perturb, status, log_scalars,
                      log_u, log_lambda_hat, inputs, batch, groups, scheme, quadrature, mode)
    if ti.static(lay.outputs):  # the environment's observation, reward and flag, from the stored state
        for k in range(lay.lanes):
            b = g * lay.lanes + k
            if b < batch:
                env_outputs(b, n, dx, u, status, outputs[0], outputs[1], outputs[2], outputs[3], outputs[4])
