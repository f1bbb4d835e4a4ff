"""B adaptive closed loops built once from the physics and the grid, then run (the Python half).

:class:`ClosedLoop` checks the inputs, allocates the state, stored kernels and logs, and drives
the chunk kernel of :mod:`tisim.loop.group` (the step, its order and the layout are described in
:mod:`tisim.loop.step`); where the kernel comes from is a kernel source (:mod:`tisim.loop.sources`);
:class:`LoopLogs` is what a run returns.  Logs (every ``log_every`` steps, from t = 0 to
the end inclusive) go into preallocated arrays: the scalars for every plant, the fields u and
lambda_hat for the first ``field_plants`` plants.  A plant whose state becomes non-finite or
exceeds ``divergence_bound`` is stopped and flagged; its later log entries stay NaN.

:meth:`ClosedLoop.start` gives a :class:`LoopState` instead: the same plants kept alive between
calls, advanced k steps at a time and reset plant by plant, with a boundary input per plant added
to the controller's U and nothing logged (what :mod:`tisim.env` steps).
"""

from __future__ import annotations

from collections.abc import Callable

import numpy as np

from ..core import checks
from ..core.backend import ensure_initialized
from ..core.grid import Grid
from ..core.options import INT32_MAX, as_integer, as_real
from ..errors import InputError, deprecated, renamed_module_names
from .plants import DEFAULT_PLANT, PlantClass, plant_class
from .sources import SOURCE_NAMES, FdSweep, KernelSource, Perturbation, Perturbed, source_of
from .state import LoopLogs, LoopState, RunState, loop_memory_per_plant
from .step import SCALARS

__all__ = ["SOURCE_NAMES", "SCALARS", "ClosedLoop", "LoopLogs", "LoopState", "Perturbation", "KernelFunction",
           "loop_memory_per_plant"]

KernelFunction = Callable[[np.ndarray], np.ndarray]

#: The arguments that say how to build a kernel source from its name; with a built source they must stay unset.
_SOURCE_ARGUMENTS = ("update_every", "kernel_function", "store_kernels", "lambda_hat_range")
__getattr__ = renamed_module_names(__name__, {"BACKENDS": ("SOURCE_NAMES", SOURCE_NAMES)})


