"""Gain-kernel solver: the triangle sweep for k_xx - k_yy = lambda_hat(y) k.

    k_xx - k_yy = lambda_hat(y) k   on 0 <= y <= x <= 1
    k(x, 0) = 0,   k(x, x) = -1/2 int_0^x lambda_hat(s) ds

``k[..., i, j]`` approximates ``k(x_i, y_j)`` for ``j <= i`` (zero above the
diagonal).  Row ``i + 1`` depends on rows ``i`` and ``i - 1`` only: the solver's rolling
buffer (:func:`solve_kernel_boundary`, :func:`~tisim.core.sweep.sweep_rolling`) keeps those two
and the row being written, three rows; the closed loop keeps two, writing row ``i + 1`` over row
``i - 1`` in place (:mod:`tisim.loop.rd_rows`).

Parallelism: one thread per plant (the outermost loop, over the batch), each
thread sweeping its whole triangle serially.  Per-row parallel launches would be
launch-bound (a launch costs 10-35 us, a whole N = 101 sweep about 5 us).

The building blocks (:func:`kernel_first_rows`, :func:`kernel_next_row`, the formula
helpers) are ``ti.func`` in :mod:`tisim.core.sweep`, imported here under the same names;
the closed loop's row pass (:mod:`tisim.loop.rd_rows`, two rows in vector lanes) reuses the
formula helpers (the first diagonal, the row ends), so both give the same values.
"""



import numpy as np
import taichi as ti

from ..errors import InputError, NonFiniteError, SizeError
from . import checks
from .backend import ensure_initialized
from .launch import Variants
from .options import as_flag
from .resources import require_memory
from .spread import spread_factor
from .sweep import (
    emit_row,
    factor_of,
    first_diagonal_of,
    kernel_factor,
    kernel_factors,
    kernel_first_diagonal,
    kernel_first_rows,
    kernel_next_row,
    kernel_row_ends,
    next_row_into,
    row_end_below,
    row_end_diagonal,
    row_offset,
    sweep_full,
    sweep_rolling,
    zero_above,
)

__all__ = ["SCHEMES", "solve_kernel", "solve_kernel_boundary", "sweep_rolling", "sweep_full", "kernel_first_rows",
           "kernel_first_diagonal", "kernel_factor", "kernel_factors", "kernel_next_row", "kernel_row_ends",
           "factor_of", "first_diagonal_of", "row_end_below", "row_end_diagonal", "scheme_code", "OUTPUT_DTYPES"]

#: Kernel schemes: name -> compile-time code used by the Taichi functions.
SCHEMES = {"seed": 0, "second_order": 1}


def scheme_code(scheme: str) -> int:
    """The integer code of a scheme name, or a ValueError naming the choices."""
    return checks.choose(scheme, SCHEMES, "kernel scheme")


#: Below this many plants the CPU backend sweeps on one thread (see tisim.core.launch.Variants).
SOLVE_SERIAL_BELOW = 32

#: Output dtypes a solve can write (the sweep itself runs in the backend's precision).
OUTPUT_DTYPES = {"float64": ti.f64, "float32": ti.f32}


