"""The arrays of a closed-loop run (:class:`RunState`), what a run returns (:class:`LoopLogs`),
and a persistent run stepped from outside (:class:`LoopState`, for the RL environment)."""

from __future__ import annotations

from dataclasses import dataclass
from typing import TYPE_CHECKING

import numpy as np

from ..core import checks
from ..core.backend import ensure_initialized
from ..core.kernel import launch_solve
from .kernels import FLOAT_PARAMS, INT_PARAMS, LANES, SCALARS, SCRATCH_ROWS, loop_kernel
from .simd import simd_loop_kernel, use_simd
from .stored import perturb_stride

if TYPE_CHECKING:
    from .closed_loop import ClosedLoop

__all__ = ["LoopLogs", "RunState", "LoopState", "chunk_kernel"]


def chunk_kernel(loop: ClosedLoop, simd: bool):
    """The chunk kernel a run launches: the SIMD path (:mod:`tisim.loop.simd`, plants across vector
    lanes) where :func:`tisim.loop.simd.use_simd` says so, else one plant per thread; same arguments."""
    if simd:
        return simd_loop_kernel(loop._scheme_id, loop._quadrature_id)
    return loop_kernel(loop._scheme_id, loop._quadrature_id, loop.stored, ensure_initialized().precision)


@dataclass
class LoopLogs:
    """What a run logged.  ``time`` (L,), ``scalars`` (L, B, len(SCALARS)), fields (L, Bf, N)."""

    time: np.ndarray
    scalars: np.ndarray
    u: np.ndarray
    lambda_hat: np.ndarray
    diverged: np.ndarray
    diverged_time: np.ndarray
    final_u: np.ndarray  # (B, N) state at the end of the run
    final_lambda_hat: np.ndarray  # (B, N)
    kernel_failed: np.ndarray | None = None  # (B,) stopped because the backend's kernel was not finite
    kernel_failed_time: np.ndarray | None = None  # (B,) when (NaN where it did not fail)
    out_of_range: np.ndarray | None = None  # (B,) lambda_hat left the neural model's training range
    out_of_range_time: np.ndarray | None = None  # (B,) the first kernel refresh outside it (NaN: never)
    kernel_error: np.ndarray | None = None  # (L, field plants) rel. L2 of the backend's kernel vs FD, when asked

    def series(self, name: str) -> np.ndarray:
        """One logged scalar, shape (L, B)."""
        return self.scalars[:, :, SCALARS.index(name)]


class RunState:
    """The arrays of one run: state, scratch, stored kernels, parameters, status and logs."""

    def __init__(self, loop: ClosedLoop, steps: int, *, simd: bool = False) -> None:
        batch, n, dtype = loop.batch, loop.grid.nx, loop._dtype
        self.batch, self.nx, self.field_plants, self.log_every = batch, n, loop.field_plants, loop.log_every
        self.entries = steps // loop.log_every + 1
        self.u = loop.u0.copy()
        self.lambda_hat = loop.lambda_hat0.copy()
        scratch = 0 if simd else batch * SCRATCH_ROWS * n  # the SIMD path keeps its scratch in its lane field
        # per-plant scratch, then (stored backends) the B kernels and the sweep's factor rows
        perturbation = loop.perturbation
        records = batch * perturb_stride(n) if perturbation is not None else 0
        self.work = np.zeros(max(1, scratch + (batch * (n * n + n) if loop.stored else 0) + records), dtype=dtype)
        if perturbation is not None:  # after the kernels and factor rows: eps, relative, phi per plant
            view = self.work[scratch + batch * (n * n + n):].reshape(batch, perturb_stride(n))
            view[:, 0], view[:, 1] = perturbation.eps, perturbation.relative
            if perturbation.fields is not None:
                view[:, 2:] = perturbation.fields.reshape(batch, n * n)
        self.kernels = self.work[scratch : scratch + batch * n * n].reshape(batch, n, n) if loop.stored else None
        self.lanes = np.zeros((1 if loop.stored or simd else batch * n, LANES), dtype=dtype)  # the fd path's scratch
        self.log_scalars = np.full(self.entries * batch * len(SCALARS), np.nan, dtype=dtype)
        self.log_u = np.full(max(self.entries * loop.field_plants * n, 1), np.nan, dtype=dtype)
        self.log_lambda_hat = np.full_like(self.log_u, np.nan)
        self.status = np.zeros(2 * batch, dtype=np.int32)  # (stopped, step) per plant
        self.inputs = np.zeros(batch, dtype=dtype)  # boundary input per plant (used when iparams' inputs = 1)
        self.kernel_failed = np.zeros(batch, dtype=bool)
        self.out_of_range_step = np.full(batch, -1, dtype=np.int64)
        bar = loop.lambda_bar if loop.lambda_bar is not None else np.finfo(dtype).max  # no projection
        floats = {"dt": loop.grid.dt, "gain": loop.gain, "lambda_bar": bar, "divergence_bound": loop.divergence_bound}
        self.fparams = np.array([floats[name] for name in FLOAT_PARAMS], dtype=dtype)
        ints = {"log_every": loop.log_every, "adapt": int(loop.backend in ("fd", "neural")),
                "control": int(loop.backend != "open"), "field_plants": loop.field_plants,
                "update_every": loop.update_every, "sweep": int(loop.backend == "fd"),
                "perturb": int(loop.perturbation is not None)}
        self.iparams = np.array([ints.get(name, 0) for name in INT_PARAMS], dtype=np.int32)

    def set_chunk(self, n0: int, n1: int, *, final: bool) -> None:
        for name, value in (("n0", n0), ("n1", n1), ("final", int(final))):
            self.iparams[INT_PARAMS.index(name)] = value

    def logs(self, dt: float) -> LoopLogs:
        entries, fields = self.entries, self.entries * self.field_plants * self.nx
        stopped = self.status[0::2] == 1
        return LoopLogs(
            time=np.arange(entries) * self.log_every * dt,
            scalars=self.log_scalars.reshape(entries, self.batch, len(SCALARS)).astype(np.float64),
            u=self.log_u[:fields].reshape(entries, self.field_plants, self.nx),
            lambda_hat=self.log_lambda_hat[:fields].reshape(entries, self.field_plants, self.nx),
            diverged=stopped & ~self.kernel_failed,
            diverged_time=np.where(stopped & ~self.kernel_failed, self.status[1::2] * dt, np.nan),
            final_u=self.u,
            final_lambda_hat=self.lambda_hat,
            kernel_failed=self.kernel_failed,
            kernel_failed_time=np.where(self.kernel_failed, self.status[1::2] * dt, np.nan),
            out_of_range=self.out_of_range_step >= 0,
            out_of_range_time=np.where(self.out_of_range_step >= 0, self.out_of_range_step * dt, np.nan),
        )


