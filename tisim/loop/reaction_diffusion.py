"""The reaction-diffusion plant class: u_t = u_xx + lambda(x) u, u(0) = 0, U(t) at x = 1.

Its step (docs/math.md, section 3; the seed's order), inside the one step of :mod:`tisim.loop.step`:

1. the kernel pass (:mod:`tisim.loop.rd_rows`): k_hat from lambda_hat^n by the triangle sweep (or
   a stored kernel), with w_hat = u^n - int_0^x k_hat u^n and the adjoint
   A = int_x^1 k_hat(y, x) w_hat(y) dy accumulated row by row as the kernel rows appear;
2. the update law with projection (:meth:`ReactionDiffusionStep.update_law`):
   phi = gain u^n (w_hat - A) / (1 + ||w_hat||^2), lambda_hat^{n+1} = lambda_hat^n + dt Proj(phi);
3. the interior of u^{n+1} by FTCS from u^n, u_0 = 0, then the control law
   U = int_0^1 k_hat(1, y) u^{n+1}(y) dy at x = 1 (with the trapezoid rule U appears on both sides
   and is solved for), plus the boundary input where the ``inputs`` flag is set
   (:meth:`ReactionDiffusionStep.advance`).

Projection (bound ``estimate_bound``): the update is zeroed where |lambda_hat| >= bound and
phi lambda_hat > 0, and the discrete step is clipped to [-bound, bound].  A stored kernel's column
y = 0 is not read: it is the boundary condition k(x, 0) = 0 (it would only meet u(0) at t = 0:
u_0 = 0 from the first step on).
"""


import numpy as np
import taichi as ti

from ..core.kernel import SCHEMES, factor_of, launch_solve, solve_kernel
from ..core.metrics import triangle_rel_l2
from ..core.plant import ftcs_interior
from ..core.transforms import QUADRATURES, forward_weight
from .layout import node
from .passes import GAINS_ONLY
from .plain import diverged
from .plant_class import PlantClass
from .rd_rows import (
    _ADJOINT,
    _ESTIMATE,
    _FACTOR,
    _TRUE,
    _U,
    _W_HAT,
    COMPONENTS,
    evaluate_group,
    last_row_only,
)

__all__ = ["ReactionDiffusion", "ReactionDiffusionStep"]


