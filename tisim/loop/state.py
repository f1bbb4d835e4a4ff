"""The arrays of a closed-loop run (:class:`RunState`), what a run returns (:class:`LoopLogs`),
and a persistent run stepped from outside (:class:`LoopState`, for the RL environment)."""

from __future__ import annotations

from dataclasses import dataclass

import numpy as np

from ..core import checks
from ..core.options import as_integer
from ..errors import deprecated
from .group import ChunkKernel, field_memory_per_plant
from .sources import stored_memory_per_plant, warn_failed
from .step import FLOAT_FIELDS, INT_FIELDS, SCALARS

__all__ = ["LoopLogs", "RunState", "LoopState", "StepParameters", "loop_memory_per_plant"]


def loop_memory_per_plant(nx: int, log_entries: int, *, components: int = 8, stored: bool = False,
                          field_fraction: float = 1.0, itemsize: int = 8, stored_bytes: int | None = None) -> int:
    """Bytes one plant needs in the loop: state and copies (4N), its lane-field share (``components``
    vectors a node: the plant class's), the stored kernels (``stored_bytes``, from the source's
    :meth:`~tisim.loop.sources.KernelSource.memory_per_plant`; ``stored=True`` alone counts one
    N x N kernel, by the same formula, :func:`~tisim.loop.sources.stored_memory_per_plant`) and its
    logs (the SCALARS per entry, plus u and the estimate for the field plants)."""
    if stored_bytes is None:
        stored_bytes = stored_memory_per_plant(nx * nx, 1, itemsize) if stored else 0
    logs = log_entries * (len(SCALARS) + 2 * nx * field_fraction)
    return int(itemsize * (4 * nx + logs) + field_memory_per_plant(nx, components, itemsize=itemsize) + stored_bytes)


class StepParameters:
    """The step's scalars by name (:data:`tisim.loop.step.FLOAT_FIELDS` and ``INT_FIELDS``), kept in the
    two arrays the chunk kernel reads (``floats`` in the run's precision, ``ints`` int32)."""

    def __init__(self, dtype, **values) -> None:
        self.floats = np.zeros(len(FLOAT_FIELDS), dtype=dtype)
        self.ints = np.zeros(len(INT_FIELDS), dtype=np.int32)
        self.set(**values)

    def set(self, **values) -> None:
        for name, value in values.items():
            if name in FLOAT_FIELDS:
                self.floats[FLOAT_FIELDS.index(name)] = value
            elif name in INT_FIELDS:
                self.ints[INT_FIELDS.index(name)] = value
            else:
                raise KeyError(f"no step parameter {name!r}; expected one of {FLOAT_FIELDS + INT_FIELDS}")

    def __getitem__(self, name: str):
        if name in FLOAT_FIELDS:
            return self.floats[FLOAT_FIELDS.index(name)]
        return self.ints[INT_FIELDS.index(name)]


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
    kernel_failed: np.ndarray | None = None  # (B,) stopped because the source's kernel was not finite
    kernel_failed_time: np.ndarray | None = None  # (B,) when (NaN where it did not fail)
    out_of_range: np.ndarray | None = None  # (B,) lambda_hat left the neural model's training range
    out_of_range_time: np.ndarray | None = None  # (B,) the first kernel refresh outside it (NaN: never)
    kernel_error: np.ndarray | None = None  # (L, field plants) rel. L2 of the source's kernel vs FD, when asked

    def series(self, name: str) -> np.ndarray:
        """One logged scalar, shape (L, B)."""
        return self.scalars[:, :, SCALARS.index(name)]


