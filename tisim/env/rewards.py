"""The environments' rewards (``reward=`` of :class:`tisim.env.PDEVectorEnv`), per slot.

**quadratic** (:class:`QuadraticReward`, the reaction-diffusion env's)::

    r = -(||u||^2 + control_cost U^2) dt_control,   ||u||^2 = dx sum_j u_j^2 (every node),

U = u(1) of the state at the end of the step; computed in the launch
(:func:`tisim.loop.plain.env_outputs`).

**tuned** (:class:`TunedReward1D`, the transport env's): PDEControlGym's ``TunedReward1D``
(``pde_control_gym/src/rewards/tuned_reward_1d.py``) as its ``TransportPDE1D.step`` calls it.  With
n = k frame_skip the plant step at the end of env step k, nt = the episode's plant steps
(``grid.t_end / grid.dt``: PDEControlGym's examples pass ``int(round(T/dt))``), ``|v|`` the
Euclidean norm over every node (``np.linalg.norm``, no dx) and u_{N-1}^m = u(1) at plant step m::

    r = terminate_reward - (sum_{m=0}^{n} |u_{N-1}^m|) / 1000 - |u^n|   the last step (n = nt), |u^n| < 20
    r = truncate_penalty (nt - n)                                       the state diverged
    r = |u^{n - lag}| - |u^n|                                           otherwise

- ``lag`` = 100 plant steps: theirs is ``int(1 / control_sample_rate)`` with the reward's default
  ``control_sample_rate = 0.01`` (``TransportPDE1D.step`` does not pass its own 0.1), so the
  decrease is over the last 0.01 time units at dt = 1e-4, not over the whole control period;
  |u^m| = 0 for m < 0 (their state history's rows not yet written are zeros).  The sum runs over
  the initial state's u(1) and every plant step's boundary value U (with a controller, U changes
  at every plant step: the launch sums |U|, ``EnvArrays.effort``).
- Their defaults in the examples: ``truncate_penalty = -1e3``, ``terminate_reward = 3e2``
  (``TunedReward1D(int(round(T/dt)), -1e3, 3e2)``; the class's own defaults are -1e-4 and 1e2).
- Flags: their "terminate" is the time limit, here ``truncated``; their "truncate"
  (``limit_pde_state_size``: |u| >= ``max_state_value`` = 1e10) is here ``terminated``: |u^n| >=
  ``output.divergence_bound`` (the transport preset sets 1e10), or the loop stopped the plant (max
  |u| above the bound or a non-finite state during the step; its state clipped to +-bound, so the
  figures stay finite).  Divergence is tested before the terminal reward (they test the time limit
  first; the two orders differ only for a plant stopped with |u| < 20, as by a kernel failure).
- Their state is float32 and their grid has ``int(round(X/dx))`` = 100 nodes with the stencil's dx
  = 0.01; here the run's precision and N = 101 nodes on [0, 1] (dx = 0.01).

|u^n| comes out of the launch (``env_params`` form 1: the norm instead of the quadratic reward); at
a ``lag`` that is not a multiple of ``frame_skip`` the step is two launches, split where the lagged
norm falls, and each slot keeps the norms it still needs (``lag // frame_skip + 1`` of them).
"""

from __future__ import annotations

import numpy as np

from ..core.options import INT64_MAX, as_integer
from ..errors import InputError

__all__ = ["QuadraticReward", "TunedReward1D", "reward_of", "REWARDS"]


class QuadraticReward:
    """-(||u||^2 + control_cost U^2) dt_control (the module doc), computed in the launch."""

    name, form = "quadratic", 0

    def __init__(self, control_cost: float = 0.1) -> None:
        if isinstance(control_cost, bool) or not (isinstance(control_cost, (int, float)) and np.isfinite(control_cost)
                                                  and control_cost >= 0):
            raise InputError(f"control_cost must be a finite number >= 0, got {control_cost!r}")
        self.control_cost = float(control_cost)

    def tracker(self, num_envs: int, frame_skip: int, steps: int, bound: float) -> _QuadraticTracker:
        return _QuadraticTracker()


class _QuadraticTracker:
    split = None  # one launch a step

    def start(self, slots: np.ndarray, u0: np.ndarray) -> None:
        pass

    def finish(self, values, mids, effort, elapsed, episode_steps, stopped):
        return values, stopped