@ti.data_oriented
class ReactionDiffusionStep:
    """The reaction-diffusion step's parts for one kernel scheme and quadrature (compile-time codes)."""

    U, ESTIMATE, TRUE = _U, _ESTIMATE, _TRUE

    def __init__(self, scheme: int, quadrature: int) -> None:
        self.scheme, self.quadrature = scheme, quadrature

    @ti.func
    def cells(self, n):
        return n * n

    @ti.func
    def stored_rows(self, n):
        return n

    @ti.func
    def row_cells(self, i, n):
        return i + 1  # the triangle j <= i

    @ti.func
    def cell_index(self, i, j, n):
        return i * n + j

    @ti.func
    def kernel_pass(self, layout: ti.template(), at, n, dx, how: ti.template(), change: ti.template()):
        """The rows (swept, stored, read, or read perturbed by ``change``) with w_hat and A; returns (the
        component holding k(1, .), w_hat(1), the update law's sum of w_hat^2; SWEEP_ONLY: max |k| there)."""
        gains, w_end, w_norm = 0, layout.vec(0.0), layout.vec(0.0)
        if ti.static(how == GAINS_ONLY):
            gains = last_row_only(layout, at, n)
        else:
            gains, w_end, w_norm = evaluate_group(layout, at, n, dx, self.scheme, self.quadrature, how, change)
        return gains, w_end, w_norm

    @ti.func
    def load_node(self, layout: ti.template(), at, j, dx, estimate):
        """The sweep's factor at node j and a zeroed A, for the first rows."""
        layout.field[node(layout, at, j), _FACTOR] = factor_of(estimate, dx)
        layout.field[node(layout, at, j), _ADJOINT] = layout.vec(0.0)

    @ti.func
    def clear_node(self, layout: ti.template(), at, j, k):
        """Lane k of node j becomes the zero plant: lambda_hat = 0, factor 1, so every value it computes is 0."""
        L = ti.static(layout.field)
        L[node(layout, at, j), _U][k] = 0.0
        L[node(layout, at, j), _ESTIMATE][k] = 0.0
        L[node(layout, at, j), _TRUE][k] = 0.0
        L[node(layout, at, j), _FACTOR][k] = 1.0

    @ti.func
    def update_law(self, layout: ti.template(), at, n, dx, params, gains, w_end, w_norm):
        """The Lyapunov update with projection, in place on the lanes' lambda_hat, in one pass with the
        last row's adjoint share (k(1, .) in component ``gains``, w_hat(1) = ``w_end``) and the next
        sweep's factors and zeroed A.  ``w_norm``: the sum of w_hat^2 from the rows.

        phi = gain u (w_hat - A) / (1 + ||w_hat||^2); zeroed where |lambda_hat| >= bound pushes
        outward; the step clipped to [-bound, bound].  Returns sum |lambda_hat^{n+1}| per plant."""
        L = ti.static(layout.field)
        quadrature = ti.static(self.quadrature)
        bar, dt = params.estimate_bound, params.dt
        w2 = w_norm
        if ti.static(quadrature == 0):
            w2 += L[node(layout, at, n - 1), _W_HAT] * L[node(layout, at, n - 1), _W_HAT]  # the seed sums every node
        scale = params.gain / (1.0 + dx * w2)
        share = w_end if ti.static(quadrature == 0) else 0.5 * w_end  # last row: seed 1; trapezoid 1/2, 0 at x = 1
        size = layout.vec(0.0)
        for j in range(n):
            adjoint = L[node(layout, at, j), _ADJOINT]
            if 0 < j < n - 1:
                adjoint += L[node(layout, at, j), gains] * share
            if ti.static(quadrature == 0):
                if j == n - 1:
                    adjoint += L[node(layout, at, j), gains] * w_end
            phi = scale * L[node(layout, at, j), _U] * (L[node(layout, at, j), _W_HAT] - dx * adjoint)
            current = L[node(layout, at, j), _ESTIMATE]
            phi = ti.select((ti.abs(current) >= bar) & (phi * current > 0), 0.0, phi)
            updated = ti.min(ti.max(current + dt * phi, -bar), bar)
            L[node(layout, at, j), _ESTIMATE] = updated
            L[node(layout, at, j), _FACTOR] = factor_of(updated, dx)
            L[node(layout, at, j), _ADJOINT] = layout.vec(0.0)
            size += ti.abs(updated)
        return size

    @ti.func
    def clear_adjoint(self, layout: ti.template(), at, n):
        """A = 0 for the next rows, where no update law ran (lambda_hat, so the factors, unchanged)."""
        for j in range(n):
            layout.field[node(layout, at, j), _ADJOINT] = layout.vec(0.0)

    @ti.func
    def advance(self, layout: ti.template(), at, n, dx, params, gains, residual):
        """The FTCS step of the interior (``u_j + dt/dx^2 (u_{j-1} - 2 u_j + u_{j+1}) + dt lambda_j u_j``),
        u_0 = 0, and the control law (U from k(1, .) in component ``gains``, plus each plant's boundary
        input ``residual`` when ``params.inputs``, written to u_{N-1}) in one pass.  ``params.control = 0``:
        U = 0 (k(1, .) is not read).  Returns (max |u|, sum |u|) per plant."""
        L = ti.static(layout.field)
        quadrature = ti.static(self.quadrature)
        dt = params.dt
        ratio = dt / (dx * dx)
        control = params.control
        left = L[node(layout, at, 0), _U]
        middle = L[node(layout, at, 1), _U]
        zero = layout.vec(0.0)
        L[node(layout, at, 0), _U] = zero
        peak, size, integral = ti.max(zero, ti.abs(zero)), zero + ti.abs(zero), zero  # node 0 of the control sums
        if control != 0:
            integral += forward_weight(0, n - 1, quadrature) * L[node(layout, at, 0), gains] * zero
        for j in range(1, n - 1):
            right = L[node(layout, at, j + 1), _U]
            value = middle + ratio * (left - 2.0 * middle + right) + dt * L[node(layout, at, j), _TRUE] * middle
            L[node(layout, at, j), _U] = value
            left = middle
            middle = right
            peak = ti.max(peak, ti.abs(value))
            size += ti.abs(value)
            if control != 0:
                integral += forward_weight(j, n - 1, quadrature) * L[node(layout, at, j), gains] * value
        boundary = layout.vec(0.0)
        if control != 0:
            k_end = L[node(layout, at, n - 1), gains]
            boundary = dx * integral / (1.0 - dx * forward_weight(n - 1, n - 1, quadrature) * k_end)
        if params.inputs != 0:
            boundary += residual
        L[node(layout, at, n - 1), _U] = boundary
        return ti.max(peak, ti.abs(boundary)), size + ti.abs(boundary)

    @ti.func
    def measures(self, layout: ti.template(), at, n, dx, gain, kernel: ti.template()):
        """The logged norms of the group: (||u||^2, max |u|, ||lambda - lambda_hat||^2, ||w_hat||^2, V)
        with V = 1/2 log(1 + ||w_hat||^2) + ||lambda - lambda_hat||^2 / (2 gain) (without a kernel,
        w_hat = u)."""
        L = ti.static(layout.field)
        u2, umax, e2, w2 = layout.vec(0.0), layout.vec(0.0), layout.vec(0.0), layout.vec(0.0)
        for j in range(n):
            u = L[node(layout, at, j), _U]
            u2 += u * u
            umax = ti.max(umax, ti.abs(u))
            e = L[node(layout, at, j), _TRUE] - L[node(layout, at, j), _ESTIMATE]
            e2 += e * e
            if ti.static(not kernel):
                w2 += u * u  # w_hat = u
            else:
                w2 += L[node(layout, at, j), _W_HAT] * L[node(layout, at, j), _W_HAT]
        u2 *= dx
        e2 *= dx
        w2 *= dx
        return u2, umax, e2, w2, 0.5 * ti.log(1.0 + w2) + e2 / (2.0 * gain)

    @ti.func
    def advance_direct(self, b, n, params, state: ti.template()):
        """Plant b without a kernel and without logs (the environment's ``controller="none"``) through the
        steps [n0, n1) on its own state: the FTCS step (:func:`tisim.core.plant.ftcs_interior`, the
        arithmetic of :meth:`advance`'s), u_0 = 0, U = the boundary input, and the stop test.
        A few steps per launch are bound by memory: no copy into the lanes and back."""
        dt = params.dt
        dx = 1.0 / (n - 1)
        ratio = dt / (dx * dx)
        residual = 0.0
        if params.inputs != 0:
            residual = state.inputs[b]
        for step in range(params.n0, params.n1):
            if state.stopped[b] == 0:
                # the stop test's max and sum |u| over j = 0 .. n - 1, in order, the interior's taken in the
                # step's own pass (|u_0| = 0 adds nothing)
                peak, size = ftcs_interior(state.u, state.coefficient, b, n, ratio, dt)
                state.u[b, 0] = 0.0
                state.u[b, n - 1] = residual
                peak = ti.max(peak, ti.abs(state.u[b, n - 1]))
                size += ti.abs(state.u[b, n - 1])
                if diverged(peak, size, params.divergence_bound):
                    state.stopped[b] = 1
                    state.stopped_at[b] = step + 1


