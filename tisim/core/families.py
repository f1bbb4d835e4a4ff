"""Families of reaction coefficients lambda(x) on the grid.

Every function returns an array of shape (B, N) (or (N,) for a single scalar
parameter), float64, sampled on ``x_j = j / (N - 1)``.  Randomness is always a
``numpy.random.Generator`` passed in by the caller.
"""

from __future__ import annotations

import numpy as np

__all__ = ["chebyshev", "constant", "uniform", "random_smooth"]


def _x(nx: int) -> np.ndarray:
    if nx < 3:
        raise ValueError(f"nx must be >= 3, got {nx}")
    return np.linspace(0.0, 1.0, nx)


def chebyshev(nx: int, g, *, amplitude: float = 25.0, offset: float = 25.0) -> np.ndarray:
    """``amplitude * cos(g * arccos x) + offset``: the seed's family (g = 9 tests, amplitude = offset = 25).

    ``g`` a number gives shape (N,); an array of shape (B,) gives (B, N).
    """
    g = np.asarray(g, dtype=np.float64)
    if not np.isfinite(g).all():
        raise ValueError("chebyshev: g must be finite")
    x = _x(nx)
    return amplitude * np.cos(g[..., None] * np.arccos(x)) + offset


def constant(nx: int, c) -> np.ndarray:
    """lambda(x) = c: shape (N,) for a number, (B, N) for an array of shape (B,)."""
    c = np.asarray(c, dtype=np.float64)
    if not np.isfinite(c).all():
        raise ValueError("constant: c must be finite")
    return np.broadcast_to(c[..., None], c.shape + (nx,)).copy()


def uniform(rng: np.random.Generator, low: float, high: float, count: int) -> np.ndarray:
    """``count`` draws from U(low, high) with the caller's generator (e.g. g for :func:`chebyshev`)."""
    if not isinstance(rng, np.random.Generator):
        raise ValueError("pass a seeded numpy.random.Generator, e.g. np.random.default_rng(7)")
    if not (np.isfinite(low) and np.isfinite(high) and low <= high):
        raise ValueError(f"need finite low <= high, got [{low}, {high}]")
    return rng.uniform(low, high, size=int(count))


def random_smooth(rng: np.random.Generator, nx: int, count: int, *, modes: int = 8, bound: float = 50.0,
                  mean: float = 25.0, decay: float = 1.5) -> np.ndarray:
    """Random smooth lambda: ``mean + s(x)`` with ``s`` a random Chebyshev series in ``2x - 1``.

    Coefficients ``c_m ~ N(0, 1) (m + 1)^-decay`` for m = 0..modes-1; the series is centred
    and rescaled so its largest deviation from ``mean`` is ``U(0.2, 1) * (bound - |mean|)``,
    hence ``max |lambda| <= bound``.  Smooth (a polynomial of degree modes - 1) and bounded,
    for training operators on plants beyond the seed's family.  Shape (count, N).
    """
    if not isinstance(rng, np.random.Generator):
        raise ValueError("pass a seeded numpy.random.Generator, e.g. np.random.default_rng(7)")
    if bound <= abs(mean):
        raise ValueError(f"bound ({bound}) must exceed |mean| ({abs(mean)})")
    x = _x(nx)
    t = 2.0 * x - 1.0
    basis = np.cos(np.arange(modes)[:, None] * np.arccos(t)[None, :])  # (modes, N)
    coeffs = rng.normal(size=(int(count), modes)) * (np.arange(modes) + 1.0) ** (-decay)
    series = coeffs @ basis
    series -= series.mean(axis=1, keepdims=True)
    peak = np.abs(series).max(axis=1, keepdims=True)
    peak[peak == 0] = 1.0
    scale = rng.uniform(0.2, 1.0, size=(int(count), 1)) * (bound - abs(mean))
    return mean + series / peak * scale