class LoopState:
    """A persistent run of a :class:`ClosedLoop`: advanced ``k`` steps at a time, reset plant by plant,
    nothing logged and nothing re-allocated between calls (from :meth:`ClosedLoop.start`).

    ``u``, ``lambda_hat`` and ``lam`` (B, N) are the live arrays (read them; write only through
    :meth:`reset_plants`).  ``inputs`` (B,) is each plant's boundary input, added to the
    controller's U at every step (write into it in place; zero = the controller alone, the
    same bits as :meth:`ClosedLoop.run`).  A plant whose state leaves ``divergence_bound`` (or
    whose kernel is not finite) stops where it is, ``stopped``, until it is reset.

    Kernel updates (``update_every``) fall on multiples of ``update_every`` of :attr:`step`, the
    steps advanced since :meth:`ClosedLoop.start`; a reset plant gets its backend's kernel for
    its initial estimate at once.
    """

    def __init__(self, loop: ClosedLoop) -> None:
        self.loop = loop
        simd = use_simd(loop.stored, loop.batch)
        self._run = run = RunState(loop, 0, simd=simd)
        for name in ("no_logs", "inputs"):
            run.iparams[INT_PARAMS.index(name)] = 1
        self.u, self.lambda_hat, self.inputs = run.u, run.lambda_hat, run.inputs
        self.lam = loop.lam.copy()
        self.step = 0
        self._kernel = chunk_kernel(loop, simd)
        self._refresh = loop.backend == "neural"
        self.reset_plants(np.arange(loop.batch))

    @property
    def stopped(self) -> np.ndarray:
        """(B,) bool: the plants stopped (diverged or kernel failed) since their last reset."""
        return self._run.status[0::2] == 1

    @property
    def kernel_failed(self) -> np.ndarray:
        """(B,) bool: the stopped plants whose backend kernel was not finite."""
        return self._run.kernel_failed.copy()

    def advance(self, steps: int) -> None:
        """Advance every running plant by ``steps`` steps (one launch, or one per kernel update for neural)."""
        if isinstance(steps, bool) or not isinstance(steps, (int, np.integer)) or steps < 0:
            raise ValueError(f"steps must be a non-negative integer, got {steps!r}")
        loop, run, every = self.loop, self._run, self.loop.update_every
        end = self.step + int(steps)
        while self.step < end:
            chunk_end = end
            if loop.backend == "neural":
                if self.step % every == 0 or self._refresh:
                    loop._refresh_neural(run, self.step)
                    self._refresh = False
                chunk_end = min(end, (self.step // every + 1) * every)
            phase = self.step % every  # the kernel only needs the step modulo update_every (no logs)
            run.set_chunk(phase, phase + chunk_end - self.step, final=False)
            self._kernel(loop.batch, run.u, self.lam, run.lambda_hat, run.work, run.lanes, run.fparams, run.iparams,
                         run.status, run.log_scalars, run.log_u, run.log_lambda_hat, run.inputs)
            self.step = chunk_end

    def reset_plants(self, plants, lam=None) -> None:
        """Plants ``plants`` back to the loop's u0 and lambda_hat0 (and, with ``lam`` (len(plants), N)
        or (N,), a new true lambda), running again; the other plants are untouched."""
        loop, run = self.loop, self._run
        plants = np.asarray(plants, dtype=np.int64).reshape(-1)
        if plants.size and (plants.min() < 0 or plants.max() >= loop.batch):
            raise ValueError(f"plants must be in [0, {loop.batch}), got {plants.tolist()[:10]}")
        if lam is not None:
            values, _ = checks.as_profile_batch(lam, "lam", loop._dtype, nx=loop.grid.nx)
            loop.grid.check_dt(lambda_min=float(values.min()))
            self.lam[plants] = values
        self.u[plants] = loop.u0[plants]
        self.lambda_hat[plants] = self.lam[plants] if loop.backend == "exact" else loop.lambda_hat0[plants]
        run.status[2 * plants] = 0
        run.status[2 * plants + 1] = 0
        run.kernel_failed[plants] = False
        if plants.size and loop.stored and loop.backend in ("frozen", "exact", "fd"):
            run.kernels[plants] = launch_solve(self.lambda_hat[plants], loop._scheme_id, check=False)
            bad = np.zeros(loop.batch, dtype=bool)
            bad[plants] = ~np.isfinite(run.kernels[plants, -1, :]).all(axis=1)
            loop._stop_failed(run, run.kernels, bad, self.step)
        self._refresh = self._refresh or loop.backend == "neural"
