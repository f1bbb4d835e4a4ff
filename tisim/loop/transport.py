"""The transport plant class: u_t = u_x + beta(x) u(0, t), U(t) = u(1, t) (docs/math.md, section 8).

Its step, inside the one step of :mod:`tisim.loop.step` (every integral by the class's quadrature,
``first_order``: left sums as the public codes, or ``trapezoid``; :func:`forward_weight`,
:func:`adjoint_weight`):

1. the kernel pass (:meth:`TransportStep.kernel_pass`): k_hat of beta_hat^n by the Volterra
   recurrence of :mod:`tisim.core.transport` (or a stored kernel), then
   w_hat_i = u_i - int_0^{x_i} k_hat(x_i - y) u(y) dy,
   A_i = int_{x_i}^1 e^y k_hat(y - x_i) w_hat(y) dy and int_0^1 e^y w_hat^2 dy;
2. the update law with projection (:meth:`TransportStep.update_law`):
   phi_i = gain (e^{x_i} w_hat_i - A_i) u_0 / (1 + int_0^1 e^y w_hat^2 dy),
   beta_hat^{n+1} = beta_hat^n + dt Proj(phi) (the projection of the reaction-diffusion class);
3. the plant (:meth:`TransportStep.advance`): explicit Euler and first-order upwind
   u_j^{n+1} = u_j + dt ((u_{j+1} - u_j) / dx + beta_j u_0), j = 0 .. N-2, then the control law
   U = int_0^1 k_hat(1 - y) u^{n+1}(y) dy at x = 1 (the trapezoid rule meets U itself at y = 1
   and solves for it): the discrete w_hat(1) of u^{n+1} is 0, as the target system's w(1) = 0.

Lyapunov functional (logged): V = 1/2 log(1 + int_0^1 e^x w_hat^2 dx) + ||beta - beta_hat||^2 / (2 gain).
"""

import numpy as np
import taichi as ti

from ..core.metrics import rel_l2
from ..core.transport import RULES, solve_transport_kernel, transport_start, transport_value
from .layout import cell, node
from .passes import GAINS_ONLY, LOAD, LOAD_PERTURBED, SWEEP_ONLY, SWEEP_STORE, perturbed
from .plain import diverged
from .plant_class import PlantClass

__all__ = ["Transport", "TransportStep", "COMPONENTS", "forward_weight", "adjoint_weight"]

#: Components of a node's lane vectors: the kernel k_hat(x_j), u, w_hat, the adjoint A, beta_hat,
#: beta and e^{x_j}.
COMPONENTS = ("k", "u", "w_hat", "A", "beta_hat", "beta", "exp_x")
_K, _U, _W_HAT, _ADJOINT, _ESTIMATE, _TRUE, _EXP = range(len(COMPONENTS))


@ti.func
def forward_weight(j, i, quadrature: ti.template()):
    """Weight (in units of dx) of node j in int_0^{x_i}, 0 <= j <= i: first_order the left sum j < i,
    trapezoid 1/2 at both ends."""
    w = 0.0
    if ti.static(quadrature == 0):
        if j < i:
            w = 1.0
    else:
        if i > 0:
            w = 1.0
            if j == 0 or j == i:
                w = 0.5
    return w


@ti.func
def adjoint_weight(m, i, n, quadrature: ti.template()):
    """Weight (in units of dx) of node m in int_{x_i}^1, i <= m <= n - 1: first_order the left sum
    m < n - 1, trapezoid 1/2 at both ends (0 on the empty interval i = n - 1)."""
    w = 0.0
    if ti.static(quadrature == 0):
        if m < n - 1:
            w = 1.0
    else:
        if i < n - 1:
            w = 1.0
            if m == i or m == n - 1:
                w = 0.5
    return w


