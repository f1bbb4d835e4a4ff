"""The gain-kernel sweep's building blocks (``ti.func``): the recursion's formulas, its rows, and the
whole-triangle sweeps that :mod:`tisim.core.kernel` launches (see there for the equation and the
scheme codes); the closed loop's row pass (:mod:`tisim.loop.rd_rows`) reuses the formulas
(:func:`first_diagonal_of`, :func:`row_end_below`, :func:`row_end_diagonal`) in its vector lanes.
"""

import taichi as ti

__all__ = ["sweep_rolling", "sweep_full", "kernel_first_rows", "kernel_first_diagonal", "kernel_factor",
           "kernel_factors", "kernel_next_row", "kernel_row_ends", "factor_of", "first_diagonal_of", "row_end_below",
           "row_end_diagonal", "next_row_into", "row_offset", "emit_row", "zero_above"]


@ti.func
def first_diagonal_of(a0, a1, dx):
    """k(x1, x1) = -(a0 + a1) dx / 4 from lambda_hat at x_0 and x_1 (numbers, or vectors of plants)."""
    return -(a1 + a0) * dx * 0.25


@ti.func
def kernel_first_diagonal(lambda_hat: ti.template(), b, dx):
    """k(x1, x1) = -(a0 + a1) dx / 4 (``a[b, j]`` is plant b's lambda_hat at x_j)."""
    return first_diagonal_of(lambda_hat[b, 0], lambda_hat[b, 1], dx)


@ti.func
def factor_of(a, dx):
    """The interior multiplier 1 + a dx^2 / 2 for lambda_hat = a at a column (a number, or a vector of plants)."""
    return 1.0 + a * (0.5 * dx * dx)


@ti.func
def kernel_factor(lambda_hat: ti.template(), b, j, dx):
    """The interior multiplier 1 + lambda_hat[b, j] dx^2 / 2 of the recursion at column j."""
    return factor_of(lambda_hat[b, j], dx)


@ti.func
def kernel_first_rows(lambda_hat: ti.template(), b, rows: ti.template(), off0, off1, dx):
    """Rows 0 and 1: k(0,0) = 0, k(x1,0) = 0, k(x1,x1) (:func:`kernel_first_diagonal`).

    ``rows[off + j]`` is entry j of a row.
    """
    rows[off0] = 0.0
    rows[off1] = 0.0
    rows[off1 + 1] = kernel_first_diagonal(lambda_hat, b, dx)


@ti.func
def kernel_factors(lambda_hat: ti.template(), b, rows: ti.template(), f_off, n, dx):
    """``rows[f_off + j]`` = :func:`kernel_factor` at every j, computed once per sweep.

    Reading it from the flat buffer in the inner loop runs ~30% faster than reading
    ``a[b, j]`` from the 2-D array and multiplying there.
    """
    for j in range(n):
        rows[f_off + j] = kernel_factor(lambda_hat, b, j, dx)


@ti.func
def kernel_row_ends(lambda_hat: ti.template(), b, i, diagonal, below_diagonal, dx, scheme: ti.template()):
    """``(k[i+1, i], k[i+1, i+1])`` from ``diagonal = k[i, i]`` and ``below_diagonal = k[i, i-1]``:

    seed (scheme 0, first order):
        k[i+1,i] = k[i,i] - dx/2 lambda_hat[i];  k[i+1,i+1] = k[i,i] - dx/4 (lambda_hat[i-1] + lambda_hat[i])
    second order (scheme 1): the characteristic-rectangle identity with a midpoint diagonal,
        k[i+1,i] = k[i,i-1] - dx/2 lambda_hat[i] + dx^2/2 lambda_hat[i] k[i,i];  k[i+1,i+1] = k[i,i] - dx/4 (lambda_hat[i] + lambda_hat[i+1])
    """
    lambda_hat_i = lambda_hat[b, i]
    # the neighbour the scheme reads: i - 1 (seed) or i + 1 (second order)
    other = lambda_hat[b, i - 1] if ti.static(scheme == 0) else lambda_hat[b, i + 1]
    return ti.Vector([row_end_below(lambda_hat_i, diagonal, below_diagonal, dx, scheme),
                      row_end_diagonal(lambda_hat_i, other, diagonal, dx)])


@ti.func
def row_end_below(lambda_hat_i, diagonal, below_diagonal, dx, scheme: ti.template()):
    """k[i+1, i] of :func:`kernel_row_ends` from values (numbers, or vectors of plants side by side)."""
    result = diagonal - 0.5 * dx * lambda_hat_i
    if ti.static(scheme != 0):
        result = below_diagonal - 0.5 * dx * lambda_hat_i + 0.5 * dx * dx * lambda_hat_i * diagonal
    return result


@ti.func
def row_end_diagonal(lambda_hat_i, other, diagonal, dx):
    """k[i+1, i+1] of :func:`kernel_row_ends` from values; ``other`` is lambda_hat at i - 1 (seed) or i + 1."""
    return diagonal - 0.25 * dx * (lambda_hat_i + other)