class ClosedLoop:
    """B adaptive closed loops built once from the physics and the grid, then run.

    Args:
        grid: :class:`Grid` with dt (checked against the plant class's stability bound for ``lam``).
        lam: the plants' true coefficients, (N,) or (B, N): lambda (reaction-diffusion) or beta (transport).
        lambda_hat0: initial estimates of the coefficient, a number, (N,) or (B, N).
        u0: initial states, a number, (N,) or (B, N).
        gain: adaptation gain (the paper's gamma), > 0.
        lambda_bar: projection bound (None: no projection, the seed's choice).
        plant: the plant class (:data:`tisim.loop.plants.PLANTS`): "reaction_diffusion" (default) or
            "transport".
        source: the kernel source: one of :data:`SOURCE_NAMES` (default "fd"; built by
            :func:`tisim.loop.sources.source_of` with ``update_every``, ``kernel_function`` (for
            "neural"), ``store_kernels``, ``lambda_hat_range``), or a built
            :class:`tisim.loop.sources.KernelSource` (``FdSweep(every)``, ``Fixed("frozen")``,
            ``Supplied(fn, every)``, ``Open()``, ``Perturbed(FdSweep(), eps, phi)``), beside which those
            arguments are refused.
        backend: the deprecated name of ``source`` (a name); it warns (DeprecationWarning).
        scheme, quadrature: the class's kernel rule and quadrature (reaction-diffusion: see
            :mod:`tisim.core.kernel`, :mod:`tisim.core.transforms`; transport: "first_order" |
            "trapezoid" for both, :mod:`tisim.core.transport`); default the class's second-order ones.
        update_every: steps between kernel updates (fd and neural; default 1).
        log_every: steps between log entries.
        field_plants: how many plants (the first ones) get u and lambda_hat logged (default min(B, 64)).
        divergence_bound: max |u| above which a plant is stopped and flagged.
        store_kernels: fd: keep each plant's (N, N) kernel even for update_every = 1 (the same bits).
        perturbation: a :class:`Perturbation` of the FD kernel (the fd source; the source becomes
            :class:`~tisim.loop.sources.Perturbed`).
        lambda_hat_range: (low, high), each (N,), the lambda_hat a neural model was trained on: a plant
            whose estimate leaves it at a kernel refresh is flagged (``out_of_range``, and when).

    Good values (the seed): ``ClosedLoop(Grid(101, dt=1e-5), chebyshev(101, 9.0), lambda_hat0=25.0,
    u0=20.0, gain=50.0, scheme="seed", quadrature="seed")`` run for 50000 steps.
    """

    def __init__(self, grid: Grid, lam, *, lambda_hat0=25.0, u0=20.0, gain: float = 50.0,
                 lambda_bar: float | None = None, backend: str | None = None, scheme: str | None = None,
                 quadrature: str | None = None, update_every: int | None = None, log_every: int = 100,
                 field_plants: int | None = None, divergence_bound: float = 1e8,
                 kernel_function: KernelFunction | None = None, store_kernels: bool | None = None,
                 perturbation: Perturbation | None = None, lambda_hat_range=None,
                 source: str | KernelSource | None = None, plant: str | PlantClass = DEFAULT_PLANT) -> None:
        runtime = ensure_initialized()
        self.dtype = runtime.dtype
        self.plant = plant_class(plant)
        if not isinstance(grid, Grid):
            raise InputError(f"grid must be a tisim.Grid, got {type(grid).__name__}")
        if grid.dt is None:
            raise InputError("the closed loop needs a Grid with dt: Grid(nx, dt=...)")
        if grid.pde != self.plant.name:  # the grid's dt bound is its class's
            grid = Grid(grid.nx, dt=grid.dt, pde=self.plant.name)
        self.grid = grid
        n = grid.nx
        self.lam, _ = checks.as_profile_batch(lam, "lambda", self.dtype, nx=n)
        batch = self.lam.shape[0]
        self.lambda_hat0 = self._broadcast(lambda_hat0, "lambda_hat0", batch)
        self.u0 = self._broadcast(u0, "u0", batch)
        batch = max(batch, self.lambda_hat0.shape[0], self.u0.shape[0])
        self.lam = np.ascontiguousarray(np.broadcast_to(self.lam, (batch, n)))
        self.lambda_hat0 = np.ascontiguousarray(np.broadcast_to(self.lambda_hat0, (batch, n)))
        self.u0 = np.ascontiguousarray(np.broadcast_to(self.u0, (batch, n)))
        self.batch = batch
        grid.check_dt(lambda_min=float(self.lam.min()))
        self.gain = as_real(gain, "gain", 0.0, low_open=True)
        if lambda_bar is not None:
            lambda_bar = as_real(lambda_bar, "lambda_bar", 0.0, low_open=True)
            if np.abs(self.lambda_hat0).max() > lambda_bar:
                raise InputError(f"|lambda_hat0| reaches {np.abs(self.lambda_hat0).max():.4g}, above lambda_bar = {lambda_bar}")
        self.lambda_bar = None if lambda_bar is None else float(lambda_bar)
        self.scheme = self.plant.default_scheme if scheme is None else scheme
        self.quadrature = self.plant.default_quadrature if quadrature is None else quadrature
        self.scheme_id = self.plant.scheme_code(self.scheme)
        self.quadrature_id = self.plant.quadrature_code(self.quadrature)
        self.step_parts = self.plant.step(self.scheme_id, self.quadrature_id)
        given = {"update_every": update_every, "kernel_function": kernel_function,
                 "store_kernels": store_kernels, "lambda_hat_range": lambda_hat_range}
        if backend is not None:
            deprecated("ClosedLoop(backend=...)", "ClosedLoop(source=...) (the kernel source's name)")
            if source is not None:
                raise InputError("give source or backend (its deprecated name), not both")
            source = backend
        if source is None or isinstance(source, str):
            update_every = 1 if update_every is None else update_every
            source = source_of("fd" if source is None else source, update_every=update_every,
                               kernel_function=kernel_function, lambda_hat_range=lambda_hat_range,
                               store_kernels=bool(store_kernels))
        elif not isinstance(source, KernelSource):
            raise InputError(f"source must be a name ({list(SOURCE_NAMES)}) or a KernelSource,"
                             f" got {type(source).__name__}")
        else:
            unused = [name for name in _SOURCE_ARGUMENTS if given[name] is not None]
            if unused:
                raise InputError(f"{unused[0]} has no effect beside source= ({source!r} says how the kernel is"
                                 f" made); remove {unused[0]}, or build the source with it")
            update_every = source.every
        self.source = source
        as_integer(update_every, "update_every", 1, INT32_MAX, "the step counter is 32-bit")
        self.log_every = as_integer(log_every, "log_every", 1, INT32_MAX, "the step counter is 32-bit")
        self.field_plants = min(batch, 64) if field_plants is None else as_integer(field_plants, "field_plants", 0, batch,
                                                                                    "the loop's plants")
        self.divergence_bound = as_real(divergence_bound, "divergence_bound", 0.0, low_open=True)
        if perturbation is not None:
            self.perturbation = perturbation
        self.source.check(batch, n, self.plant.kernel_shape(n))

    def _broadcast(self, value, name, batch):
        array = checks.as_real_array(value, name, self.dtype)
        if array.ndim == 0:
            return np.full((1, self.grid.nx), array, dtype=self.dtype)
        array, _ = checks.as_profile_batch(array, name, self.dtype, nx=self.grid.nx)
        if array.shape[0] not in (1, batch) and batch != 1:
            raise InputError(f"{name} has batch {array.shape[0]}, expected 1 or {batch}")
        return array

    @property
    def source_name(self) -> str:
        """The scenario name of the kernel source (:data:`SOURCE_NAMES`: fd, frozen, exact, open, neural)."""
        return self.source.scenario_name

    @property
    def backend(self) -> str:
        """Deprecated name of :attr:`source_name`."""
        deprecated("ClosedLoop.backend", "ClosedLoop.source_name")
        return self.source_name

    @property
    def update_every(self) -> int:
        return self.source.every

    @property
    def stored(self) -> bool:
        """Whether a full (N, N) kernel is kept per plant (the source stores one)."""
        return self.source.stored

    @property
    def perturbation(self) -> Perturbation | None:
        return self.source.perturbation if isinstance(self.source, Perturbed) else None

    @perturbation.setter
    def perturbation(self, value: Perturbation | None) -> None:
        base = self.source.source if isinstance(self.source, Perturbed) else self.source
        if value is None:
            self.source = base
            return
        if not isinstance(base, FdSweep):
            raise ValueError(f"a kernel perturbation needs the fd source, not {base.name!r}")
        perturbed = Perturbed(base, value.eps, value.fields, relative=value.relative)
        perturbed.check(self.batch, self.grid.nx, self.plant.kernel_shape(self.grid.nx))
        self.source = perturbed

    def memory_per_plant_bytes(self, steps: int) -> int:
        """State, lane fields, stored kernels and logs of one plant for a run of ``steps`` steps."""
        itemsize = np.dtype(self.dtype).itemsize
        return loop_memory_per_plant(self.grid.nx, steps // self.log_every + 1, components=self.plant.components,
                                     stored_bytes=self.source.memory_per_plant(cells=self.plant.cells(self.grid.nx),
                                                                               itemsize=itemsize),
                                     field_fraction=self.field_plants / self.batch, itemsize=itemsize)

    def run(self, steps: int, *, progress: Callable[[int], None] | None = None,
            reference_kernels: bool = False, chunk_steps: int = 5000, **layout) -> LoopLogs:
        """Run ``steps`` steps from the initial state; returns the :class:`LoopLogs`.

        ``reference_kernels=True`` also solves the FD kernel (``scheme``) for lambda_hat at
        each log time and records the source kernel's relative L2 error on the triangle.
        ``progress(steps_done)`` is called after every chunk.  ``layout`` (``layout="gpu"|"cpu"``,
        ``lanes=``) forces the chunk kernel's layout (the tests compare them).
        """
        steps = as_integer(steps, "steps", 0)
        source = self.source
        state = RunState(self, steps, **layout)
        source.prepare(self, state, np.arange(self.batch), 0)
        # a launch of no steps first: Taichi compiles the chunk kernel at its first call (and LLVM makes its
        # machine code at its first launch), so that compiling is timed apart from the steps (the compile
        # clock, compile_s in summary.json); it loads the plants into the lanes and stores them back as they are
        state.set_chunk(0, 0, final=False)
        state.launch()
        # chunk boundaries: a source refreshed on the host returns to Python every update_every steps
        chunk = source.every if source.refreshes_on_host else max(1, int(chunk_steps))
        done = 0
        while done < steps:
            end = min(steps, done + chunk)
            if source.refreshes_on_host:
                source.refresh(self, state, done)
            state.set_chunk(done, end, final=False)
            state.launch()
            done = end
            if progress is not None:
                progress(done)
        # the final evaluation and log entry, with the kernel of that step (a host refresh falls due there too)
        if source.refreshes_on_host and steps % source.every == 0:
            source.refresh(self, state, steps)
        state.set_chunk(steps, steps, final=True)
        state.launch()
        logs = state.logs(self.grid.dt)
        if reference_kernels:
            logs.kernel_error = self._kernel_errors(logs)
        return logs

    def start(self, **layout) -> LoopState:
        """A persistent :class:`LoopState` of these plants at their initial state (for stepping, not logging)."""
        return LoopState(self, **layout)

    def source_kernels(self, lambda_hat: np.ndarray, plants: np.ndarray) -> np.ndarray:
        """The kernels (len(plants), *kernel_shape) the source uses when the estimates of ``plants`` are ``lambda_hat``."""
        return self.source.kernels(self, lambda_hat, np.asarray(plants))

    def backend_kernels(self, lambda_hat: np.ndarray, plants: np.ndarray) -> np.ndarray:
        """Deprecated name of :meth:`source_kernels`."""
        deprecated("ClosedLoop.backend_kernels", "ClosedLoop.source_kernels")
        return self.source_kernels(lambda_hat, plants)

    def _kernel_errors(self, logs: LoopLogs) -> np.ndarray:
        """Relative L2 error of the source's kernel against the class's solver, at the log times (field plants)."""
        errors = np.full((len(logs.time), self.field_plants), np.nan)
        for entry in range(len(logs.time)):
            lambda_hat = logs.lambda_hat[entry]
            ok = np.flatnonzero(np.isfinite(lambda_hat).all(axis=1))
            if len(ok):
                errors[entry, ok] = self.plant.kernel_error(self.source_kernels(lambda_hat[ok], ok),
                                                            self.plant.solve(lambda_hat[ok], self.scheme))
        return errors
