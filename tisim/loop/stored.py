"""The closed loop's stored-kernel path (Taichi): the per-plant scratch layout, a kernel row's
transforms, the perturbation of the margin experiment, and the evaluation of a stored kernel.

``work`` holds, in order: the per-plant scratch (:data:`SCRATCH_ROWS` rows of N per plant), then
for stored backends the B kernels (N^2 each) and the sweep's B factor rows (N each), then for a
perturbed loop one record per plant of N^2 + 2 values: eps, the relative flag, and the field phi.
"""

import taichi as ti

from ..core.kernel import sweep_full

__all__ = ["SCRATCH_ROWS", "scratch_row", "stored_row", "perturb_kernel", "evaluate_stored", "perturb_stride"]

#: The per-plant flat scratch: rows of N values (k(1, .), a copy of u, w_hat, A), plant after plant.
SCRATCH_ROWS = 4
_ROW_K_LAST, _ROW_U, _ROW_W, _ROW_A = range(SCRATCH_ROWS)

@ti.func
def scratch_row(b, n, row):
    """Offset in ``work`` of plant b's scratch row ``row`` (one of the ``_ROW_*``)."""
    return (b * SCRATCH_ROWS + row) * n


@ti.func
def stored_row(work: ti.template(), off, u_off, w_off, a_off, m, n, dx, quadrature: ti.template()):
    """Row m of a stored kernel (at ``work[off:]``): w_hat[m] = u[m] - int_0^{x_m} k u, then the
    adjoint share A[j] += k[m, j] w_hat[m] (times the quadrature weights).

    The weights of :func:`tisim.core.transforms.forward_weight` / ``adjoint_weight``, written as a
    plain inner loop plus end corrections (branch-free inner loops run about twice as fast).
    """
    # four partial sums (a fixed order, so IEEE results stay reproducible): one running sum
    # would wait on the FP-add latency at every element
    s0, s1, s2, s3 = 0.0, 0.0, 0.0, 0.0
    for q in range(m // 4):
        j = 4 * q
        s0 += work[off + j] * work[u_off + j]
        s1 += work[off + j + 1] * work[u_off + j + 1]
        s2 += work[off + j + 2] * work[u_off + j + 2]
        s3 += work[off + j + 3] * work[u_off + j + 3]
    for j in range(m - m % 4, m):
        s0 += work[off + j] * work[u_off + j]
    total = (s0 + s1) + (s2 + s3)
    if ti.static(quadrature == 1):
        if m > 0:
            total += 0.5 * (work[off + m] * work[u_off + m] - work[off] * work[u_off])
    w_m = work[u_off + m] - dx * total
    work[w_off + m] = w_m
    scale, diagonal = w_m, w_m
    if ti.static(quadrature == 1):
        if m == n - 1:
            scale, diagonal = 0.5 * w_m, 0.0
        else:
            diagonal = 0.5 * w_m
    # plain stores, not `+=`: Taichi makes `+=` on global memory atomic inside parallel loops,
    # a CAS loop per element that made this 6x slower (each plant owns its row anyway)
    for j in range(m):
        work[a_off + j] = work[a_off + j] + work[off + j] * scale
    work[a_off + m] = work[a_off + m] + work[off + m] * diagonal


def perturb_stride(n: int) -> int:
    """Values per plant in the perturbation records: eps, the relative flag, then the N x N field."""
    return n * n + 2


@ti.func
def perturb_kernel(work: ti.template(), kb, pb, n):
    """k_hat = k + eps ||k||_inf phi on the triangle of the kernel at ``work[kb:]``, from the record
    at ``work[pb:]`` (eps, relative, phi).  ``relative``: phi = k / ||k||_inf, i.e. k_hat = (1 + eps) k;
    otherwise phi is the stored field.  eps = 0 leaves every bit (k + 0 = k)."""
    eps, relative = work[pb], work[pb + 1]
    if relative != 0:
        for i in range(n):
            for j in range(i + 1):
                work[kb + i * n + j] = work[kb + i * n + j] + eps * work[kb + i * n + j]
    else:
        sup = 0.0
        for i in range(n):
            for j in range(i + 1):
                sup = ti.max(sup, ti.abs(work[kb + i * n + j]))
        scale = eps * sup
        for i in range(n):
            for j in range(i + 1):
                work[kb + i * n + j] = work[kb + i * n + j] + scale * work[pb + 2 + i * n + j]


@ti.func
def evaluate_stored(b, n, dx, u: ti.template(), lambda_hat: ti.template(), work: ti.template(), store_base,
                    sweep_now, transforms, perturb, batch, scheme: ti.template(), quadrature: ti.template()):
    """The stored-kernel path: plant b's (N, N) kernel sits at ``store_base + b N^2`` in ``work``
    (swept there first if ``sweep_now``, then perturbed if ``perturb``); with ``transforms``, w_hat
    and A go to the scratch row by row (:func:`stored_row`; its inner loops run 3x faster reading
    one array than two).  Returns the offset of k(1, .)."""
    u_off, w_off, a_off = scratch_row(b, n, _ROW_U), scratch_row(b, n, _ROW_W), scratch_row(b, n, _ROW_A)
    if transforms:  # only the transforms read the copy of u and A (a plain open loop skips both)
        for j in range(n):
            work[u_off + j] = u[b, j]
            work[a_off + j] = 0.0
    kb = store_base + b * n * n
    if sweep_now:
        sweep_full(lambda_hat, work, store_base, b, n, dx, scheme)  # B kernels, then B factor rows
        if perturb:
            perturb_kernel(work, kb, store_base + batch * (n * n + n) + b * (n * n + 2), n)
    if transforms:
        for m in range(n):
            stored_row(work, kb + m * n, u_off, w_off, a_off, m, n, dx, quadrature)
    return kb + (n - 1) * n
