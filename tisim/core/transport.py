"""Gain kernel of the transport plant: the Volterra equation k = -beta + beta * k.

    u_t = u_x + beta(x) u(0, t),   u(1, t) = U(t)
    k(x) = -beta(x) + int_0^x beta(s) k(x - s) ds,   x in [0, 1]

(docs: /work/shared/SPEC-transport.md).  ``k[..., i]`` approximates ``k(x_i)`` on
``x_i = i dx``, ``dx = 1 / (N - 1)``.  Two rules (:data:`RULES`), both with ``k_0 = -beta_0``
and, for ``i >= 1``, the accumulator

    acc = start;  acc += beta_j * k_{i-j}  for j = 1 .. i-1 ascending

- ``first_order`` (the public codes'): ``start = 0``, ``k_i = -beta_i + dx acc``.  It leaves out
  the quadrature's j = 0 term ``beta_0 k_i`` (k_i is not yet known) and has no j = i term, so it
  is first order where ``beta(0) != 0`` (12.4% / 6.5% / 3.3% / 1.7% relative RMS error for
  beta = 3 at N = 51 / 101 / 201 / 401) and second order where ``beta(0) = 0``.
- ``trapezoid``: ``start = beta_i k_0 / 2``, ``k_i = (-beta_i + dx acc) / (1 - dx beta_0 / 2)``
  (the trapezoid rule's implicit j = 0 end moved to the left side): second order (7.8e-4 /
  1.9e-4 / 4.8e-5 / 1.2e-5 for beta = 3).  Refused where ``1 - dx beta_0 / 2 <= 0``.

The arithmetic order above is part of the contract: the ``ti.func`` building blocks
(:func:`transport_start`, :func:`transport_value`, :func:`transport_sweep`) are what the closed
loop runs in its vector lanes, and a plant gives the same bits there as here.

Parallelism: one thread per plant (the outermost loop, spread as in :mod:`tisim.core.kernel`),
each thread running its whole O(N^2) recurrence serially.
"""

import numpy as np
import taichi as ti

from ..errors import InputError, NonFiniteError, SizeError
from . import checks
from .backend import ensure_initialized
from .launch import Variants
from .resources import require_memory
from .spread import spread_factor

__all__ = ["RULES", "OUTPUT_DTYPES", "rule_code", "solve_transport_kernel", "transport_start", "transport_value",
           "transport_denominator", "transport_sweep", "trapezoid_denominators"]

#: Kernel rules: name -> compile-time code used by the Taichi functions.
RULES = {"first_order": 0, "trapezoid": 1}

#: Output dtypes a solve can write (the recurrence itself runs in the backend's precision).
OUTPUT_DTYPES = {"float64": ti.f64, "float32": ti.f32}

#: Below this many plants the CPU backend runs the recurrences on one thread (tisim.core.launch.Variants):
#: a plant at N = 101 costs a few microseconds, less than the pool's wake-up.
SOLVE_SERIAL_BELOW = 32

#: Taichi indexes an ndarray with 32-bit integers: an output must have fewer entries.
_MAX_ENTRIES = 2**31 - 1


def rule_code(rule: str) -> int:
    """The integer code of a rule name, or a one-line InputError naming the choices."""
    return checks.choose(rule, RULES, "transport kernel rule")


@ti.func
def transport_start(beta_i, k_0, rule: ti.template()):
    """The accumulator's start for k_i: 0 (first_order) or ``0.5 * beta_i * k_0`` (trapezoid).

    Numbers or ``ti.Vector`` lanes of plants (elementwise).  The first-order zero is ``beta_i * 0.0``
    so that it has ``beta_i``'s type and shape (its sign never reaches k_i: -beta_i + dx * (+-0) is
    -beta_i either way)."""
    start = beta_i * 0.0
    if ti.static(rule == 1):
        start = 0.5 * beta_i * k_0
    return start


@ti.func
def transport_denominator(dx, beta_0):
    """The trapezoid rule's ``1 - 0.5 * dx * beta_0`` (a number, or lanes of plants)."""
    return 1.0 - 0.5 * dx * beta_0


@ti.func
def transport_value(beta_i, acc, dx, beta_0, rule: ti.template()):
    """k_i from the accumulated ``acc = start + sum_{j=1}^{i-1} beta_j k_{i-j}`` (ascending j):
    ``-beta_i + dx * acc``, divided by :func:`transport_denominator` for the trapezoid rule.
    Numbers or ``ti.Vector`` lanes (elementwise)."""
    value = -beta_i + dx * acc
    if ti.static(rule == 1):
        value = value / transport_denominator(dx, beta_0)
    return value


