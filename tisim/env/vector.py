"""``PDEVectorEnv``: B boundary-controlled plants of one scenario as a gymnasium ``VectorEnv``, any plant class.

Each slot b is one plant of the scenario's class (``plant.pde``): ``reaction_diffusion``, ``u_t =
u_xx + lambda_b(x) u``, ``u(0) = 0``, ``u(1) = U``, or ``transport``, ``u_t = u_x + beta_b(x) u(0,
t)``, ``u(1) = U``, stepped by the closed loop's Taichi kernel (:meth:`tisim.ClosedLoop.start`): one
launch per ``step`` (two for a split reward) advances every plant ``frame_skip`` plant steps
(``dt`` of the scenario each), the action held for all of them.  The named envs are presets of
this one class: :class:`ReactionDiffusionVectorEnv` (``tisim/ReactionDiffusion-v0``) and
:class:`tisim.env.transport.TransportVectorEnv` (``tisim/Transport-v0``, PDEControlGym's TransportPDE1D).

- **Action** (per slot, ``Box(low, high, (1,))``, ``action_bounds``): a boundary input added to the
  controller's U at every plant step.  ``controller``: ``"none"`` (U = action: open loop),
  ``"exact"`` (backstepping with the kernel of the true coefficient), ``"adaptive_fd"`` (the adaptive
  loop, kernel solved from the estimate every ``kernel.update_every`` steps) or ``"adaptive_neural"``
  (the kernel from a neural operator: ``model`` directory, or ``kernel_function``).  A zero
  action is the controller alone (``adaptive_fd``: the same bits as ``tisim.simulate``).
  Actions outside the bounds are clipped; a NaN or infinite action, or one of the wrong shape,
  raises :class:`tisim.errors.InputError`.
- **Observation**: u at every node (float32, N values) or at the nodes ``sensors``; the true
  coefficient is not observed (it is in ``info["lam"]`` for the slots reset by that call).
- **Initial state** (``u0_range``): None, the scenario's ``plant.u0``; ``(low, high)``, u(x, 0) = c,
  c uniform in the range, drawn per episode from the slot's own stream (``info["u0"]``).
- **Reward** (``reward``, :mod:`tisim.env.rewards`): ``"quadratic"``, ``-(||u||^2 + control_cost
  * U^2) * dt_control`` with ``||u||^2 = dx sum_j u_j^2`` and U = u(1) of the state at the end of
  the step, ``dt_control = frame_skip * dt``; or ``"tuned"``, PDEControlGym's TunedReward1D.
- **Termination**: the loop's divergence test (a non-finite state, or max |u| above
  ``output.divergence_bound``; also a non-finite neural kernel; for ``"tuned"`` also ||u|| >= the
  bound); the terminal observation and reward are clipped to +-divergence_bound (NaN counts as the
  bound), so they stay finite.  **Truncation** at ``grid.t_end`` (``frame_skip`` must divide its steps).
- **Autoreset** (``autoreset_mode``): ``NEXT_STEP`` (default: a done slot is reset by the next
  ``step``, which ignores its action and returns reward 0), ``SAME_STEP`` (reset in the same call;
  ``info["final_obs"]`` / ``info["final_info"]``) or ``DISABLED`` (reset with
  ``reset(options={"reset_mask": mask})``).  Each slot is reset alone, with a fresh plant from its
  own stream (:mod:`tisim.env.episodes`): ``reset(seed=s)`` starts episode 0 of every slot under
  ``s``; every later reset of slot b starts its next episode.  Without a seed the scenario's
  ``plant.seed`` is used.

Keyword arguments left None (``u0_range``: left "preset") take the preset's value (:attr:`PDEVectorEnv.PRESET`).  One plant:
``gymnasium.make("tisim/ReactionDiffusion-v0")`` (:class:`tisim.env.ReactionDiffusionEnv`).
"""

from __future__ import annotations

import gymnasium
import numpy as np
from gymnasium.vector import AutoresetMode, VectorEnv
from gymnasium.vector.utils import batch_space

from ..core.backend import ensure_initialized
from ..core.options import INT64_MAX, as_integer
from ..core.resources import require_memory
from ..errors import InputError, UseAfterClose
from ..loop.closed_loop import loop_memory_per_plant
from ..loop.plants import DEFAULT_PLANT, plant_class
from ..loop.scenario import resolve, steps_of
from ..loop.simulate import build_loop
from ..loop.sources import source_of
from .episodes import episode_draws
from .rewards import reward_of

