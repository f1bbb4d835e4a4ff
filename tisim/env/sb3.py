"""``Sb3VecEnv``: a Stable-Baselines3 ``VecEnv`` over a gymnasium ``VectorEnv`` of :mod:`tisim.env`.

SB3 2.x takes its own ``VecEnv``, not a gymnasium ``VectorEnv``.  This adapter gives SB3 the
semantics it expects: a done slot is reset in the same ``step_wait`` (its observation is the next
episode's first one), the last observation of the finished episode is in
``infos[b]["terminal_observation"]`` and ``infos[b]["TimeLimit.truncated"]`` says a time limit
ended it.  It works over a ``SAME_STEP`` environment (reading ``info["final_obs"]``) and over a
``NEXT_STEP`` or ``DISABLED`` one (resetting the done slots with ``reset(options={"reset_mask": ...})``).
SB3's ``seed(s)`` takes effect at the next ``reset`` as ``reset(seed=s)``.

``indices`` (SB3's per-slot selection) is honoured: ``env_method("reset", indices=[0])`` resets
slot 0 only (returning its ``(observation, info)``, as SB3's ``DummyVecEnv`` does), ``get_attr``
and ``set_attr`` of a per-slot attribute (an array with one row per slot) read and write the
chosen rows.  What cannot act on some slots only (a method or attribute of the whole batch) is
refused for a subset instead of being applied to every slot.  After ``close()`` every call is
refused with :class:`~tisim.errors.UseAfterClose`.
"""

from __future__ import annotations

import numpy as np
from gymnasium.vector import AutoresetMode
from stable_baselines3.common.vec_env import VecEnv

from ..errors import InputError, UseAfterClose

__all__ = ["Sb3VecEnv"]


class Sb3VecEnv(VecEnv):
    """Stable-Baselines3 view of ``vector_env`` (a :class:`~tisim.env.PDEVectorEnv` or one of its presets)."""

    def __init__(self, vector_env) -> None:
        self.vector_env = vector_env
        self._actions = None
        super().__init__(vector_env.num_envs, vector_env.single_observation_space, vector_env.single_action_space)

    def _open(self):
        if self.vector_env is None:
            raise UseAfterClose("this Sb3VecEnv is closed; make a new one (Sb3VecEnv(PDEVectorEnv(...)))")
        return self.vector_env

    def _slots(self, indices) -> list[int]:
        slots = [int(i) for i in self._get_indices(indices)]
        wrong = [i for i in slots if not 0 <= i < self.num_envs]
        if wrong:
            raise InputError(f"indices {wrong} are not slots of this {self.num_envs}-slot environment")
        return slots

    def _per_slot(self, value) -> bool:
        return isinstance(value, np.ndarray) and value.ndim >= 1 and value.shape[0] == self.num_envs

    def reset(self):
        env = self._open()
        seed = self._seeds[0]
        observations, info = env.reset(seed=seed, options=None)
        self._reset_seeds()
        self._reset_options()
        lam = info.get("lam")
        self.reset_infos = [{} if lam is None else {"lam": lam[b]} for b in range(self.num_envs)]
        return observations

    def step_async(self, actions: np.ndarray) -> None:
        self._open()
        self._actions = np.asarray(actions).reshape(self.num_envs, -1)

    def step_wait(self):
        env = self._open()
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
        if self.vector_env is not None:
            self.vector_env.close()
            self.vector_env = None

    def get_attr(self, attr_name: str, indices=None) -> list:
        value = getattr(self._open(), attr_name)
        slots = self._slots(indices)
        return [value[b] for b in slots] if self._per_slot(value) else [value for _ in slots]

    def set_attr(self, attr_name: str, value, indices=None) -> None:
        env, slots = self._open(), self._slots(indices)
        if sorted(set(slots)) == list(range(self.num_envs)):
            current = getattr(env, attr_name, None)
            if self._per_slot(current) and not self._per_slot(np.asarray(value)):
                current = current.copy()
                current[slots] = value  # one value for every slot's row
                value = current
            setattr(env, attr_name, value)
            return
        current = getattr(env, attr_name, None)
        if not self._per_slot(current):
            raise InputError(f"set_attr({attr_name!r}, indices={slots}): {attr_name} belongs to the whole batch, not to"
                             " a slot; set it for every slot (indices=None)")
        current = current.copy()
        current[slots] = value
        setattr(env, attr_name, current)

    def env_method(self, method_name: str, *method_args, indices=None, **method_kwargs) -> list:
        env, slots = self._open(), self._slots(indices)
        if method_name == "reset":  # per slot, as SB3's DummyVecEnv resets each env it is given
            mask = np.zeros(self.num_envs, dtype=bool)
            mask[slots] = True
            options = {**(method_kwargs.pop("options", None) or {}), "reset_mask": mask}
            observations, info = env.reset(*method_args, options=options, **method_kwargs)
            lam = info.get("lam")
            return [(observations[b], {} if lam is None else {"lam": lam[b]}) for b in slots]
        if sorted(set(slots)) != list(range(self.num_envs)):
            raise InputError(f"env_method({method_name!r}, indices={slots}): the slots step as one batch, so"
                             f" {method_name} cannot act on some slots only (only 'reset' takes indices);"
                             " call it for every slot (indices=None)")
        result = getattr(env, method_name)(*method_args, **method_kwargs)
        return [result[b] for b in slots] if self._per_slot(result) else [result for _ in slots]

    def env_is_wrapped(self, wrapper_class, indices=None) -> list[bool]:
        return [False for _ in self._slots(indices)]

    def get_images(self):
        self._open()
        return [None for _ in range(self.num_envs)]
