"""The backstepping transform and the adjoint integral, batched, with two quadratures.

    w(x)    = u(x) - int_0^x k(x, y) u(y) dy                   (backstepping transform)
    A[w](x) = int_x^1 k(y, x) w(y) dy                          (adjoint integral, in the update law)

Quadratures (docs/math.md, section 3):
    "seed":      int_0^{x_i} f ~ dx sum_{j < i} f_j             (left sum)
                 int_{x_i}^1 f ~ dx sum_{m >= i} f_m            (the seed's adjoint sum)
    "trapezoid": the composite trapezoid rule on both.

The weights are ``ti.func`` so that the closed loop, which builds these
integrals row by row inside its own sweep, uses exactly the same rule.
"""

import numpy as np
import taichi as ti

from . import checks
from .backend import ensure_initialized

__all__ = ["QUADRATURES", "quadrature_code", "backstepping_transform", "adjoint_integral",
           "forward_weight", "adjoint_weight"]

#: Quadrature rules: name -> compile-time code.
QUADRATURES = {"seed": 0, "trapezoid": 1}


def quadrature_code(quadrature: str) -> int:
    """The integer code of a quadrature name, or a ValueError naming the choices."""
    return checks.choose(quadrature, QUADRATURES, "quadrature")


@ti.func
def forward_weight(j, i, quadrature: ti.template()):
    """Weight (in units of dx) of node j in int_0^{x_i}, for 0 <= j <= i."""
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
    """Weight (in units of dx) of node m in int_{x_i}^1, for i <= m <= n - 1."""
    w = 1.0
    if ti.static(quadrature == 1):
        if i == n - 1:
            w = 0.0
        elif m == i or m == n - 1:
            w = 0.5
    return w


def _make_transform_kernels(quadrature: int):
    @ti.kernel
    def forward(k: ti.types.ndarray(ndim=3), u: ti.types.ndarray(ndim=2), w: ti.types.ndarray(ndim=2)):
        # Parallel over (plant, x_i); each thread sums one row.
        n = u.shape[1]
        dx = 1.0 / (n - 1)
        for b, i in ti.ndrange(u.shape[0], n):
            total = 0.0
            for j in range(i + 1):
                total += forward_weight(j, i, quadrature) * k[b, i, j] * u[b, j]
            w[b, i] = u[b, i] - dx * total

    @ti.kernel
    def adjoint(k: ti.types.ndarray(ndim=3), w: ti.types.ndarray(ndim=2), out: ti.types.ndarray(ndim=2)):
        # Parallel over (plant, x_i); each thread sums one column of the kernel.
        n = w.shape[1]
        dx = 1.0 / (n - 1)
        for b, i in ti.ndrange(w.shape[0], n):
            total = 0.0
            for m in range(i, n):
                total += adjoint_weight(m, i, n, quadrature) * k[b, m, i] * w[b, m]
            out[b, i] = dx * total

    return forward, adjoint


_KERNELS = {code: _make_transform_kernels(code) for code in QUADRATURES.values()}


def _prepare(kernel, field, field_name: str):
    runtime = ensure_initialized()
    k, k_batched = checks.as_kernel_batch(kernel, "kernel", runtime.dtype)
    f, f_batched = checks.as_profile_batch(field, field_name, runtime.dtype, nx=k.shape[1])
    if k.shape[0] != f.shape[0]:
        raise ValueError(f"kernel has batch {k.shape[0]} but {field_name} has batch {f.shape[0]}")
    return k, f, k_batched or f_batched


def backstepping_transform(kernel, u, quadrature: str = "trapezoid") -> np.ndarray:
    """``w = u - int_0^x k(x, y) u(y) dy`` for kernels (N, N) or (B, N, N) and u (N,) or (B, N)."""
    code = quadrature_code(quadrature)
    k, f, batched = _prepare(kernel, u, "u")
    w = np.empty_like(f)
    _KERNELS[code][0](k, f, w)
    return w if batched else w[0]


def adjoint_integral(kernel, w, quadrature: str = "trapezoid") -> np.ndarray:
    """``int_x^1 k(y, x) w(y) dy`` for kernels (N, N) or (B, N, N) and w (N,) or (B, N)."""
    code = quadrature_code(quadrature)
    k, f, batched = _prepare(kernel, w, "w")
    out = np.empty_like(f)
    _KERNELS[code][1](k, f, out)
    return out if batched else out[0]
