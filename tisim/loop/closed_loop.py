"""B adaptive closed loops built once from the physics and the grid, then run (the Python half).

:class:`ClosedLoop` checks the inputs, allocates the state, scratch and logs, and drives the
chunk kernel of :mod:`tisim.loop.kernels` (the step, its order and the parallelism are described
there); :class:`LoopLogs` is what a run returns.  Logs (every ``log_every`` steps, from t = 0 to
the end inclusive) go into preallocated arrays: the scalars for every plant, the fields u and
lambda_hat for the first ``field_plants`` plants.  A plant whose state becomes non-finite or
exceeds ``divergence_bound`` is stopped and flagged; its later log entries stay NaN.

:meth:`ClosedLoop.start` gives a :class:`LoopState` instead: the same plants kept alive between
calls, advanced k steps at a time and reset plant by plant, with a boundary input per plant added
to the controller's U and nothing logged (what :mod:`tisim.env` steps).
"""

from __future__ import annotations

import math
import warnings
from collections.abc import Callable
from dataclasses import dataclass

import numpy as np

from ..core import checks
from ..core.backend import ensure_initialized
from ..core.grid import Grid
from ..core.kernel import launch_solve, scheme_code, solve_kernel
from ..core.metrics import triangle_rel_l2
from ..core.transforms import quadrature_code
from ..errors import InputError
from .kernels import SCALARS, loop_memory_per_plant
from .simd import use_simd
from .state import LoopLogs, LoopState, RunState, chunk_kernel

__all__ = ["BACKENDS", "SCALARS", "ClosedLoop", "LoopLogs", "LoopState", "Perturbation", "KernelFunction",
           "loop_memory_per_plant"]

#: Kernel backends: fd (sweep), frozen (k of lambda_hat(0)), exact (k of lambda), open (U = 0),
#: neural (a Python callable lambda_hat (B, N) -> kernels (B, N, N)).
BACKENDS = ("fd", "frozen", "exact", "open", "neural")

KernelFunction = Callable[[np.ndarray], np.ndarray]


@dataclass(frozen=True)
class Perturbation:
    """A kernel error applied inside the loop after every FD sweep: k_hat = k_fd + eps ||k_fd||_inf phi.

    ``eps`` (B,): the size relative to ||k_fd||_inf; ``relative`` (B,) bool: phi = k_fd / ||k_fd||_inf
    (k_hat = (1 + eps) k_fd), else ``fields`` (B, N, N) holds phi (its triangle is used).
    """

    eps: np.ndarray
    relative: np.ndarray
    fields: np.ndarray | None = None


