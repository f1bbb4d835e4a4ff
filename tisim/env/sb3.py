"""``Sb3VecEnv``: a Stable-Baselines3 ``VecEnv`` over a gymnasium ``VectorEnv`` of :mod:`tisim.env`.

SB3 2.x takes its own ``VecEnv``, not a gymnasium ``VectorEnv``.  This adapter gives SB3 the
semantics it expects: a done slot is reset in the same ``step_wait`` (its observation is the next
episode's first one), the last observation of the finished episode is in
``infos[b]["terminal_observation"]`` and ``infos[b]["TimeLimit.truncated"]`` says a time limit
ended it.  It works over a ``SAME_STEP`` environment (reading ``info["final_obs"]``) and over a
``NEXT_STEP`` or ``DISABLED`` one (resetting the done slots with ``reset(options={"reset_mask": ...})``).
SB3's ``seed(s)`` takes effect at the next ``reset`` as ``reset(seed=s)``.
"""

from __future__ import annotations

import numpy as np
from gymnasium.vector import AutoresetMode
from stable_baselines3.common.vec_env import VecEnv

__all__ = ["Sb3VecEnv"]


class Sb3VecEnv(VecEnv):
    """Stable-Baselines3 view of ``vector_env`` (a :class:`~tisim.env.ReactionDiffusionVectorEnv`)."""

    def __init__(self, vector_env) -> None:
        self.vector_env = vector_env
        self._actions = None
        super().__init__(vector_env.num_envs, vector_env.single_observation_space, vector_env.single_action_space)

    def reset(self):
        seed = self._seeds[0]
        observations, info = self.vector_env.reset(seed=seed, options=None)
        self._reset_seeds()
        self._reset_options()
        lam = info.get("lam")
        self.reset_infos = [{} if lam is None else {"lam": lam[b]} for b in range(self.num_envs)]
        return observations

    def step_async(self, actions: np.ndarray) -> None:
        self._actions = np.asarray(actions).reshape(self.num_envs, -1)

    def step_wait(self):
        env = self.vector_env
        observations, rewards, terminated, truncated, info = env.step(self._actions)
        dones = terminated | truncated
        infos = [{} for _ in range(self.num_envs)]
        if dones.any():
            slots = np.flatnonzero(dones)
            if env.metadata.get("autoreset_mode") == AutoresetMode.SAME_STEP:
                finals = info["final_obs"]
            else:
                finals = observations.copy()
                fresh, _ = env.reset(options={"reset_mask": dones})
                observations[slots] = fresh[slots]
            for b in slots:
                infos[b]["terminal_observation"] = finals[b]
                infos[b]["TimeLimit.truncated"] = bool(truncated[b] and not terminated[b])
        return observations, rewards.astype(np.float32), dones, infos

    def close(self) -> None:
        self.vector_env.close()

    def get_attr(self, attr_name: str, indices=None) -> list:
        value = getattr(self.vector_env, attr_name)
        return [value for _ in self._get_indices(indices)]

    def set_attr(self, attr_name: str, value, indices=None) -> None:
        setattr(self.vector_env, attr_name, value)

    def env_method(self, method_name: str, *method_args, indices=None, **method_kwargs) -> list:
        method = getattr(self.vector_env, method_name)
        return [method(*method_args, **method_kwargs) for _ in self._get_indices(indices)]

    def env_is_wrapped(self, wrapper_class, indices=None) -> list[bool]:
        return [False for _ in self._get_indices(indices)]

    def get_images(self):
        return [None for _ in range(self.num_envs)]