class RunState:
    """The arrays of one run: state, stored gain kernels (:attr:`kernels`), parameters, status and logs,
    allocated once; :meth:`launch` runs the compiled chunk kernel (:attr:`chunk`, a
    :class:`~tisim.loop.group.ChunkKernel`) on them."""

    def __init__(self, loop, steps: int, *, layout: str | None = None, lanes: int | None = None,
                 outputs: bool = False) -> None:
        batch, n, dtype, source, plant = loop.batch, loop.grid.nx, loop.dtype, loop.source, loop.plant
        self.batch, self.nx, self.field_plants, self.log_every = batch, n, loop.field_plants, loop.log_every
        self.entries = steps // loop.log_every + 1
        self.u = loop.u0.copy()
        self.lambda_hat = np.array(source.initial_lambda_hat(loop.lambda_hat0, loop.lam), dtype=dtype)  # a copy
        self.lam = loop.lam
        self.cells = plant.cells(n)
        # the stored kernels (B, *kernel_shape) of a storing source, and phi and (eps, relative) of a perturbed one
        self.kernels = np.zeros((batch, *plant.kernel_shape(n)), dtype=dtype) if source.stored else None
        self.phi = self.perturb = None
        if source.components == 2:
            self.phi = np.zeros_like(self.kernels)
            self.perturb = np.zeros((batch, 2), dtype=dtype)
            self.perturb[:, 0], self.perturb[:, 1] = source.eps, source.relative
            if source.phi is not None:
                self.phi[:] = source.phi
        self.log_scalars = np.full(self.entries * batch * len(SCALARS), np.nan, dtype=dtype)
        self.log_u = np.full(max(self.entries * loop.field_plants * n, 1), np.nan, dtype=dtype)
        self.log_lambda_hat = np.full_like(self.log_u, np.nan)
        self.stopped_flags = np.zeros(batch, dtype=np.int32)  # 1: the plant stopped
        self.stopped_at = np.zeros(batch, dtype=np.int32)  # the step it stopped at
        self.inputs = np.zeros(batch, dtype=dtype)  # boundary input per plant (used when the inputs flag is set)
        self.reload = np.zeros(batch, dtype=np.int32)  # 1: the host wrote the plant's state since the lanes took it
        self.kernel_failed = np.zeros(batch, dtype=bool)
        self.out_of_range_step = np.full(batch, -1, dtype=np.int64)
        bar = loop.lambda_bar if loop.lambda_bar is not None else np.finfo(dtype).max  # no projection
        self.params = StepParameters(dtype, dt=loop.grid.dt, gain=loop.gain, estimate_bound=bar,
                                     divergence_bound=loop.divergence_bound, log_every=loop.log_every,
                                     adapt=int(source.adapts), control=int(source.controls),
                                     field_plants=loop.field_plants, update_every=source.every, logging=1)
        self.chunk = ChunkKernel(loop.step_parts, plant.components, source.mode, layout=layout, lanes=lanes,
                                  outputs=outputs)
        stored = () if self.kernels is None else (self.kernels.reshape(batch, -1),)
        if self.phi is not None:
            stored += (self.phi.reshape(batch, -1), self.perturb)
        self._arrays = (self.u, self.lam, self.lambda_hat, self.stopped_flags, self.stopped_at, self.inputs,
                        self.reload, self.params.floats, self.params.ints, self.log_scalars, self.log_u,
                        self.log_lambda_hat, *stored)

    @property
    def stopped(self) -> np.ndarray:
        """(B,) bool: the stopped plants (diverged or kernel failed)."""
        return self.stopped_flags == 1

    @property
    def kernel(self) -> ChunkKernel:
        """Deprecated name of :attr:`chunk` (the compiled chunk kernel; the gain kernels are :attr:`kernels`)."""
        deprecated("RunState.kernel", "RunState.chunk (the compiled chunk kernel; the gain kernels are RunState.kernels)")
        return self.chunk

    def set_chunk(self, n0: int, n1: int, *, final: bool) -> None:
        self.params.set(n0=n0, n1=n1, final=int(final))

    def launch(self, lam: np.ndarray | None = None, outputs: tuple = (), owner=None) -> None:
        """One launch of the chunk kernel over the steps :meth:`set_chunk` set (``lam``: the true
        coefficient, default the loop's; ``outputs``: the environment's arrays, for a state built with them;
        ``owner``: the resident run whose state stays in the lanes, :class:`~tisim.loop.group.ChunkKernel`)."""
        arrays = self._arrays if lam is None else (self._arrays[0], lam, *self._arrays[2:])
        if self.chunk.outputs != bool(outputs):
            raise ValueError("a kernel built with outputs=True takes (obs, reward, done, sensors, env_params, effort),"
                             " and only it")
        if outputs:  # the kernel writes the observations flat: (B, S) row by row
            if not outputs[0].flags.c_contiguous:
                raise ValueError("the observations array must be C-contiguous (the kernel writes it flat)")
            outputs = (outputs[0].reshape(-1), *outputs[1:])
        self.chunk(self.batch, self.cells, *arrays, *outputs, owner=owner)

    def stop_failed(self, bad: np.ndarray, step: int, name: str) -> None:
        """Stop and flag the plants ``bad`` whose kernel is not finite; the others go on."""
        if not bad.any():
            return
        plants = np.flatnonzero(bad)
        self.stopped_flags[plants] = 1
        self.stopped_at[plants] = step
        self.kernel_failed[plants] = True
        if self.kernels is not None:
            self.kernels[plants] = 0.0  # finite, unused: the kernel skips stopped plants
        warn_failed(name, plants, step)

    def logs(self, dt: float) -> LoopLogs:
        entries, fields = self.entries, self.entries * self.field_plants * self.nx
        stopped = self.stopped
        return LoopLogs(
            time=np.arange(entries) * self.log_every * dt,
            scalars=self.log_scalars.reshape(entries, self.batch, len(SCALARS)).astype(np.float64),
            u=self.log_u[:fields].reshape(entries, self.field_plants, self.nx),
            lambda_hat=self.log_lambda_hat[:fields].reshape(entries, self.field_plants, self.nx),
            diverged=stopped & ~self.kernel_failed,
            diverged_time=np.where(stopped & ~self.kernel_failed, self.stopped_at * dt, np.nan),
            final_u=self.u,
            final_lambda_hat=self.lambda_hat,
            kernel_failed=self.kernel_failed,
            kernel_failed_time=np.where(self.kernel_failed, self.stopped_at * dt, np.nan),
            out_of_range=self.out_of_range_step >= 0,
            out_of_range_time=np.where(self.out_of_range_step >= 0, self.out_of_range_step * dt, np.nan),
        )