class ReactionDiffusion(PlantClass):
    """u_t = u_xx + lambda(x) u: kernels on the triangle (N, N), the seed's and the second-order sweep."""

    name = "reaction_diffusion"
    coefficient = "lambda"
    labels = {"symbol": "λ", "estimate": "λ̂", "lyapunov": "½ log(1 + ‖ŵ‖²)"}
    schemes = SCHEMES
    quadratures = QUADRATURES
    default_scheme, default_quadrature = "second_order", "trapezoid"
    components = len(COMPONENTS)

    def kernel_shape(self, nx):
        return (nx, nx)

    def cell_mask(self, nx):
        return np.tri(nx)  # the triangle j <= i

    def step(self, scheme, quadrature):
        return _steps(scheme, quadrature)

    def solve(self, estimate, scheme):
        return solve_kernel(estimate, scheme)

    def solve_fast(self, estimate, scheme):
        return launch_solve(estimate, scheme, check=False)

    def kernel_error(self, kernels, reference):
        return triangle_rel_l2(kernels, reference)


_STEPS: dict = {}


def _steps(scheme: int, quadrature: int) -> ReactionDiffusionStep:
    """One step object per (scheme, quadrature): the compiled kernels are keyed on it."""
    key = (scheme, quadrature)
    if key not in _STEPS:
        _STEPS[key] = ReactionDiffusionStep(scheme, quadrature)
    return _STEPS[key]