class ClosedLoop:
    """B adaptive closed loops built once from the physics and the grid, then run.

    Args:
        grid: :class:`Grid` with dt (checked against the stability bound of ``lam``).
        lam: true reaction coefficients, (N,) or (B, N).
        lambda_hat0: initial estimates, a number, (N,) or (B, N).
        u0: initial states, a number, (N,) or (B, N).
        gain: adaptation gain (the paper's gamma), > 0.
        lambda_bar: projection bound (None: no projection, the seed's choice).
        backend: one of :data:`BACKENDS`; for "neural" pass ``kernel_function``.
        scheme, quadrature: kernel scheme and quadrature rule (see :mod:`tisim.core.kernel`,
            :mod:`tisim.core.transforms`).
        update_every: steps between kernel updates (fd and neural).
        log_every: steps between log entries.
        field_plants: how many plants (the first ones) get u and lambda_hat logged (default min(B, 64)).
        divergence_bound: max |u| above which a plant is stopped and flagged.
        store_kernels: keep each plant's (N, N) kernel even for fd every step (the stored path; the
            default fd path sweeps on the fly and keeps no kernel).
        perturbation: a :class:`Perturbation` of the FD kernel (fd backend; implies ``store_kernels``).
        lambda_hat_range: (low, high), each (N,), the lambda_hat a neural model was trained on: a plant
            whose estimate leaves it at a kernel refresh is flagged (``out_of_range``, and when).

    Good values (the seed): ``ClosedLoop(Grid(101, dt=1e-5), chebyshev(101, 9.0), lambda_hat0=25.0,
    u0=20.0, gain=50.0, scheme="seed", quadrature="seed")`` run for 50000 steps.
    """

    def __init__(self, grid: Grid, lam, *, lambda_hat0=25.0, u0=20.0, gain: float = 50.0,
                 lambda_bar: float | None = None, backend: str = "fd", scheme: str = "second_order",
                 quadrature: str = "trapezoid", update_every: int = 1, log_every: int = 100,
                 field_plants: int | None = None, divergence_bound: float = 1e8,
                 kernel_function: KernelFunction | None = None, store_kernels: bool = False,
                 perturbation: Perturbation | None = None, lambda_hat_range=None) -> None:
        runtime = ensure_initialized()
        self._dtype = runtime.dtype
        if grid.dt is None:
            raise ValueError("the closed loop needs a Grid with dt")
        self.grid = grid
        n = grid.nx
        self.lam, _ = checks.as_profile_batch(lam, "lambda", self._dtype, nx=n)
        batch = self.lam.shape[0]
        self.lambda_hat0 = self._broadcast(lambda_hat0, "lambda_hat0", batch)
        self.u0 = self._broadcast(u0, "u0", batch)
        batch = max(batch, self.lambda_hat0.shape[0], self.u0.shape[0])
        self.lam = np.ascontiguousarray(np.broadcast_to(self.lam, (batch, n)))
        self.lambda_hat0 = np.ascontiguousarray(np.broadcast_to(self.lambda_hat0, (batch, n)))
        self.u0 = np.ascontiguousarray(np.broadcast_to(self.u0, (batch, n)))
        self.batch = batch
        grid.check_dt(lambda_min=float(self.lam.min()))
        if not (isinstance(gain, (int, float)) and math.isfinite(gain) and gain > 0):
            raise ValueError(f"gain must be a positive finite number, got {gain!r}")
        self.gain = float(gain)
        if lambda_bar is not None:
            if not (math.isfinite(lambda_bar) and lambda_bar > 0):
                raise ValueError(f"lambda_bar must be a positive finite number or None, got {lambda_bar!r}")
            if np.abs(self.lambda_hat0).max() > lambda_bar:
                raise ValueError(f"|lambda_hat0| reaches {np.abs(self.lambda_hat0).max():.4g}, above lambda_bar = {lambda_bar}")
        self.lambda_bar = None if lambda_bar is None else float(lambda_bar)
        if backend not in BACKENDS:
            raise ValueError(f"unknown kernel backend {backend!r}; expected one of {list(BACKENDS)}")
        if backend == "neural" and kernel_function is None:
            raise ValueError("backend 'neural' needs kernel_function (lambda_hat (B, N) -> kernels (B, N, N))")
        self.backend = backend
        self.kernel_function = kernel_function
        self.scheme, self.quadrature = scheme, quadrature
        self._scheme_id, self._quadrature_id = scheme_code(scheme), quadrature_code(quadrature)
        for name, value in (("update_every", update_every), ("log_every", log_every)):
            if isinstance(value, bool) or not isinstance(value, (int, np.integer)) or value < 1:
                raise ValueError(f"{name} must be an integer >= 1, got {value!r}")
        self.update_every, self.log_every = int(update_every), int(log_every)
        self.field_plants = min(batch, 64) if field_plants is None else int(field_plants)
        if not 0 <= self.field_plants <= batch:
            raise ValueError(f"field_plants must be in [0, {batch}], got {field_plants}")
        if not divergence_bound > 0:
            raise ValueError("divergence_bound must be positive")
        self.divergence_bound = float(divergence_bound)
        self.store_kernels = bool(store_kernels)
        self.lambda_hat_range = None
        if lambda_hat_range is not None:
            low, high = (np.broadcast_to(np.asarray(v, dtype=np.float64), (n,)) for v in lambda_hat_range)
            if not (np.isfinite(low).all() and np.isfinite(high).all() and (low <= high).all()):
                raise InputError("lambda_hat_range must be finite (low, high) with low <= high")
            self.lambda_hat_range = (low, high)
        self.perturbation = perturbation

    def _broadcast(self, value, name, batch):
        array = checks.as_real_array(value, name, self._dtype)
        if array.ndim == 0:
            return np.full((1, self.grid.nx), array, dtype=self._dtype)
        array, _ = checks.as_profile_batch(array, name, self._dtype, nx=self.grid.nx)
        if array.shape[0] not in (1, batch) and batch != 1:
            raise ValueError(f"{name} has batch {array.shape[0]}, expected 1 or {batch}")
        return array

    @property
    def stored(self) -> bool:
        """Whether a full (N, N) kernel is kept per plant (all but plain fd with update_every = 1)."""
        return self.store_kernels or self._perturbation is not None or not (self.backend == "fd" and self.update_every == 1)

    @property
    def perturbation(self) -> Perturbation | None:
        return self._perturbation

    @perturbation.setter
    def perturbation(self, value: Perturbation | None) -> None:
        if value is not None:
            if self.backend != "fd":
                raise InputError(f"a kernel perturbation needs the fd backend, not {self.backend!r}")
            n, batch = self.grid.nx, self.batch
            eps = np.broadcast_to(np.asarray(value.eps, dtype=np.float64), (batch,))
            relative = np.broadcast_to(np.asarray(value.relative, dtype=bool), (batch,))
            if not np.isfinite(eps).all():
                raise InputError("perturbation.eps must be finite")
            fields = None
            if value.fields is not None:
                fields = np.asarray(value.fields, dtype=np.float64)
                if fields.shape != (batch, n, n) or not np.isfinite(fields).all():
                    raise InputError(f"perturbation.fields must be finite with shape {(batch, n, n)}, got {fields.shape}")
            elif not relative.all():
                raise InputError("perturbation.fields is needed where relative is false")
            value = Perturbation(eps=eps, relative=relative, fields=fields)
        self._perturbation = value

    def memory_per_plant_bytes(self, steps: int) -> int:
        """State, scratch, stored kernel and logs of one plant for a run of ``steps`` steps."""
        return loop_memory_per_plant(self.grid.nx, steps // self.log_every + 1, stored=self.stored,
                                     field_fraction=self.field_plants / self.batch,
                                     itemsize=np.dtype(self._dtype).itemsize)

    def run(self, steps: int, *, progress: Callable[[int], None] | None = None,
            reference_kernels: bool = False, chunk_steps: int = 5000) -> LoopLogs:
        """Run ``steps`` steps from the initial state; returns the :class:`LoopLogs`.

        ``reference_kernels=True`` also solves the FD kernel (``scheme``) for lambda_hat at
        each log time and records the backend kernel's relative L2 error on the triangle.
        ``progress(steps_done)`` is called after every chunk.
        """
        if isinstance(steps, bool) or not isinstance(steps, (int, np.integer)) or steps < 0:
            raise ValueError(f"steps must be a non-negative integer, got {steps!r}")
        simd = use_simd(self.stored, self.batch)
        state = RunState(self, steps, simd=simd)
        kernel = chunk_kernel(self, simd)
        if self.backend in ("frozen", "exact"):
            source = self.lambda_hat0 if self.backend == "frozen" else self.lam
            state.kernels[:] = launch_solve(source, self._scheme_id, check=False)
            self._stop_failed(state, state.kernels, ~np.isfinite(state.kernels[:, -1, :]).all(axis=1), 0)
        if self.backend == "exact":
            state.lambda_hat[:] = self.lam
        # chunk boundaries: the neural backend returns to Python every update_every steps
        chunk = self.update_every if self.backend == "neural" else max(1, int(chunk_steps))
        done = 0
        while True:
            end = min(steps, done + chunk)
            if self.backend == "neural":
                self._refresh_neural(state, done)
            state.set_chunk(done, end, final=end == steps)
            kernel(self.batch, state.u, self.lam, state.lambda_hat, state.work, state.lanes, state.fparams,
                   state.iparams, state.status, state.log_scalars, state.log_u, state.log_lambda_hat, state.inputs)
            done = end
            if progress is not None:
                progress(done)
            if done >= steps:
                break
        logs = state.logs(self.grid.dt)
        if reference_kernels:
            logs.kernel_error = self._kernel_errors(logs)
        return logs

    def start(self) -> LoopState:
        """A persistent :class:`LoopState` of these plants at their initial state (for stepping, not logging)."""
        return LoopState(self)

    def _refresh_neural(self, state: RunState, step: int) -> None:
        """The plug-in's kernels for the running plants; a plant whose kernel is not finite is stopped
        and flagged (``kernel_failed``) at ``step``, the others go on.  Stopped plants get the kernel
        of their lambda_hat(0) (their state no longer changes)."""
        stopped = state.status[0::2, None] == 1
        lambda_hat = np.where(stopped, self.lambda_hat0, state.lambda_hat) if stopped.any() else state.lambda_hat
        if self.lambda_hat_range is not None:  # the model is asked about an estimate it never saw
            low, high = self.lambda_hat_range
            outside = ((state.lambda_hat < low) | (state.lambda_hat > high)).any(axis=1)
            new = outside & ~stopped[:, 0] & (state.out_of_range_step < 0)
            state.out_of_range_step[new] = step
        kernels = self._neural_kernels(lambda_hat, out=state.kernels)
        self._stop_failed(state, kernels, ~np.isfinite(kernels.reshape(self.batch, -1)).all(axis=1) & ~stopped[:, 0],
                          step)

    def _stop_failed(self, state: RunState, kernels: np.ndarray, bad: np.ndarray, step: int) -> None:
        """Stop and flag the plants ``bad`` whose kernel is not finite; the others go on."""
        if not bad.any():
            return
        plants = np.flatnonzero(bad)
        state.status[2 * plants] = 1
        state.status[2 * plants + 1] = step
        state.kernel_failed[plants] = True
        kernels[plants] = 0.0  # finite, unused: the kernel skips stopped plants
        warnings.warn(f"the {self.backend} kernel is not finite for plant(s) {plants.tolist()[:20]} at step {step};"
                      " those plants are stopped and flagged (kernel_failed), the others go on", RuntimeWarning,
                      stacklevel=3)

    def _neural_kernels(self, lambda_hat: np.ndarray, out: np.ndarray | None = None) -> np.ndarray:
        """The plug-in's kernels for ``lambda_hat``, shape-checked; written into ``out`` when given.

        A plug-in with an ``into(lambda_hat, out)`` method (:class:`tisim.neural.operator.NeuralKernels`)
        writes straight into ``out``; any other callable's result is checked and copied.  Finiteness
        is the caller's to check, plant by plant.
        """
        writer = getattr(self.kernel_function, "into", None)
        if out is not None and writer is not None:
            writer(lambda_hat, out)
            return out
        kernels = np.asarray(self.kernel_function(lambda_hat))
        expected = (self.batch, self.grid.nx, self.grid.nx)
        if kernels.shape != expected:
            raise ValueError(f"kernel_function returned shape {kernels.shape}, expected {expected}")
        if out is not None:
            out[:] = kernels
            return out
        return kernels

    def backend_kernels(self, lambda_hat: np.ndarray, plants: np.ndarray) -> np.ndarray:
        """The kernels (len(plants), N, N) this backend uses when the estimates of ``plants`` are ``lambda_hat``."""
        plants = np.asarray(plants)
        if self.backend == "fd":
            return solve_kernel(lambda_hat, self.scheme)
        if self.backend == "frozen":
            return solve_kernel(self.lambda_hat0[plants], self.scheme)
        if self.backend == "exact":
            return solve_kernel(self.lam[plants], self.scheme)
        if self.backend == "open":
            return np.zeros((len(plants), self.grid.nx, self.grid.nx))
        full = np.repeat(self.lambda_hat0[:1], self.batch, axis=0)  # the function takes the whole batch
        full[plants] = lambda_hat
        return self._neural_kernels(full)[plants]

    def _kernel_errors(self, logs: LoopLogs) -> np.ndarray:
        """Relative L2 error on the triangle of the backend's kernel against FD, at the log times (field plants)."""
        errors = np.full((len(logs.time), self.field_plants), np.nan)
        for entry in range(len(logs.time)):
            lambda_hat = logs.lambda_hat[entry]
            ok = np.flatnonzero(np.isfinite(lambda_hat).all(axis=1))
            if len(ok) and self.backend == "fd":
                errors[entry, ok] = 0.0  # the backend is the reference
            elif len(ok):
                errors[entry, ok] = triangle_rel_l2(self.backend_kernels(lambda_hat[ok], ok),
                                                    solve_kernel(lambda_hat[ok], self.scheme))
        return errors