@ti.data_oriented
class TransportStep:
    """The transport step's parts for one kernel rule and quadrature (compile-time codes)."""

    U, ESTIMATE, TRUE = _U, _ESTIMATE, _TRUE

    def __init__(self, rule: int, quadrature: int) -> None:
        self.rule, self.quadrature = rule, quadrature

    @ti.func
    def cells(self, n):
        return n

    @ti.func
    def stored_rows(self, n):
        return 1

    @ti.func
    def row_cells(self, i, n):
        return n

    @ti.func
    def cell_index(self, i, j, n):
        return j

    @ti.func
    def kernel_pass(self, layout: ti.template(), at, n, dx, how: ti.template(), change: ti.template()):
        """k_hat (solved, stored, read, or read perturbed by ``change`` and written back) and, but for
        ``GAINS_ONLY`` and ``SWEEP_ONLY``, the transforms; returns (the component holding k_hat, w_hat(1),
        int_0^1 e^y w_hat^2 dy; SWEEP_ONLY: max |k_hat| there)."""
        L = ti.static(layout.field)
        sup = layout.vec(0.0)
        if ti.static(how in (LOAD, GAINS_ONLY)):
            for i in range(n):
                L[node(layout, at, i), _K] = layout.kernels[cell(layout, at, n, i), 0]
        elif ti.static(how == LOAD_PERTURBED):
            for i in range(n):
                c = cell(layout, at, n, i)
                value = perturbed(layout.kernels[c, 0], layout.kernels[c, 1], change)
                layout.kernels[c, 0] = value
                L[node(layout, at, i), _K] = value
        else:
            beta_0 = L[node(layout, at, 0), _ESTIMATE]
            k_0 = -beta_0
            L[node(layout, at, 0), _K] = k_0
            for i in range(1, n):
                beta_i = L[node(layout, at, i), _ESTIMATE]
                acc = transport_start(beta_i, k_0, self.rule)
                for j in range(1, i):
                    acc += L[node(layout, at, j), _ESTIMATE] * L[node(layout, at, i - j), _K]
                L[node(layout, at, i), _K] = transport_value(beta_i, acc, dx, beta_0, self.rule)
            if ti.static(how in (SWEEP_STORE, SWEEP_ONLY)):
                for i in range(n):
                    layout.kernels[cell(layout, at, n, i), 0] = L[node(layout, at, i), _K]
                    if ti.static(how == SWEEP_ONLY):
                        sup = ti.max(sup, ti.abs(L[node(layout, at, i), _K]))
        w_end, w_norm = layout.vec(0.0), layout.vec(0.0)
        if ti.static(how not in (GAINS_ONLY, SWEEP_ONLY)):
            w_end, w_norm = self.transforms(layout, at, n, dx)
        if ti.static(how == SWEEP_ONLY):
            w_norm = sup
        return _K, w_end, w_norm

    @ti.func
    def transforms(self, layout: ti.template(), at, n, dx):
        """w_hat, the adjoint A and int_0^1 e^y w_hat^2 dy from u and k_hat in the lanes."""
        L = ti.static(layout.field)
        quadrature = ti.static(self.quadrature)
        w_norm = layout.vec(0.0)
        for i in range(n):
            total = layout.vec(0.0)
            for j in range(i + 1):
                total += forward_weight(j, i, quadrature) * L[node(layout, at, i - j), _K] * L[node(layout, at, j), _U]
            w = L[node(layout, at, i), _U] - dx * total
            L[node(layout, at, i), _W_HAT] = w
            w_norm += forward_weight(i, n - 1, quadrature) * L[node(layout, at, i), _EXP] * w * w
        for i in range(n):
            total = layout.vec(0.0)
            for m in range(i, n):
                total += adjoint_weight(m, i, n, quadrature) * L[node(layout, at, m), _EXP] * \
                    L[node(layout, at, m - i), _K] * L[node(layout, at, m), _W_HAT]
            L[node(layout, at, i), _ADJOINT] = dx * total
        return L[node(layout, at, n - 1), _W_HAT], dx * w_norm

    @ti.func
    def load_node(self, layout: ti.template(), at, j, dx, estimate):
        """e^{x_j} at node j (the update law's and the functional's weight)."""
        layout.field[node(layout, at, j), _EXP] = layout.vec(ti.exp(j * dx))

    @ti.func
    def clear_node(self, layout: ti.template(), at, j, k):
        """Lane k of node j becomes the zero plant (beta_hat = 0: its kernel and every value it computes are 0)."""
        L = ti.static(layout.field)
        L[node(layout, at, j), _U][k] = 0.0
        L[node(layout, at, j), _ESTIMATE][k] = 0.0
        L[node(layout, at, j), _TRUE][k] = 0.0

    @ti.func
    def update_law(self, layout: ti.template(), at, n, dx, params, gains, w_end, w_norm):
        """The Lyapunov update with projection, in place on the lanes' beta_hat.  Returns sum |beta_hat^{n+1}|."""
        L = ti.static(layout.field)
        bar, dt = params.estimate_bound, params.dt
        scale = params.gain * L[node(layout, at, 0), _U] / (1.0 + w_norm)
        size = layout.vec(0.0)
        for j in range(n):
            phi = scale * (L[node(layout, at, j), _EXP] * L[node(layout, at, j), _W_HAT] - L[node(layout, at, j), _ADJOINT])
            current = L[node(layout, at, j), _ESTIMATE]
            phi = ti.select((ti.abs(current) >= bar) & (phi * current > 0), 0.0, phi)
            updated = ti.min(ti.max(current + dt * phi, -bar), bar)
            L[node(layout, at, j), _ESTIMATE] = updated
            size += ti.abs(updated)
        return size

    @ti.func
    def clear_adjoint(self, layout: ti.template(), at, n):
        """Nothing carries over between kernel passes here (each pass writes w_hat and A afresh)."""

    @ti.func
    def advance(self, layout: ti.template(), at, n, dx, params, gains, residual):
        """The upwind step of u_0 .. u_{N-2} and the control law at x = 1 (plus the boundary input where
        ``params.inputs``); ``params.control = 0``: U = 0.  Returns (max |u|, sum |u|) per plant."""
        L = ti.static(layout.field)
        quadrature = ti.static(self.quadrature)
        dt = params.dt
        ratio = dt / dx
        outlet = L[node(layout, at, 0), _U]
        peak, size, integral = layout.vec(0.0), layout.vec(0.0), layout.vec(0.0)
        for j in range(n - 1):
            here = L[node(layout, at, j), _U]
            value = here + ratio * (L[node(layout, at, j + 1), _U] - here) + dt * L[node(layout, at, j), _TRUE] * outlet
            L[node(layout, at, j), _U] = value
            peak = ti.max(peak, ti.abs(value))
            size += ti.abs(value)
            if params.control != 0:
                integral += forward_weight(j, n - 1, quadrature) * L[node(layout, at, n - 1 - j), gains] * value
        boundary = layout.vec(0.0)
        if params.control != 0:
            k_0 = L[node(layout, at, 0), gains]
            boundary = dx * integral / (1.0 - dx * forward_weight(n - 1, n - 1, quadrature) * k_0)
        if params.inputs != 0:
            boundary += residual
        L[node(layout, at, n - 1), _U] = boundary
        return ti.max(peak, ti.abs(boundary)), size + ti.abs(boundary)

    @ti.func
    def measures(self, layout: ti.template(), at, n, dx, gain, kernel: ti.template()):
        """(||u||^2, max |u|, ||beta - beta_hat||^2, ||w_hat||^2, V) of the group, V = 1/2 log(1 +
        int e^x w_hat^2) + ||beta - beta_hat||^2 / (2 gain) (the integral by the class's quadrature; the
        norms, as the reaction-diffusion class's, dx sum over every node; without a kernel, w_hat = u)."""
        L = ti.static(layout.field)
        u2, umax, e2, w2, weighted = layout.vec(0.0), layout.vec(0.0), layout.vec(0.0), layout.vec(0.0), layout.vec(0.0)
        for j in range(n):
            u = L[node(layout, at, j), _U]
            u2 += u * u
            umax = ti.max(umax, ti.abs(u))
            e = L[node(layout, at, j), _TRUE] - L[node(layout, at, j), _ESTIMATE]
            e2 += e * e
            w = u
            if ti.static(kernel):
                w = L[node(layout, at, j), _W_HAT]
            w2 += w * w
            weighted += forward_weight(j, n - 1, ti.static(self.quadrature)) * ti.exp(j * dx) * w * w
        u2 *= dx
        e2 *= dx
        w2 *= dx
        weighted *= dx
        return u2, umax, e2, w2, 0.5 * ti.log(1.0 + weighted) + e2 / (2.0 * gain)

    @ti.func
    def advance_direct(self, b, n, params, state: ti.template()):
        """Plant b without a kernel and without logs through the steps [n0, n1) on its own state (the
        arithmetic of :meth:`advance`), U = the boundary input, and the stop test."""
        dt = params.dt
        dx = 1.0 / (n - 1)
        ratio = dt / dx
        residual = 0.0
        if params.inputs != 0:
            residual = state.inputs[b]
        for step in range(params.n0, params.n1):
            if state.stopped[b] == 0:
                outlet = state.u[b, 0]
                peak, size = 0.0, 0.0
                for j in range(n - 1):
                    here = state.u[b, j]
                    value = here + ratio * (state.u[b, j + 1] - here) + dt * state.coefficient[b, j] * outlet
                    state.u[b, j] = value
                    peak = ti.max(peak, ti.abs(value))
                    size += ti.abs(value)
                state.u[b, n - 1] = residual
                peak = ti.max(peak, ti.abs(residual))
                size += ti.abs(residual)
                if diverged(peak, size, params.divergence_bound):
                    state.stopped[b] = 1
                    state.stopped_at[b] = step + 1


