"""Independent plain-numpy (and pure-Python) implementations of the same schemes.

They share no code with the Taichi kernels: a second copy of each scheme on purpose (the
package's one-of-each rule stops here), so that tests compare the two to round-off; the
benchmarks use them as baselines.  Slow by design; do not use them in
the loop.
"""

from __future__ import annotations

import numpy as np

__all__ = ["kernel_python_loop", "kernel_numpy", "ftcs_numpy", "transform_numpy", "adjoint_numpy"]


def kernel_python_loop(a: np.ndarray) -> np.ndarray:
    """The seed's recursion as the seed's code runs it: a Python double loop over a numpy array."""
    n = len(a)
    dx = 1.0 / (n - 1)
    k = np.zeros((n, n))
    k[1, 1] = -(a[1] + a[0]) * dx / 4
    for i in range(1, n - 1):
        k[i + 1, i + 1] = k[i, i] - dx / 4 * (a[i - 1] + a[i])
        k[i + 1, i] = k[i, i] - dx / 2 * a[i]
        for j in range(1, i):
            k[i + 1, j] = -k[i - 1, j] + (k[i, j + 1] + k[i, j - 1]) * (1 + a[j] * dx**2 / 2)
    return k


def kernel_numpy(a: np.ndarray, scheme: str = "seed") -> np.ndarray:
    """Row-vectorised numpy sweep; ``a`` (N,) or (B, N); schemes "seed" and "second_order"."""
    a = np.asarray(a, dtype=np.float64)
    single = a.ndim == 1
    a = np.atleast_2d(a)
    batch, n = a.shape
    dx = 1.0 / (n - 1)
    k = np.zeros((batch, n, n))
    k[:, 1, 1] = -(a[:, 1] + a[:, 0]) * dx / 4
    factor = 1 + a * dx**2 / 2
    for i in range(1, n - 1):
        k[:, i + 1, 1:i] = -k[:, i - 1, 1:i] + (k[:, i, 2 : i + 1] + k[:, i, 0 : i - 1]) * factor[:, 1:i]
        if scheme == "seed":
            k[:, i + 1, i] = k[:, i, i] - dx / 2 * a[:, i]
            k[:, i + 1, i + 1] = k[:, i, i] - dx / 4 * (a[:, i - 1] + a[:, i])
        elif scheme == "second_order":
            k[:, i + 1, i] = k[:, i, i - 1] - dx / 2 * a[:, i] + dx**2 / 2 * a[:, i] * k[:, i, i]
            k[:, i + 1, i + 1] = k[:, i, i] - dx / 4 * (a[:, i] + a[:, i + 1])
        else:
            raise ValueError(scheme)
    return k[0] if single else k


def ftcs_numpy(u: np.ndarray, lam: np.ndarray, dt: float, steps: int, boundary=0.0) -> np.ndarray:
    """FTCS steps of (B, N) states with a held boundary value; returns a new array."""
    u = np.array(u, dtype=np.float64)
    n = u.shape[-1]
    ratio = dt * (n - 1) ** 2
    for _ in range(steps):
        interior = u[..., 1:-1] + ratio * (u[..., :-2] - 2 * u[..., 1:-1] + u[..., 2:]) + dt * lam[..., 1:-1] * u[..., 1:-1]
        u[..., 1:-1] = interior
        u[..., 0] = 0.0
        u[..., -1] = boundary
    return u


def _forward_weights(n: int, quadrature: str) -> np.ndarray:
    """W[i, j]: weight of node j in int_0^{x_i} (units of dx)."""
    w = np.tril(np.ones((n, n)), -1) if quadrature == "seed" else np.tril(np.ones((n, n)))
    if quadrature == "trapezoid":
        w[:, 0] = 0.5
        w[np.arange(n), np.arange(n)] = 0.5
        w[0, :] = 0.0
    return w


def _adjoint_weights(n: int, quadrature: str) -> np.ndarray:
    """V[i, m]: weight of node m in int_{x_i}^1 (units of dx)."""
    v = np.triu(np.ones((n, n)))
    if quadrature == "trapezoid":
        v[:, -1] = 0.5
        v[np.arange(n), np.arange(n)] = 0.5
        v[-1, :] = 0.0
    return v


def transform_numpy(k: np.ndarray, u: np.ndarray, quadrature: str) -> np.ndarray:
    """w = u - int_0^x k(x, y) u(y) dy for (B, N, N), (B, N)."""
    n = u.shape[-1]
    return u - np.einsum("ij,bij,bj->bi", _forward_weights(n, quadrature), k, u) / (n - 1)


def adjoint_numpy(k: np.ndarray, w: np.ndarray, quadrature: str) -> np.ndarray:
    """int_x^1 k(y, x) w(y) dy for (B, N, N), (B, N)."""
    n = w.shape[-1]
    return np.einsum("im,bmi,bm->bi", _adjoint_weights(n, quadrature), k, w) / (n - 1)


def closed_loop_numpy(lam, lambda_hat0, u0, *, gain, dt, steps, scheme="seed", quadrature="seed",
                      lambda_bar=None, update_every=1, kernel_of=None):
    """The adaptive loop of docs/math.md, section 3 in plain numpy, one plant at a time; returns (u, lambda_hat).

    Written from the step order of docs/math.md, sharing nothing with the Taichi loop but the
    numpy kernel sweep above.  ``kernel_of(lambda_hat)`` replaces the FD kernel if given.
    """
    u = np.array(u0, dtype=np.float64)
    a = np.array(lambda_hat0, dtype=np.float64)
    n = u.size
    dx = 1.0 / (n - 1)
    forward = _forward_weights(n, quadrature)
    adjoint = _adjoint_weights(n, quadrature)
    norm_weights = np.ones(n) if quadrature == "seed" else forward[-1]
    k = None
    for step in range(steps):
        if step % update_every == 0:
            k = kernel_numpy(a, scheme) if kernel_of is None else kernel_of(a)
        w = u - dx * (forward * k) @ u
        integral = dx * (adjoint * k.T) @ w  # int_x^1 k(y, x) w(y) dy
        phi = gain * u * (w - integral) / (1 + dx * np.sum(norm_weights * w**2))
        if lambda_bar is not None:
            phi = np.where((np.abs(a) >= lambda_bar) & (phi * a > 0), 0.0, phi)
            a = np.clip(a + dt * phi, -lambda_bar, lambda_bar)
        else:
            a = a + dt * phi
        interior = u[1:-1] + dt / dx**2 * (u[:-2] - 2 * u[1:-1] + u[2:]) + dt * lam[1:-1] * u[1:-1]
        u[1:-1] = interior
        u[0] = 0.0
        weights = forward[-1]
        u[-1] = dx * np.sum(weights[:-1] * k[-1, :-1] * u[:-1]) / (1 - dx * weights[-1] * k[-1, -1])
    return u, a
