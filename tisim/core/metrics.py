"""Error measures between kernels on the triangle 0 <= y <= x <= 1 (batch axis first).

These are the numbers every report quotes: the per-sample relative L2 error on the
triangle and the sup-norm error max |k - k_ref| (the norm Theorem 2 is stated in).
"""

from __future__ import annotations

import numpy as np

__all__ = ["triangle_rel_l2"]


def triangle_rel_l2(k: np.ndarray, k_ref: np.ndarray) -> np.ndarray:
    """Relative L2 error over the triangle j <= i: ``||k - k_ref||_T / ||k_ref||_T`` per batch entry."""
    n = k_ref.shape[-1]
    mask = np.tril(np.ones((n, n), dtype=bool))
    diff = np.where(mask, k - k_ref, 0.0)
    ref = np.where(mask, k_ref, 0.0)
    return np.sqrt((diff**2).sum(axis=(-2, -1)) / (ref**2).sum(axis=(-2, -1)))



def rel_l2(k: np.ndarray, k_ref: np.ndarray) -> np.ndarray:
    """Per-sample relative L2 error of kernels of one variable, shape (..., N) -> (...)."""
    k, k_ref = np.asarray(k, dtype=np.float64), np.asarray(k_ref, dtype=np.float64)
    num = np.sqrt(((k - k_ref) ** 2).sum(axis=-1))
    den = np.sqrt((k_ref**2).sum(axis=-1))
    return num / np.where(den > 0, den, 1.0)
