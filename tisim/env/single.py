"""``ReactionDiffusionEnv``: one plant as a plain ``gymnasium.Env`` (what ``gymnasium.make`` builds).

A thin view of a one-slot :class:`~tisim.env.vector.ReactionDiffusionVectorEnv` with autoreset
disabled: the same dynamics, reward, termination, truncation and seeding (this plant is slot 0).
"""

from __future__ import annotations

import gymnasium
import numpy as np
from gymnasium.vector import AutoresetMode

from .vector import ReactionDiffusionVectorEnv

__all__ = ["ReactionDiffusionEnv"]


class ReactionDiffusionEnv(gymnasium.Env):
    """One boundary-controlled plant; keyword arguments as :class:`ReactionDiffusionVectorEnv`'s.

    ``info["lam"]`` (N,) after ``reset`` is the episode's true lambda.
    """

    metadata = {"render_modes": []}

    def __init__(self, **kwargs) -> None:
        kwargs.pop("autoreset_mode", None)
        self.vector = ReactionDiffusionVectorEnv(1, autoreset_mode=AutoresetMode.DISABLED, **kwargs)
        self.observation_space = self.vector.single_observation_space
        self.action_space = self.vector.single_action_space
        self.render_mode = None
        self._first = True

    def reset(self, *, seed: int | None = None, options: dict | None = None):
        super().reset(seed=seed)
        observations, info = self.vector.reset(seed=seed, options=options)
        return observations[0], {"lam": info["lam"][0]}

    def step(self, action):
        action = np.asarray(action, dtype=np.float64)
        if action.shape not in ((1,), ()):
            raise gymnasium.error.InvalidAction(f"action must have shape (1,), got {action.shape}")
        observations, rewards, terminated, truncated, _ = self.vector.step(action.reshape(1, 1))
        return observations[0], float(rewards[0]), bool(terminated[0]), bool(truncated[0]), {}

    @property
    def lam(self) -> np.ndarray:
        """(N,) the episode's true lambda."""
        return self.vector.lam[0]

    def close(self) -> None:
        self.vector.close()