class Transport(PlantClass):
    """u_t = u_x + beta(x) u(0, t): kernels of one variable (N,), the public codes' first-order rule and
    the trapezoid rule (:mod:`tisim.core.transport`)."""

    name = "transport"
    coefficient = "beta"
    #: (the viewer's font puts no combining hat over β)
    labels = {"symbol": "β", "estimate": "β_hat", "lyapunov": "½ log(1 + ∫ eˣ ŵ² dx)"}
    schemes = RULES
    quadratures = RULES
    default_scheme, default_quadrature = "trapezoid", "trapezoid"
    components = len(COMPONENTS)
    #: the adaptive benchmark (SPEC-transport): beta = 5 cos(3 arccos x), beta_hat(x, 0) = 1, u(x, 0) = 1,
    #: gain 2.5 and the projection |beta_hat| <= 2.5, which regulate every gamma in [2.7, 3.2] with a peak
    #: below 10 ||u(0)|| and ||u(12)|| < 1% (docs/math.md, section 8.3)
    scenario_defaults = {
        "grid": {"nx": 101, "dt": 5e-4, "t_end": 30.0},
        "plant": {"lambda": {"family": "chebyshev", "g": 3.0, "amplitude": 5.0, "offset": 0.0}, "u0": 1.0},
        "adaptation": {"gain": 2.5, "lambda_hat0": 1.0, "lambda_bar": 2.5},
        "kernel": {"scheme": "trapezoid", "quadrature": "trapezoid"},
        "output": {"log_every": 200},
    }

    def kernel_shape(self, nx):
        return (nx,)

    def step(self, scheme, quadrature):
        return _steps(scheme, quadrature)

    def solve(self, estimate, scheme):
        return solve_transport_kernel(estimate, scheme)

    def solve_fast(self, estimate, scheme):
        rule = {code: name for name, code in RULES.items()}[scheme]
        try:
            return solve_transport_kernel(estimate, rule)
        except (ArithmeticError, ValueError):
            return np.full(estimate.shape, np.nan, dtype=estimate.dtype)

    def kernel_error(self, kernels, reference):
        return rel_l2(kernels, reference)


_STEPS: dict = {}


def _steps(rule: int, quadrature: int) -> TransportStep:
    key = (rule, quadrature)
    if key not in _STEPS:
        _STEPS[key] = TransportStep(rule, quadrature)
    return _STEPS[key]