@ti.func
def kernel_next_row(lambda_hat: ti.template(), b, rows: ti.template(), f_off, off_prev, off_cur, off_next, i, dx,
                    scheme: ti.template()):
    """Row ``i + 1`` (entries 0..i+1) from rows ``i`` (at ``off_cur``) and ``i - 1`` (``off_prev``), i >= 1.

    Arrays are flat (1-D) with explicit offsets: indexing a 1-D ndarray runs about
    twice as fast as a 3-D one.  ``off_next`` may be the row of ``i - 2`` (a rolling
    three-row buffer).  Interior (1 <= j <= i-1):

        k[i+1,j] = -k[i-1,j] + (k[i,j+1] + k[i,j-1]) (1 + lambda_hat[j] dx^2 / 2)

    and the two end entries by :func:`kernel_row_ends`.
    """
    next_row_into(lambda_hat, b, rows, f_off, rows, off_prev, off_cur, off_next, i, dx, scheme)


@ti.func
def next_row_into(lambda_hat: ti.template(), b, factors: ti.template(), f_off, rows: ti.template(), off_prev, off_cur,
              off_next, i, dx, scheme: ti.template()):
    """:func:`kernel_next_row` with the factors in their own buffer (the rows may be a solve's output)."""
    rows[off_next] = 0.0
    left = rows[off_cur]  # k[i, j-1], k[i, j] carried in registers along the row
    middle = rows[off_cur + 1]
    for j in range(1, i):
        right = rows[off_cur + j + 1]
        rows[off_next + j] = -rows[off_prev + j] + (left + right) * factors[f_off + j]
        left = middle
        middle = right
    ends = kernel_row_ends(lambda_hat, b, i, rows[off_cur + i], rows[off_cur + i - 1], dx, scheme)
    rows[off_next + i] = ends[0]
    rows[off_next + i + 1] = ends[1]


@ti.func
def sweep_full(lambda_hat: ti.template(), k: ti.template(), base, b, n, dx, scheme: ti.template()):
    """Plant b's whole triangle into its (n, n) block of the flat buffer ``k``.

    From offset ``base``, ``k`` holds B triangles and then B factor rows
    (``base + B n^2 + b n``), B = lambda_hat.shape[0].
    """
    k_off = base + b * n * n
    f_off = base + lambda_hat.shape[0] * n * n + b * n
    kernel_factors(lambda_hat, b, k, f_off, n, dx)
    kernel_first_rows(lambda_hat, b, k, k_off, k_off + n, dx)
    for i in range(1, n - 1):
        kernel_next_row(lambda_hat, b, k, f_off, k_off + (i - 1) * n, k_off + i * n, k_off + (i + 1) * n, i, dx, scheme)


@ti.func
def sweep_rolling(lambda_hat: ti.template(), b, rows: ti.template(), row_base, n, dx, scheme: ti.template()):
    """Sweep plant b's triangle on a rolling buffer ``rows[row_base : row_base + 4 n]``.

    The buffer holds the interior factors, then three rows.  Returns the offset of
    the last row, k(1, y).  Nothing else is kept: 4 N values per plant.
    """
    f_off = row_base
    base = row_base + n
    kernel_factors(lambda_hat, b, rows, f_off, n, dx)
    kernel_first_rows(lambda_hat, b, rows, base, base + n, dx)
    for i in range(1, n - 1):
        kernel_next_row(lambda_hat, b, rows, f_off, base + ((i - 1) % 3) * n, base + (i % 3) * n,
                        base + ((i + 1) % 3) * n, i, dx, scheme)
    return base + ((n - 1) % 3) * n


@ti.func
def row_offset(i, n, triangle: ti.template()):
    """Where row i starts in one plant's output: packed (i (i+1) / 2) or square (i n)."""
    return i * (i + 1) // 2 if ti.static(triangle) else i * n


@ti.func
def emit_row(rows: ti.template(), src, out: ti.template(), out_base, i, n, triangle: ti.template(), zeros: ti.template(),
             out_dtype: ti.template()):
    """Row i (entries 0..i, at ``rows[src:]``) into the plant's output from ``out_base`` (then, with
    ``zeros``, the square layout's zeros above the diagonal)."""
    start = out_base + row_offset(i, n, triangle)
    for j in range(i + 1):
        out[start + j] = ti.cast(rows[src + j], out_dtype)
    zero_above(out, start, i, n, zeros, out_dtype)


@ti.func
def zero_above(out: ti.template(), start, i, n, zeros: ti.template(), out_dtype: ti.template()):
    """With ``zeros`` (a square output not zeroed before): zeros in row i past its diagonal."""
    if ti.static(zeros):
        for j in range(i + 1, n):
            out[start + j] = ti.cast(0.0, out_dtype)