__all__ = ["CONTROLLERS", "PDEVectorEnv", "ReactionDiffusionVectorEnv", "autoreset_mode_of", "env_memory_estimate"]

#: Controller name -> the closed loop's kernel source (kernel.source).
CONTROLLERS = {"none": "open", "adaptive_fd": "fd", "adaptive_neural": "neural", "exact": "exact"}


def env_memory_estimate(config: dict, num_envs: int) -> int:
    """Bytes ``num_envs`` slots of a resolved scenario allocate: the loop's state, lane fields and
    stored kernels (:func:`tisim.loop.closed_loop.loop_memory_per_plant`, no logs), the true and
    reset coefficients, the initial states, the observation and the per-slot bookkeeping, from the
    configuration alone."""
    nx, kernel = config["grid"]["nx"], config["kernel"]
    source = source_of(kernel["source"], update_every=kernel["update_every"], estimate=True)
    pde = plant_class(config["plant"].get("pde", DEFAULT_PLANT))
    loop = loop_memory_per_plant(nx, 1, components=pde.components, stored_bytes=source.memory_per_plant(cells=pde.cells(nx)),
                                 field_fraction=0.0)
    return num_envs * (loop + 8 * 5 * nx + 4 * nx + 64)


def autoreset_mode_of(value) -> AutoresetMode:
    """An :class:`AutoresetMode` from itself, its value ("NextStep") or its name ("next_step")."""
    if isinstance(value, AutoresetMode):
        return value
    for mode in AutoresetMode:
        if str(value).lower() in (mode.value.lower(), mode.name.lower()):
            return mode
    raise InputError(f"autoreset_mode must be one of {[m.name for m in AutoresetMode]}, got {value!r}")


def _check_range(value, name: str) -> tuple[float, float] | None:
    if value is None:
        return None
    try:
        low, high = (float(v) for v in value)
    except (TypeError, ValueError):
        raise InputError(f"{name} must be (low, high) or None, got {value!r}") from None
    if not (np.isfinite(low) and np.isfinite(high) and low <= high):
        raise InputError(f"{name} must be finite with low <= high, got {value!r}")
    return low, high


