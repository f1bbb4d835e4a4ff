"""Closed forms that tests and benchmarks check the numerics against (docs/math.md, section 2).

No tuning happens here: each function is the exact solution of a problem the
solvers also solve.
"""

from __future__ import annotations

import numpy as np

__all__ = ["constant_kernel", "constant_inverse_kernel", "plant_mode_solution", "bessel_ratio"]


def bessel_ratio(z2: np.ndarray, sign: float) -> np.ndarray:
    """``I1(z)/z`` (sign = +1) or ``J1(z)/z`` (sign = -1) as a function of ``z^2``, by its power series.

    ``I1(z)/z = sum_m (z^2/4)^m / (2 m! (m+1)!)``; the J1 series alternates.  Sixty
    terms are exact to round-off for I1 up to ``z^2 = 400``; the alternating J1
    series loses digits to cancellation past ``z^2 ~ 100`` (use it for ``|c| <= 100``).
    """
    z2 = np.asarray(z2, dtype=np.float64)
    q = sign * z2 / 4.0
    term = np.full_like(z2, 0.5)
    total = term.copy()
    for m in range(1, 60):
        term = term * q / (m * (m + 1))
        total = total + term
    return total


def constant_kernel(c: float, x: np.ndarray) -> np.ndarray:
    """Exact gain kernel for constant lambda = c on the grid ``x``, shape (N, N), 0 above the diagonal.

    c > 0: ``k = -c y I1(z)/z``; c < 0: ``k = -c y J1(z)/z``; ``z = sqrt(|c| (x^2 - y^2))``.
    """
    xx, yy = np.meshgrid(x, x, indexing="ij")
    z2 = np.abs(c) * np.clip(xx**2 - yy**2, 0.0, None)
    k = -c * yy * bessel_ratio(z2, 1.0 if c >= 0 else -1.0)
    return np.where(yy <= xx, k, 0.0)


def constant_inverse_kernel(c: float, x: np.ndarray) -> np.ndarray:
    """Exact inverse kernel ``l`` for constant lambda = c: ``l`` for c equals ``-k`` for ``-c``."""
    return -constant_kernel(-c, x)


def plant_mode_solution(c: float, x: np.ndarray, t: float) -> np.ndarray:
    """``exp((c - pi^2) t) sin(pi x)``: the plant with lambda = c, u0 = sin(pi x), U = 0."""
    return np.exp((c - np.pi**2) * t) * np.sin(np.pi * np.asarray(x))