@ti.func
def transport_sweep(beta: ti.template(), b, k: ti.template(), n, dx, rule: ti.template()):
    """Plant ``b``'s whole recurrence: ``k[b, i]`` for i = 0 .. n-1 from ``beta[b, j]``.

    ``k`` holds the values in the recurrence's precision (it reads every earlier one back)."""
    beta_0 = beta[b, 0]
    k_0 = -beta_0
    k[b, 0] = k_0
    for i in range(1, n):
        beta_i = beta[b, i]
        acc = transport_start(beta_i, k_0, rule)
        for j in range(1, i):
            acc += beta[b, j] * k[b, i - j]
        k[b, i] = transport_value(beta_i, acc, dx, beta_0, rule)


def _make_solve_kernels(rule: int, out_dtype, direct: bool) -> Variants:
    """The serial and parallel solve kernels for one rule and output dtype.

    ``direct`` (the output in the recurrence's precision): ``(beta, out)``, each plant run in the
    output itself.  Otherwise ``(beta, k, out)``: each plant run in ``k`` (the backend's precision)
    and its finished values rounded into ``out`` once.  Only arrays are arguments (n, dx and the batch
    come from the shapes): each argument costs microseconds of launch.
    """

    @ti.func
    def plant_direct(beta: ti.template(), out: ti.template(), b, n, dx):
        transport_sweep(beta, b, out, n, dx, rule)

    @ti.func
    def plant_rounded(beta: ti.template(), k: ti.template(), out: ti.template(), b, n, dx):
        transport_sweep(beta, b, k, n, dx, rule)
        for i in range(n):
            out[b, i] = ti.cast(k[b, i], out_dtype)

    def make(serial: bool):
        # Parallel over plants: the outermost loop, spread (tisim.core.spread) so that Taichi's CPU pool
        # uses every core for small batches; ``serial``: the same loop on one thread, for a handful.
        if direct:
            @ti.kernel
            def solve(beta: ti.types.ndarray(ndim=2), out: ti.types.ndarray(dtype=out_dtype, ndim=2)):
                batch, n = beta.shape[0], beta.shape[1]
                dx = 1.0 / (n - 1)
                if ti.static(serial):
                    ti.loop_config(serialize=True)
                    for b in range(batch):
                        plant_direct(beta, out, b, n, dx)
                else:
                    spread = spread_factor(batch)
                    for task in range(batch * spread):
                        if task % spread == 0:
                            plant_direct(beta, out, task // spread, n, dx)
        else:
            @ti.kernel
            def solve(beta: ti.types.ndarray(ndim=2), k: ti.types.ndarray(ndim=2),
                      out: ti.types.ndarray(dtype=out_dtype, ndim=2)):
                batch, n = beta.shape[0], beta.shape[1]
                dx = 1.0 / (n - 1)
                if ti.static(serial):
                    ti.loop_config(serialize=True)
                    for b in range(batch):
                        plant_rounded(beta, k, out, b, n, dx)
                else:
                    spread = spread_factor(batch)
                    for task in range(batch * spread):
                        if task % spread == 0:
                            plant_rounded(beta, k, out, task // spread, n, dx)

        return solve

    return Variants(make, SOLVE_SERIAL_BELOW)


_SOLVE_KERNELS: dict = {}  # (rule code, output dtype, recurrence dtype) -> Variants, made on first use


def _solve_kernels(rule: int, out_dtype: np.dtype, sweep_dtype: np.dtype) -> Variants:
    key = (rule, out_dtype, sweep_dtype)
    if key not in _SOLVE_KERNELS:
        _SOLVE_KERNELS[key] = _make_solve_kernels(rule, OUTPUT_DTYPES[out_dtype.name], direct=out_dtype == sweep_dtype)
    return _SOLVE_KERNELS[key]


def trapezoid_denominators(beta: np.ndarray) -> np.ndarray:
    """``1 - 0.5 * dx * beta[:, 0]`` per plant of (B, N) ``beta``, in ``beta``'s precision (as the kernel
    computes it)."""
    dtype = beta.dtype.type
    dx = dtype(1.0) / dtype(beta.shape[1] - 1)
    return dtype(1.0) - dtype(0.5) * dx * beta[:, 0]


def _check_denominators(beta: np.ndarray) -> None:
    """Refuse a trapezoid solve whose denominator 1 - dx beta_0 / 2 vanishes or flips sign."""
    denominators = trapezoid_denominators(beta)
    if (denominators <= 0).any():
        plant = int(np.flatnonzero(denominators <= 0)[0])
        n, beta_0 = beta.shape[1], float(beta[plant, 0])
        raise InputError(f"beta_hat(0) = {beta_0:.6g} of plant {plant} makes the trapezoid rule's denominator"
                         f" 1 - dx beta_hat(0) / 2 = {float(denominators[plant]):.3g} <= 0 on N = {n}; use more grid"
                         f" points (N >= {int(np.floor(1 + beta_0 / 2)) + 1}) or rule='first_order'")


def _check_finite(beta: np.ndarray, k: np.ndarray) -> None:
    """Refuse an overflowed recurrence (or a float32 rounding of a value beyond float32's range)."""
    finite = np.isfinite(k)
    if not finite.all():
        plant = int(np.flatnonzero(~finite.all(axis=1))[0])
        raise NonFiniteError(f"the transport gain kernel overflows for beta_hat of plant {plant} (max |beta_hat|"
                             f" {np.abs(beta[plant]).max():.3g}): the kernel grows like exp(beta x), beyond float"
                             " range here; use a smaller |beta_hat| (or float64 output)")


_NUMPY_OUTPUT_DTYPES = tuple(np.dtype(name) for name in OUTPUT_DTYPES)


def _output(out, dtype, shape: tuple, precision) -> np.dtype:
    """The output dtype: ``dtype``'s, else ``out``'s, else the backend's precision; ``out`` checked against
    ``shape`` (the result's: (N,) or (B, N)) and ``dtype``."""
    want = None
    if dtype is not None:
        try:
            want = np.dtype(dtype)
        except TypeError:
            want = None
        if want is None or want not in _NUMPY_OUTPUT_DTYPES:  # (np.dtype == None is True: None is float64)
            raise InputError(f"dtype must be one of {sorted(OUTPUT_DTYPES)}, got {dtype!r}")
    if out is None:
        return want if want is not None else np.dtype(precision)
    if not isinstance(out, np.ndarray) or out.shape != shape or not out.flags.c_contiguous or not out.flags.writeable:
        found = f"shape {out.shape}" if isinstance(out, np.ndarray) else type(out).__name__
        raise InputError(f"out must be a writeable C-contiguous numpy array of shape {shape}, got {found}")
    if out.dtype not in _NUMPY_OUTPUT_DTYPES or (want is not None and out.dtype != want):
        raise InputError(f"out has dtype {out.dtype}, expected {want if want is not None else 'float64 or float32'}")
    return out.dtype


def solve_transport_kernel(beta, rule: str = "trapezoid", *, out: np.ndarray | None = None, dtype=None) -> np.ndarray:
    """Solve the transport plant's gain-kernel equation ``k = -beta + int_0^x beta(s) k(x - s) ds``.

    Args:
        beta: beta_hat, shape (N,) or (B, N), sampled on ``x_j = j / (N - 1)``; N >= 3.
        rule: ``"trapezoid"`` (default, second order: 1.9e-4 relative RMS error at N = 101 for
            beta = 3) or ``"first_order"`` (the public codes' rule, 6.5% there, kept to reproduce
            them).  The trapezoid rule needs ``1 - dx beta(0) / 2 > 0``.
        out: an array to write into (C-contiguous, float64 or float32, the result's shape), reused
            across calls; it is returned.
        dtype: ``"float64"`` or ``"float32"`` output (default: ``out``'s, else the backend's
            precision).  The recurrence runs in the backend's precision either way; float32 output
            rounds each finished value once.

    Returns:
        ``k`` of shape (N,) or (B, N): ``k[..., i] ~ k(x_i)``.

    Good values: beta = 3 on N = 101 gives ``k[-1] = -60.270`` (the closed form -3 e^3 = -60.257).
    """
    runtime = ensure_initialized()
    code = rule_code(rule)
    beta, batched = checks.as_profile_batch(beta, "beta_hat", runtime.dtype)
    batch, n = beta.shape
    if code == RULES["trapezoid"]:
        _check_denominators(beta)
    shape = (batch, n) if batched else (n,)
    out_dtype = np.dtype(runtime.dtype) if out is None and dtype is None else _output(out, dtype, shape, runtime.dtype)
    if batch * n > _MAX_ENTRIES:
        raise SizeError(f"solving {batch} transport kernel(s) on N = {n} at once needs {batch * n:,} entries, more"
                        f" than the {_MAX_ENTRIES:,} one kernel launch can index; solve at most"
                        f" {_MAX_ENTRIES // n:,} at a time")
    direct = out_dtype == beta.dtype  # run in the output itself, else in a scratch array in beta's precision
    scratch = 0 if direct else beta.itemsize * batch * n
    require_memory(scratch + (out_dtype.itemsize * batch * n if out is None else 0),
                   f"solving {batch} transport kernel(s) on N = {n}", "solve fewer at once")
    target = np.empty((batch, n), dtype=out_dtype) if out is None else out.reshape(batch, n)
    kernels = _solve_kernels(code, out_dtype, beta.dtype)
    if direct:
        kernels(batch, beta, target)
    else:
        kernels(batch, beta, np.empty((batch, n), dtype=beta.dtype), target)
    _check_finite(beta, target)
    if out is not None:
        return out
    return target if batched else target[0]