class PDEVectorEnv(VectorEnv):
    """``num_envs`` boundary-controlled plants of any class stepped in one Taichi launch (see the module doc).

    ``PLANT``: the plant class a preset requires of its scenario (None: any); ``PRESET``: the values of
    the keyword arguments left None.
    """

    metadata = {"autoreset_mode": AutoresetMode.NEXT_STEP, "render_modes": []}
    PLANT: str | None = None
    PRESET = {"scenario": "seed", "frame_skip": 100, "action_bounds": (-50.0, 50.0), "reward": "quadratic",
              "u0_range": None}

    def __init__(self, num_envs: int = 1, *, scenario=None, frame_skip: int | None = None, controller: str = "none",
                 reward=None, control_cost: float | None = None, action_bounds=None, u0_range="preset", sensors=None,
                 autoreset_mode=AutoresetMode.NEXT_STEP, overrides: dict | None = None, model=None,
                 kernel_function=None, render_mode: str | None = None) -> None:
        preset = type(self).PRESET
        scenario = preset["scenario"] if scenario is None else scenario
        frame_skip = preset["frame_skip"] if frame_skip is None else frame_skip
        action_bounds = preset["action_bounds"] if action_bounds is None else action_bounds
        u0_range = preset["u0_range"] if isinstance(u0_range, str) and u0_range == "preset" else u0_range
        num_envs = as_integer(num_envs, "num_envs", 1, INT64_MAX)
        if controller not in CONTROLLERS:
            raise InputError(f"unknown controller {controller!r}; expected one of {list(CONTROLLERS)}")
        frame_skip = as_integer(frame_skip, "frame_skip", 1, INT64_MAX)
        if render_mode is not None:
            raise InputError(f"render_mode {render_mode!r} is not supported (record episodes with tisim.viz)")
        self.reward = reward_of(preset["reward"] if reward is None else reward, control_cost)
        self.control_cost = getattr(self.reward, "control_cost", 0.0)
        self.u0_range = _check_range(u0_range, "u0_range")
        self.num_envs, self.frame_skip, self.controller = int(num_envs), int(frame_skip), controller
        self.metadata = {**type(self).metadata, "autoreset_mode": autoreset_mode_of(autoreset_mode)}
        self.autoreset_mode = self.metadata["autoreset_mode"]
        self.config = config = self._configure(scenario, self.num_envs, overrides, controller, model,
                                               kernel_function)
        steps = steps_of(config)
        if steps % self.frame_skip:
            raise InputError(f"frame_skip = {frame_skip} must divide the episode's {steps} plant steps "
                             f"(grid.t_end / grid.dt)")
        self.episode_steps = steps // self.frame_skip
        self.dt_control = self.frame_skip * config["grid"]["dt"]
        require_memory(env_memory_estimate(config, self.num_envs), f"an environment of {self.num_envs} plant(s)",
                       "lower num_envs (or run several environments one after another)")
        ensure_initialized()
        loop, _, _ = build_loop(config, kernel_function, log_every=steps or 1, field_plants=0)
        self.loop, self.state = loop, loop.start(outputs=True)
        self.dx, self.bound = loop.grid.dx, loop.divergence_bound
        self._spaces(loop.grid.nx, sensors, action_bounds)
        batch = self.num_envs
        self._seeds = np.full(batch, config["plant"]["seed"], dtype=np.int64)
        self._episodes = np.full(batch, -1, dtype=np.int64)  # the episode each slot runs (-1: none yet)
        self._elapsed = np.zeros(batch, dtype=np.int64)
        self._pending = np.zeros(batch, dtype=bool)  # NEXT_STEP: done last call, reset by this one
        self._u0 = self.state.u.copy()  # each slot's initial state this episode
        self._started = False
        self._tracker = self.reward.tracker(batch, self.frame_skip, steps, self.bound)
        # what every step's launch reads besides the state: (cost, dt_control, bound, reward form, every node observed)
        self._env_params = np.array([self.control_cost, self.dt_control, self.bound, self.reward.form,
                                     float(self.sensors is None)], dtype=loop.lam.dtype)

    def _configure(self, scenario, plants, overrides, controller, model, kernel_function) -> dict:
        """The resolved scenario with the controller's kernel source (and the model directory for neural)."""
        config = resolve(scenario, plants=plants, overrides=overrides)
        pde = config["plant"]["pde"]
        if self.PLANT is not None and pde != self.PLANT:
            raise InputError(f"{type(self).__name__} steps {self.PLANT} plants, but the scenario's plant.pde is"
                             f" {pde!r}; use PDEVectorEnv (any class) or the {pde} env")
        if controller == "adaptive_neural":
            config["kernel"]["model"] = model or config["kernel"]["model"]
            if kernel_function is None and not config["kernel"]["model"]:
                raise InputError("controller 'adaptive_neural' needs model= (a model directory) or kernel_function=")
        config["kernel"]["source"] = CONTROLLERS[controller]
        return config

    def _spaces(self, nx: int, sensors, action_bounds) -> None:
        self.sensors = None if sensors is None else self._check_sensors(sensors, nx)
        low, high = self._check_bounds(action_bounds)
        self.single_action_space = gymnasium.spaces.Box(low, high, shape=(1,), dtype=np.float32)
        width = nx if self.sensors is None else len(self.sensors)
        self.single_observation_space = gymnasium.spaces.Box(-self.bound, self.bound, shape=(width,),
                                                             dtype=np.float32)
        self.action_space = batch_space(self.single_action_space, self.num_envs)
        self.observation_space = batch_space(self.single_observation_space, self.num_envs)
        self._low, self._high = float(low), float(high)
        self._sensors = (np.arange(nx) if self.sensors is None else self.sensors).astype(np.int32)

    @staticmethod
    def _check_sensors(sensors, nx: int) -> np.ndarray:
        indices = np.asarray(sensors)
        if indices.ndim != 1 or indices.size == 0 or not np.issubdtype(indices.dtype, np.integer):
            raise InputError(f"sensors must be a non-empty list of node indices, got {sensors!r}")
        if indices.min() < 0 or indices.max() >= nx:
            raise InputError(f"sensors must be node indices in [0, {nx - 1}], got {indices.tolist()}")
        return indices.astype(np.int64)

    @staticmethod
    def _check_bounds(bounds) -> tuple[float, float]:
        try:
            low, high = (float(v) for v in bounds)
        except (TypeError, ValueError):
            raise InputError(f"action_bounds must be (low, high), got {bounds!r}") from None
        if not (np.isfinite(low) and np.isfinite(high) and low < high):
            raise InputError(f"action_bounds must be finite with low < high, got {bounds!r}")
        return low, high

    # ---- the gymnasium API -------------------------------------------------------------------------

    def reset(self, *, seed=None, options: dict | None = None):
        """Reset every slot (or those in ``options["reset_mask"]``); returns (observations, info).

        ``seed``: an int (every slot starts episode 0 under it), a list of one per slot, or None
        (each reset slot starts its next episode; the first reset uses the scenario's ``plant.seed``).
        ``info["lam"]`` (B, N) holds the true coefficient of the reset slots (mask ``info["_lam"]``),
        and with ``u0_range`` ``info["u0"]`` (B,) their initial level.
        """
        self._check_open("reset")
        checked = None if seed is None else [as_integer(s, "seed", 0, INT64_MAX)
                                             for s in np.ravel(np.asarray(seed, dtype=object))]
        super().reset(seed=checked[0] if checked and np.ndim(seed) == 0 else None)  # a Python int (the one schema)
        mask = np.ones(self.num_envs, dtype=bool)
        if options and "reset_mask" in options:
            mask = np.asarray(options["reset_mask"])
            if mask.dtype != bool and not (mask.dtype.kind in "iu" and np.isin(mask, (0, 1)).all()):
                raise InputError(f"options['reset_mask'] must be booleans (or 0 / 1), one per slot; got"
                                 f" {mask.ravel().tolist()[:8]}")
            mask = mask.astype(bool)
            if mask.shape != (self.num_envs,):
                raise InputError(f"options['reset_mask'] must have shape ({self.num_envs},), got {mask.shape}")
        if seed is not None:
            seeds = np.broadcast_to(np.asarray(seed, dtype=np.int64), (self.num_envs,)) if np.ndim(seed) == 0 \
                else np.asarray(seed, dtype=np.int64)
            if seeds.shape != (self.num_envs,) or (seeds < 0).any():
                raise InputError(f"seed must be a non-negative int or a list of {self.num_envs}, got {seed!r}")
            self._seeds[mask] = seeds[mask]
            self._episodes[mask] = -1
        info = self._reset_slots(np.flatnonzero(mask))
        self._pending[mask] = False
        self._started = True
        return self._observe(), info

    def step(self, actions):
        """Advance every slot ``frame_skip`` plant steps with its action held; the gymnasium 5-tuple."""
        self._check_open("step")
        if not self._started:
            raise gymnasium.error.ResetNeeded("call reset() before step()")
        state, pending, batch = self.state, self._pending, self.num_envs
        self._check_actions(actions, state.inputs)
        # the outputs are the caller's (a learner keeps them): fresh, unfilled; the launch writes each once.
        # Every real one in the run's precision: the fast launcher keeps the first call's signature.
        real = self._env_params.dtype
        observations = np.empty((batch, len(self._sensors)), dtype=np.float32)
        values, effort, mids = np.empty(batch, dtype=real), np.empty(batch, dtype=real), None
        done = np.empty(batch, dtype=np.uint8)
        split = self._tracker.split
        if split is not None:  # the reward's lagged norm falls inside the step: stop there once
            mids, first = np.empty(batch, dtype=real), np.empty(batch, dtype=real)
            state.advance(split, (observations, mids, done, self._sensors, self._env_params, first))
        state.advance(self.frame_skip - (split or 0), (observations, values, done, self._sensors, self._env_params,
                                                       effort))
        if split is not None:
            effort += first
        self._elapsed += 1
        rewards, terminated = self._tracker.finish(values, mids, effort, self._elapsed, self.episode_steps,
                                                   done.view(bool))
        truncated = (self._elapsed >= self.episode_steps) & ~terminated
        info: dict = {}
        if pending.any():  # NEXT_STEP: the slots done last call start their next episode instead
            slots = np.flatnonzero(pending)
            info = self._reset_slots(slots)
            observations[slots] = self._observe(slots)
            rewards[slots], terminated[slots], truncated[slots] = 0.0, False, False
        done = terminated | truncated
        if self.autoreset_mode == AutoresetMode.NEXT_STEP:
            self._pending = done
        elif self.autoreset_mode == AutoresetMode.SAME_STEP and done.any():
            slots = np.flatnonzero(done)
            final = np.full(self.num_envs, None, dtype=object)
            for b in slots:
                final[b] = observations[b].copy()
            info = {**self._reset_slots(slots), "final_obs": final, "_final_obs": done.copy(),
                    "final_info": {}, "_final_info": done.copy()}
            observations[slots] = self._observe(slots)
        return observations, rewards, terminated, truncated, info

    def close_extras(self, **kwargs) -> None:
        self.state = None

    def _check_open(self, call: str) -> None:
        if self.state is None:
            raise UseAfterClose(f"{call}() on a closed environment: make a new {type(self).__name__}")

    # ---- internals ---------------------------------------------------------------------------------

    @property
    def lam(self) -> np.ndarray:
        """(B, N) the true coefficient (lambda, or beta) of each slot's current episode (not observed)."""
        return self.state.lam

    @property
    def lambda_hat(self) -> np.ndarray:
        """(B, N) each slot's current estimate (the adaptive controllers'; lambda_hat0 or lambda otherwise)."""
        return self.state.lambda_hat

    @property
    def initial_state(self) -> np.ndarray:
        """(B, N) each slot's initial state u(x, 0) this episode."""
        return self._u0.copy()

    @property
    def episodes(self) -> np.ndarray:
        """(B,) the episode number each slot is running (under its seed)."""
        return self._episodes.copy()

    def _check_actions(self, actions, out: np.ndarray) -> None:
        """The actions, checked and clipped to the bounds, into ``out`` (B,) (no copy of a float array)."""
        values = actions
        if not (isinstance(actions, np.ndarray) and actions.dtype.kind == "f"):
            try:
                values = np.asarray(actions)
            except (TypeError, ValueError):
                values = np.asarray(None)
            if values.dtype.kind not in "fiu":  # text, complex, bools, objects: never cast (a part dropped)
                raise InputError(f"actions must be real numbers (float or int), shape ({self.num_envs}, 1), got"
                                 f" {type(actions).__name__} of dtype {values.dtype}")
            values = values.astype(np.float64)
        if values.shape not in ((self.num_envs, 1), (self.num_envs,)):
            raise InputError(f"actions must have shape ({self.num_envs}, 1) (or ({self.num_envs},)), got {values.shape}")
        values = values.reshape(self.num_envs)
        if not np.isfinite(np.add.reduce(values, dtype=np.float64)) and not np.isfinite(values).all():
            bad = np.flatnonzero(~np.isfinite(values))  # (a float64 sum overflows only for finite actions near 1e308)
            raise InputError(f"actions must be finite; slot(s) {bad.tolist()[:10]} got {values[bad].tolist()[:10]}")
        np.clip(values, self._low, self._high, out=out)

    def _reset_slots(self, slots: np.ndarray) -> dict:
        """Start the next episode of ``slots`` (a fresh plant each); returns the info with their coefficient."""
        if not slots.size:
            return {}
        self._episodes[slots] += 1
        lam, levels = episode_draws(self.config, self._seeds[slots], slots, self._episodes[slots], self.u0_range)
        if levels is None:
            self._u0[slots] = self.state.reset_plants(slots, lam)
        else:
            self._u0[slots] = self.state.reset_plants(slots, lam, np.repeat(levels[:, None], self._u0.shape[1], axis=1))
        self._tracker.start(slots, self._u0[slots])
        self._elapsed[slots] = 0
        present = np.zeros(self.num_envs, dtype=bool)
        present[slots] = True
        full = np.zeros((self.num_envs, lam.shape[1]))
        full[slots] = lam
        info = {"lam": full, "_lam": present}
        if levels is not None:
            info["u0"], info["_u0"] = np.zeros(self.num_envs), present.copy()
            info["u0"][slots] = levels
        return info

    def _observe(self, slots=None) -> np.ndarray:
        """Every slot's observation now, or (``slots``, just reset) their initial ones."""
        u = self.state.u if slots is None else self._u0[slots]
        return (u if self.sensors is None else u[:, self.sensors]).astype(np.float32)


class ReactionDiffusionVectorEnv(PDEVectorEnv):
    """Reaction-diffusion plants (``tisim/ReactionDiffusion-v0``): the ``seed`` scenario, frame_skip 100,
    actions in +-50, the quadratic reward (control_cost 0.1), u0 the scenario's.

    Good values: ``ReactionDiffusionVectorEnv(64, scenario="seed", frame_skip=100, controller="adaptive_fd")``.
    """

    PLANT = "reaction_diffusion"