def _make_solve_kernels(scheme: int, triangle: bool, out_dtype, direct: bool, zeros: bool):
    """The serial and parallel solve kernels for one scheme, output layout and output dtype.

    ``direct`` (the output in the sweep's precision): each plant is swept in the output itself,
    row i + 1 from rows i and i - 1 (still in cache), the factors parked in the last row's slots
    (row N - 1 reads factor j just before it overwrites it): the kernel takes two arrays,
    ``(lambda_hat, out)``.  Otherwise (a narrower output) each plant is swept on a rolling buffer
    (its factors and three rows, 4 N values) and every finished row is rounded into the output:
    ``(lambda_hat, rows, out)``.  Either way the output is written once, in order.  Only arrays
    are arguments (n, dx and the batch come from the shapes, the rest from the closure): each
    costs microseconds of launch.
    """

    @ti.func
    def direct_plant(lambda_hat: ti.template(), out: ti.template(), b, n, dx):
        out_base = b * (n * (n + 1) // 2 if ti.static(triangle) else n * n)
        f_off = out_base + row_offset(n - 1, n, triangle)  # the factors, in the last row until it is swept
        kernel_factors(lambda_hat, b, out, f_off, n, dx)
        kernel_first_rows(lambda_hat, b, out, out_base, out_base + row_offset(1, n, triangle), dx)
        zero_above(out, out_base, 0, n, zeros, out_dtype)
        zero_above(out, out_base + row_offset(1, n, triangle), 1, n, zeros, out_dtype)
        for i in range(1, n - 1):
            following = out_base + row_offset(i + 1, n, triangle)
            next_row_into(lambda_hat, b, out, f_off, out, out_base + row_offset(i - 1, n, triangle),
                      out_base + row_offset(i, n, triangle), following, i, dx, scheme)
            zero_above(out, following, i + 1, n, zeros, out_dtype)

    @ti.func
    def rolling_plant(lambda_hat: ti.template(), rows: ti.template(), out: ti.template(), b, n, dx):
        out_base = b * (n * (n + 1) // 2 if ti.static(triangle) else n * n)
        f_off = b * 4 * n
        base = f_off + n
        kernel_factors(lambda_hat, b, rows, f_off, n, dx)
        kernel_first_rows(lambda_hat, b, rows, base, base + n, dx)
        emit_row(rows, base, out, out_base, 0, n, triangle, zeros, out_dtype)
        emit_row(rows, base + n, out, out_base, 1, n, triangle, zeros, out_dtype)
        for i in range(1, n - 1):
            following = base + ((i + 1) % 3) * n
            kernel_next_row(lambda_hat, b, rows, f_off, base + ((i - 1) % 3) * n, base + (i % 3) * n, following,
                            i, dx, scheme)
            emit_row(rows, following, out, out_base, i + 1, n, triangle, zeros, out_dtype)

    # Parallel over plants: the outermost loop, spread (see tisim.core.spread) so that Taichi's CPU
    # pool really uses every core for small batches; one thread sweeps one triangle serially.
    # ``serial``: the same loop on one thread, for a handful of plants, where the pool's wake-up
    # (up to ~100 us here) costs more than the sweeps.
    def make_direct(serial: bool):
        @ti.kernel
        def solve(lambda_hat: ti.types.ndarray(ndim=2), out: ti.types.ndarray(dtype=out_dtype, ndim=1)):
            n = lambda_hat.shape[1]
            dx = 1.0 / (n - 1)
            batch = lambda_hat.shape[0]
            if ti.static(serial):
                ti.loop_config(serialize=True)
                for b in range(batch):
                    direct_plant(lambda_hat, out, b, n, dx)
            else:
                spread = spread_factor(batch)
                for task in range(batch * spread):
                    if task % spread == 0:
                        direct_plant(lambda_hat, out, task // spread, n, dx)

        return solve

    def make_rolling(serial: bool):
        @ti.kernel
        def solve(lambda_hat: ti.types.ndarray(ndim=2), rows: ti.types.ndarray(ndim=1),
                  out: ti.types.ndarray(dtype=out_dtype, ndim=1)):
            n = lambda_hat.shape[1]
            dx = 1.0 / (n - 1)
            batch = lambda_hat.shape[0]
            if ti.static(serial):
                ti.loop_config(serialize=True)
                for b in range(batch):
                    rolling_plant(lambda_hat, rows, out, b, n, dx)
            else:
                spread = spread_factor(batch)
                for task in range(batch * spread):
                    if task % spread == 0:
                        rolling_plant(lambda_hat, rows, out, task // spread, n, dx)

        return solve

    return Variants(make_direct if direct else make_rolling, SOLVE_SERIAL_BELOW)


_SOLVE_KERNELS: dict = {}  # (scheme code, triangle, output dtype, sweep dtype, zeros) -> Variants, made on first use


def _solve_kernels(scheme_id: int, triangle: bool, out_dtype, sweep_dtype=np.float64, zeros: bool = True) -> Variants:
    """The kernels for a scheme, layout and output dtype (numpy dtypes or their names); ``zeros``: write
    the square layout's zeros above the diagonal (False for an output made zeroed, whose pages the OS
    zeroes as they are touched)."""
    key = (scheme_id, triangle, out_dtype, sweep_dtype, zeros and not triangle)
    if key not in _SOLVE_KERNELS:
        out_dtype, sweep_dtype = np.dtype(out_dtype), np.dtype(sweep_dtype)
        _SOLVE_KERNELS[key] = _make_solve_kernels(scheme_id, triangle, OUTPUT_DTYPES[out_dtype.name],
                                                  direct=out_dtype == sweep_dtype, zeros=key[-1])
    return _SOLVE_KERNELS[key]


def _make_boundary_kernel(scheme: int):
    @ti.func
    def one_plant(lambda_hat: ti.template(), rows: ti.template(), out: ti.template(), b, n, dx):
        last = sweep_rolling(lambda_hat, b, rows, b * 4 * n, n, dx, scheme)
        for j in range(n):
            out[b, j] = rows[last + j]

    def make(serial: bool):
        @ti.kernel
        def boundary_row(lambda_hat: ti.types.ndarray(ndim=2), rows: ti.types.ndarray(ndim=1), out: ti.types.ndarray(ndim=2)):
            # Parallel over plants (spread outer loop) or serial for a handful; each thread
            # sweeps its triangle on a rolling buffer and copies out the last row.
            batch, n = lambda_hat.shape[0], lambda_hat.shape[1]
            dx = 1.0 / (n - 1)
            if ti.static(serial):
                ti.loop_config(serialize=True)
                for b in range(batch):
                    one_plant(lambda_hat, rows, out, b, n, dx)
            else:
                spread = spread_factor(batch)
                for task in range(batch * spread):
                    if task % spread == 0:
                        one_plant(lambda_hat, rows, out, task // spread, n, dx)

        return boundary_row

    return Variants(make, SOLVE_SERIAL_BELOW)


_BOUNDARY_KERNELS = {code: _make_boundary_kernel(code) for code in SCHEMES.values()}

#: Taichi indexes an ndarray with 32-bit integers: a flat output must have fewer entries.
_MAX_ENTRIES = 2**31 - 1


def launch_solve(lambda_hat: np.ndarray, scheme_id: int, *, check: bool = True, triangle: bool = False,
                 out: np.ndarray | None = None, dtype: str | None = None) -> np.ndarray:
    """Sweep checked, C-contiguous ``lambda_hat`` (B, N) into ``out`` (made if None): the kernels,
    (B, N, N) with zeros above the diagonal, or packed (B, N (N+1) / 2) with ``triangle``.

    ``out`` (float64 or float32, C-contiguous, of that shape) is written whole; a new one has
    ``dtype`` (default: ``lambda_hat``'s).  ``check=False``
    leaves an overflowed plant's kernel non-finite for the caller to handle plant by plant.
    """
    batch, n = lambda_hat.shape
    size = n * (n + 1) // 2 if triangle else n * n
    if batch * max(size, 4 * n) > _MAX_ENTRIES:
        raise SizeError(f"solving {batch} kernel(s) on N = {n} at once needs {batch * size:,} entries, more than the "
                        f"{_MAX_ENTRIES:,} one kernel launch can index; solve at most {_MAX_ENTRIES // max(size, 4 * n):,} "
                        "at a time")
    # numpy dtypes compared, not their names: dtype.name is computed in Python, 1-2 us a read
    out_dtype = out.dtype if out is not None else (np.dtype(dtype) if dtype is not None else lambda_hat.dtype)
    direct = out_dtype == lambda_hat.dtype  # swept in the output itself, else on rolling rows
    scratch = 0 if direct else lambda_hat.itemsize * batch * 4 * n
    if out is None:
        require_memory(scratch + out_dtype.itemsize * batch * size, f"solving {batch} kernel(s) on N = {n}",
                       "solve fewer at once, pass triangle=True (half the memory), or use solve_kernel_boundary "
                       "for k(1, y) alone")
        make = np.empty if triangle else np.zeros  # calloc: zero pages, the kernel writes the triangle alone
        out, zeros = make((batch, size) if triangle else (batch, n, n), dtype=out_dtype), False
    else:
        zeros = not triangle
        require_memory(scratch, f"solving {batch} kernel(s) on N = {n}", "solve fewer at once")
    kernels = _solve_kernels(scheme_id, triangle, out_dtype, lambda_hat.dtype, zeros)
    if direct:
        kernels(batch, lambda_hat, out.reshape(-1))
    else:  # per plant: its factors, then three rows
        kernels(batch, lambda_hat, np.empty(batch * 4 * n, dtype=lambda_hat.dtype), out.reshape(-1))
    if check:
        narrowed = out.dtype.itemsize < lambda_hat.itemsize  # a finite value may overflow in the cast
        last = out.reshape(batch, -1) if narrowed else (out[:, size - n:] if triangle else out[:, n - 1, :])
        _check_finite(lambda_hat, last)
    return out


def _check_finite(lambda_hat: np.ndarray, last_rows: np.ndarray) -> None:
    """Refuse an overflowed sweep.  The last row suffices: a non-finite entry at (i, j) reaches
    row i+1 at j-1 and j+1 (and row i+2 at j), so its cone always reaches row N-1."""
    finite = np.isfinite(last_rows)  # (no np.errstate around a sum: entering one costs microseconds)
    if not finite.all():
        plant = int(np.flatnonzero(~finite.all(axis=1))[0])
        raise NonFiniteError(f"the gain kernel overflows for lambda_hat of plant {plant} (max |lambda_hat|"
                             f" {np.abs(lambda_hat[plant]).max():.3g}): the kernel grows like exp(sqrt(lambda)),"
                             f" beyond float range here; use a smaller |lambda_hat|")


_NUMPY_OUTPUT_DTYPES = tuple(np.dtype(name) for name in OUTPUT_DTYPES)


def _output(out, dtype, batch: int, n: int, triangle: bool, batched: bool, precision) -> tuple[np.ndarray | None, np.dtype]:
    """``out`` checked against the solve's shape and ``dtype`` (None: out's, else the backend's precision).
    numpy dtypes are compared as objects (``dtype.name`` is computed in Python, 1-2 us a read)."""
    want = None
    if dtype is not None:
        try:
            want = np.dtype(dtype)
        except TypeError:
            want = None
        if want is None or want not in _NUMPY_OUTPUT_DTYPES:  # (np.dtype == None is True: None is float64)
            raise InputError(f"dtype must be one of {sorted(OUTPUT_DTYPES)}, got {dtype!r}")
    if out is None:
        return None, want if want is not None else np.dtype(precision)
    shape = ((batch,) if batched else ()) + ((n * (n + 1) // 2,) if triangle else (n, n))
    if not isinstance(out, np.ndarray) or out.shape != shape or not out.flags.c_contiguous or not out.flags.writeable:
        found = f"shape {out.shape}" if isinstance(out, np.ndarray) else type(out).__name__
        raise InputError(f"out must be a writeable C-contiguous numpy array of shape {shape}"
                         f"{' (the packed triangle)' if triangle else ''}, got {found}")
    if out.dtype not in _NUMPY_OUTPUT_DTYPES or (want is not None and out.dtype != want):
        raise InputError(f"out has dtype {out.dtype}, expected {want if want is not None else 'float64 or float32'}")
    return out.reshape((batch,) + shape[-1 if triangle else -2:]), out.dtype


def solve_kernel(lambda_hat, scheme: str = "second_order", *, triangle: bool = False, out: np.ndarray | None = None,
                 dtype=None) -> np.ndarray:
    """Solve the gain-kernel PDE for ``lambda_hat``.

    Args:
        lambda_hat: shape (N,) or (B, N), sampled on ``x_j = j / (N - 1)``; N >= 3.
        scheme: ``"second_order"`` (default, O(dx^2), 0.08% at N = 101 for lambda = 25, see docs/math.md) or ``"seed"``
            (the paper's first-order recursion, kept to reproduce its numbers).
        triangle: return the packed lower triangle, shape (N (N+1) / 2,) or (B, N (N+1) / 2), row i
            at ``i (i+1) / 2`` (the dataset store's layout, :func:`tisim.data.store.unpack_triangle`):
            half the bytes to write, which is what bounds large batches.
        out: an array to write into (C-contiguous, float64 or float32, the result's shape), reused
            across calls; it is returned.
        dtype: ``"float64"`` or ``"float32"`` output (default: ``out``'s, else the backend's
            precision).  The sweep runs in the backend's precision either way; float32 output
            rounds each finished value once.

    Returns:
        ``k`` of shape (N, N) or (B, N, N): ``k[..., i, j] ~ k(x_i, y_j)`` for j <= i, 0 above
        (or the packed triangle with ``triangle=True``).

    Good values: ``solve_kernel(25 * np.cos(9 * np.arccos(np.linspace(0, 1, 101))) + 25)``
    has ``k[-1, -1] = -13.75`` and ``max |k| = 68.5``.
    """
    runtime = ensure_initialized()
    code = scheme_code(scheme)
    if triangle is not True and triangle is not False:
        triangle = as_flag(triangle, "triangle")
    lambda_hat, batched = checks.as_profile_batch(lambda_hat, "lambda_hat", runtime.dtype)
    batch, n = lambda_hat.shape
    if out is None and dtype is None:  # the common call: nothing to check
        k = launch_solve(lambda_hat, code, triangle=triangle)
    else:
        target, want = _output(out, dtype, batch, n, triangle, batched, runtime.dtype)
        k = launch_solve(lambda_hat, code, triangle=triangle, out=target, dtype=want)
    if out is not None:
        return out
    return k if batched else k[0]


def solve_kernel_boundary(lambda_hat, scheme: str = "second_order") -> np.ndarray:
    """Only the last row ``k(1, y_j)``, shape (N,) or (B, N): the gain of the control law.

    The same sweep as :func:`solve_kernel` (identical values), run on a rolling buffer
    per plant (4 N values: the interior factors and three rows, rows i - 1 and i and the row
    i + 1 being written) instead of writing the (B, N, N) triangle, so large batches stay in cache.
    """
    runtime = ensure_initialized()
    code = scheme_code(scheme)
    lambda_hat, batched = checks.as_profile_batch(lambda_hat, "lambda_hat", runtime.dtype)
    batch, n = lambda_hat.shape
    require_memory(lambda_hat.itemsize * batch * 5 * n, f"solving {batch} kernel row(s) on N = {n}",
                   "solve fewer at once")
    rows = np.empty(batch * 4 * n, dtype=runtime.dtype)
    out = np.empty((batch, n), dtype=runtime.dtype)
    _BOUNDARY_KERNELS[code](batch, lambda_hat, rows, out)
    _check_finite(lambda_hat, out)
    return out if batched else out[0]