class TunedReward1D:
    """PDEControlGym's TunedReward1D (the module doc's formula); defaults are their examples' values."""

    name, form = "tuned", 1
    #: their hard-coded terms: the terminal reward needs |u| below this, and sum |u(1)| is divided by this
    NORM_LIMIT, EFFORT_SCALE = 20.0, 1000.0

    def __init__(self, truncate_penalty: float = -1e3, terminate_reward: float = 3e2, lag: int = 100) -> None:
        for name, value in (("truncate_penalty", truncate_penalty), ("terminate_reward", terminate_reward)):
            if isinstance(value, bool) or not (isinstance(value, (int, float)) and np.isfinite(value)):
                raise InputError(f"{name} must be a finite number, got {value!r}")
        lag = as_integer(lag, "lag (plant steps)", 1, INT64_MAX)
        self.truncate_penalty, self.terminate_reward, self.lag = float(truncate_penalty), float(terminate_reward), int(lag)

    def tracker(self, num_envs: int, frame_skip: int, steps: int, bound: float) -> _TunedTracker:
        return _TunedTracker(self, num_envs, frame_skip, steps, bound)


class _TunedTracker:
    """Each slot's norms still needed for the lagged term and its sum |u(1)| since its reset.

    lag = q frame_skip + r: the lagged state of env step k is the end of step k - q (r = 0: one launch a
    step) or ``split = frame_skip - r`` plant steps into step k - q (two launches a step).  Every slot
    steps at once, so one counter ``count`` of steps indexes the ring: ``history[count % (q + 1), b]``
    holds that norm of slot b's current step (a contiguous row a step); a slot's step 0 (its reset)
    holds |u0| (r = 0) or 0, and the rest of its column is zeroed then: before its episode."""

    def __init__(self, spec: TunedReward1D, num_envs: int, frame_skip: int, steps: int, bound: float) -> None:
        self.spec, self.frame_skip, self.steps, self.bound = spec, frame_skip, steps, bound
        self.q, r = divmod(spec.lag, frame_skip)
        self.split = frame_skip - r if r else None
        self.history = np.zeros((self.q + 1, num_envs))
        self.effort = np.zeros(num_envs)
        self.count = 0

    def start(self, slots: np.ndarray, u0: np.ndarray) -> None:
        """Slots ``slots`` begin an episode at the states ``u0`` (len(slots), N)."""
        self.history[:, slots] = 0.0
        if self.split is None:
            self.history[self.count % (self.q + 1), slots] = np.linalg.norm(u0, axis=1)
        self.effort[slots] = np.abs(u0[:, -1])

    def finish(self, norms, mids, effort, elapsed, episode_steps, stopped):
        """(rewards, terminated) of a step from the launch's norms |u^n| (and, split, the mid-step ones),
        its sum |U| and each slot's steps done since its reset (``elapsed``, this one counted)."""
        spec, depth = self.spec, self.q + 1
        self.effort += effort
        self.count += 1
        if depth == 1:
            lagged = norms if mids is None else mids
        else:
            self.history[self.count % depth] = norms if mids is None else mids
            lagged = self.history[(self.count - self.q) % depth]
        rewards = np.subtract(lagged, norms, dtype=np.float64)  # float64 in either precision
        diverged = stopped | ~(norms < self.bound)
        last = (elapsed >= episode_steps) & (norms < spec.NORM_LIMIT) & ~diverged
        if last.any():
            rewards[last] = spec.terminate_reward - self.effort[last] / spec.EFFORT_SCALE - norms[last]
        if diverged.any():
            rewards[diverged] = spec.truncate_penalty * (self.steps - elapsed[diverged] * self.frame_skip)
        return rewards, diverged


#: ``reward=`` by name.
REWARDS = {"quadratic": QuadraticReward, "tuned": TunedReward1D}


def reward_of(reward, control_cost) -> QuadraticReward | TunedReward1D:
    """The reward ``reward`` (a name of :data:`REWARDS` or an instance); ``control_cost`` (None: 0.1) is
    the quadratic reward's and refused beside another."""
    if isinstance(reward, str) and reward == "quadratic":
        return QuadraticReward(0.1 if control_cost is None else control_cost)
    if control_cost is not None:
        raise InputError(f"control_cost is the quadratic reward's (reward='quadratic'); drop it for reward {reward!r}")
    if isinstance(reward, str):
        if reward not in REWARDS:
            raise InputError(f"unknown reward {reward!r}; expected one of {list(REWARDS)} (or an instance)")
        return REWARDS[reward]()
    if not isinstance(reward, (QuadraticReward, TunedReward1D)):
        raise InputError(f"reward must be one of {list(REWARDS)} or an instance of their classes, got {reward!r}")
    return reward