class LoopState:
    """A persistent run of a :class:`~tisim.loop.closed_loop.ClosedLoop`: advanced ``k`` steps at a
    time, reset plant by plant, nothing logged and nothing re-allocated between calls (from
    :meth:`~tisim.loop.closed_loop.ClosedLoop.start`).

    ``u``, ``lambda_hat`` and ``lam`` (B, N) are the live arrays (read them; write only through
    :meth:`reset_plants`).  A *resident* state (``resident``; by default the environment's open loop
    and exact controller: built with ``outputs=True``, a source with no kernel or a fixed one) keeps
    its plants' state in the loop's lane field between launches, no copy in or out at each one.
    Reading ``u`` or ``lam`` stores it back first (one launch), so read ``u`` anew after each
    :meth:`advance` rather than keep the array; the launch after such a read loads every plant from the
    arrays again (what was written into them in place is taken).  ``inputs`` (B,) is each plant's
    boundary input, added to the controller's U at every step (write into it in place; zero = the
    controller alone, the same bits as :meth:`~tisim.loop.closed_loop.ClosedLoop.run`).  A plant whose state leaves
    ``divergence_bound`` (or whose kernel is not finite) stops where it is, ``stopped``, until it
    is reset.

    Kernel updates (``update_every``) fall on multiples of ``update_every`` of :attr:`step`, the
    steps advanced since :meth:`~tisim.loop.closed_loop.ClosedLoop.start`; a reset plant gets its
    source's kernel for its initial estimate at once.  Built with ``outputs=True`` (the environment), every
    :meth:`advance` also writes each plant's observation, reward and stopped flag in the same
    launch (:func:`tisim.loop.plain.env_outputs`).
    """

    def __init__(self, loop, *, resident: bool | None = None, **layout) -> None:
        self.loop = loop
        self._run = run = RunState(loop, 0, **layout)
        run.params.set(logging=0, inputs=1)
        self.lambda_hat, self.inputs = run.lambda_hat, run.inputs
        source = loop.source
        fixed = source.mode in ("absent", "read") and not source.adapts and not source.refreshes_on_host
        if resident and not fixed:
            raise ValueError(f"a {type(source).__name__} source adapts or rewrites its kernel: its state cannot stay"
                             " resident in the lanes (resident=None or False)")
        #: whether the plants' state stays in the lanes between launches (see the class doc)
        self.resident = bool(run.chunk.outputs and fixed) if resident is None else bool(resident)
        #: False only while :meth:`store` launches (the state then goes back to the arrays)
        self.keeping = True
        #: False once ``u`` or ``lam`` was handed out (the caller may write into them): the next launch loads all
        self.trusts_lanes = True
        self._dirty = False  # the lanes hold running plants' state newer than the arrays
        self._scratch: tuple = ()  # the outputs a storing launch writes (not the caller's)
        self._lam = loop.lam.copy()
        self.step = 0
        self._refresh = loop.source.refreshes_on_host
        self.reset_plants(np.arange(loop.batch))

    @property
    def u(self) -> np.ndarray:
        """(B, N) the plants' state (a resident state's stored back from the lanes first)."""
        self._hand_out()
        return self._run.u

    @property
    def lam(self) -> np.ndarray:
        """(B, N) the plants' true coefficient."""
        self._hand_out()
        return self._lam

    def _hand_out(self) -> None:
        """Before ``u`` or ``lam`` goes to a caller, who may write into it: the arrays made current (the
        next launch loads every plant from them, so the state in them must be the lanes')."""
        self.store()
        self.trusts_lanes = False

    @property
    def stopped(self) -> np.ndarray:
        """(B,) bool: the plants stopped (diverged or kernel failed) since their last reset."""
        return self._run.stopped

    def store(self) -> None:
        """A resident state's running plants from the lanes back to the arrays (one launch of no steps;
        the lanes keep them too); nothing where the arrays are current."""
        if not self._dirty:
            return
        run = self._run
        run.set_chunk(0, 0, final=False)
        self.keeping = False
        try:
            run.launch(self._lam, self._scratch, owner=self)
        finally:
            self.keeping = True
        self._dirty = False

    @property
    def kernel_failed(self) -> np.ndarray:
        """(B,) bool: the stopped plants whose kernel was not finite."""
        return self._run.kernel_failed.copy()

    def advance(self, steps: int, outputs: tuple = ()) -> None:
        """Advance every running plant by ``steps`` steps (one launch, or one per host kernel refresh);
        ``outputs`` = (obs (B, S) float32, reward (B,), done (B,) uint8, sensors (S,) int32,
        env_params (control_cost, dt_control, bound[, form]), effort (B,): sum |U| over the launch)
        for a state built with ``outputs=True`` (:class:`tisim.loop.step.EnvArrays`)."""
        steps = as_integer(steps, "steps", 0)
        loop, run, source = self.loop, self._run, self.loop.source
        every = source.every
        end = self.step + steps
        effort, carried = (outputs[5] if len(outputs) > 5 else None), None
        while self.step < end:
            chunk_end = end
            if source.refreshes_on_host:
                if self.step % every == 0 or self._refresh:
                    source.refresh(loop, run, self.step)
                    self._refresh = False
                chunk_end = min(end, (self.step // every + 1) * every)
            phase = self.step % every  # the kernel only needs the step modulo update_every (no logs)
            run.set_chunk(phase, phase + chunk_end - self.step, final=False)
            if self.resident:
                if outputs and not self._scratch:
                    self._scratch = (*(np.empty_like(a) for a in outputs[:3]), *outputs[3:5], np.empty_like(outputs[5]))
                run.launch(self._lam, outputs, owner=self)
                self._dirty, self.trusts_lanes = True, True
            else:
                run.launch(self._lam, outputs)
            self.step = chunk_end
            if effort is not None and self.step < end:  # several launches: effort sums over all of them
                carried = effort.copy() if carried is None else carried + effort
        if carried is not None:
            effort += carried

    def reset_plants(self, plants, lam=None, u0=None) -> None:
        """Plants ``plants`` back to the loop's u0 (or ``u0``, (len(plants), N) or (N,): their initial
        states this time) and lambda_hat0 (and, with ``lam`` (len(plants), N) or (N,), a new true
        lambda), running again; the other plants are untouched.  Returns their initial states
        (len(plants), N), a copy."""
        loop, run, source = self.loop, self._run, self.loop.source
        plants = np.asarray(plants, dtype=np.int64).reshape(-1)
        if plants.size and (plants.min() < 0 or plants.max() >= loop.batch):
            raise ValueError(f"plants must be in [0, {loop.batch}), got {plants.tolist()[:10]}")
        if lam is not None:
            values, _ = checks.as_profile_batch(lam, "lam", loop.dtype, nx=loop.grid.nx)
            loop.grid.check_dt(lambda_min=float(values.min()))
            self._lam[plants] = values
        u = run.u  # its other rows may be behind the lanes (resident): only these are written, and flagged
        if u0 is None:
            u[plants] = loop.u0[plants]
        else:
            u[plants], _ = checks.as_profile_batch(u0, "u0", loop.dtype, nx=loop.grid.nx)
        run.reload[plants] = 1
        self.lambda_hat[plants] = source.initial_lambda_hat(loop.lambda_hat0[plants], self._lam[plants])
        run.stopped_flags[plants] = 0
        run.stopped_at[plants] = 0
        run.kernel_failed[plants] = False
        source.prepare(loop, run, plants, self.step)  # their kernels now (mid-period), the others' kept
        return u[plants]
