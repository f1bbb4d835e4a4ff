"""Closed forms that tests and benchmarks check the numerics against (docs/math.md, section 2).

No tuning happens here: each function is the exact solution of a problem the
solvers also solve.
"""

from __future__ import annotations

import numpy as np

from ..errors import InputError, NonFiniteError

#: the largest z^2 each series is exact to round-off for (see :func:`bessel_ratio`)
_I1_LIMIT, _J1_LIMIT = 2500.0, 100.0

__all__ = ["constant_kernel", "constant_inverse_kernel", "plant_mode_solution", "bessel_ratio"]


def bessel_ratio(z2: np.ndarray, sign: float) -> np.ndarray:
    """``I1(z)/z`` (sign = +1) or ``J1(z)/z`` (sign = -1) as a function of ``z^2``, by its power series.

    ``I1(z)/z = sum_m (z^2/4)^m / (2 m! (m+1)!)``; the J1 series alternates.  Sixty
    terms are exact to round-off for I1 up to ``z^2 = 2500`` (measured against scipy: relative
    error 1e-14 at 3000, 3e-8 at 5000); the alternating J1 series loses digits to cancellation
    past ``z^2 ~ 100``.  Beyond those (``c > 2500`` or ``c < -100`` in :func:`constant_kernel`)
    it is refused, never returned wrong.
    """
    z2 = np.asarray(z2, dtype=np.float64)
    limit = _I1_LIMIT if sign > 0 else _J1_LIMIT
    if z2.size and not (np.isfinite(z2).all() and z2.min() >= 0 and z2.max() <= limit):
        raise InputError(f"bessel_ratio: z^2 must be finite in [0, {limit:g}] for the {'I1' if sign > 0 else 'J1'}"
                         f" series (exact to round-off there), got max {np.nanmax(np.abs(z2)):.6g}; for"
                         " constant_kernel this is c in [-100, 2500]")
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
    """``exp((c - pi^2) t) sin(pi x)``: the plant with lambda = c, u0 = sin(pi x), U = 0 (an overflow is refused)."""
    with np.errstate(over="ignore"):
        growth = np.exp((c - np.pi**2) * np.asarray(t, dtype=np.float64))
    if not np.isfinite(growth).all():
        raise NonFiniteError(f"plant_mode_solution: exp((c - pi^2) t) overflows for c = {c}, t = {t}")
    return growth * np.sin(np.pi * np.asarray(x))
