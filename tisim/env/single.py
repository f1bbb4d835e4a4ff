"""One plant as a plain ``gymnasium.Env`` (what ``gymnasium.make`` builds): :class:`PDEEnv` and its presets
:class:`ReactionDiffusionEnv` (``tisim/ReactionDiffusion-v0``) and :class:`TransportEnv` (``tisim/Transport-v0``).

A thin view of a one-slot vector env (:class:`~tisim.env.vector.PDEVectorEnv` or its preset) with
autoreset disabled: the same dynamics, reward, termination, truncation and seeding (this plant is slot 0).
"""

from __future__ import annotations

import gymnasium
import numpy as np
from gymnasium.vector import AutoresetMode

from ..errors import InputError
from .transport import TransportVectorEnv
from .vector import PDEVectorEnv, ReactionDiffusionVectorEnv

__all__ = ["PDEEnv", "ReactionDiffusionEnv", "TransportEnv"]


class PDEEnv(gymnasium.Env):
    """One boundary-controlled plant; keyword arguments as its :attr:`VECTOR` class's.

    ``info["lam"]`` (N,) after ``reset`` is the episode's true coefficient (and ``info["u0"]`` its
    initial level, where the env draws one).
    """

    metadata = {"render_modes": []}
    VECTOR = PDEVectorEnv

    def __init__(self, **kwargs) -> None:
        kwargs.pop("autoreset_mode", None)
        self.vector = self.VECTOR(1, autoreset_mode=AutoresetMode.DISABLED, **kwargs)
        self.observation_space = self.vector.single_observation_space
        self.action_space = self.vector.single_action_space
        self.render_mode = None

    def reset(self, *, seed: int | None = None, options: dict | None = None):
        super().reset(seed=seed)
        observations, info = self.vector.reset(seed=seed, options=options)
        return observations[0], {key: value[0] for key, value in info.items() if not key.startswith("_")}

    def step(self, action):
        action = np.asarray(action)
        if action.dtype.kind not in "fiu":  # text, complex, bools, objects: never cast
            raise InputError(f"action must be a real number (float or int), shape (1,), got dtype {action.dtype}")
        if action.shape not in ((1,), ()):
            raise gymnasium.error.InvalidAction(f"action must have shape (1,), got {action.shape}")
        observations, rewards, terminated, truncated, _ = self.vector.step(action.reshape(1, 1))
        return observations[0], float(rewards[0]), bool(terminated[0]), bool(truncated[0]), {}

    @property
    def lam(self) -> np.ndarray:
        """(N,) the episode's true coefficient."""
        return self.vector.lam[0]

    def close(self) -> None:
        self.vector.close()


class ReactionDiffusionEnv(PDEEnv):
    """One reaction-diffusion plant; keyword arguments as :class:`ReactionDiffusionVectorEnv`'s."""

    VECTOR = ReactionDiffusionVectorEnv


class TransportEnv(PDEEnv):
    """One transport plant, PDEControlGym's TransportPDE1D preset; keyword arguments as
    :class:`~tisim.env.transport.TransportVectorEnv`'s."""

    VECTOR = TransportVectorEnv
