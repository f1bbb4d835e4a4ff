"""Reinforcement-learning environments over the batched closed loop (gymnasium; Stable-Baselines3 optional).

    import gymnasium, tisim.env
    envs = gymnasium.make_vec("tisim/ReactionDiffusion-v0", num_envs=1024, vectorization_mode="vector_entry_point",
                              scenario="seed", frame_skip=100, controller="adaptive_fd")
    env = gymnasium.make("tisim/ReactionDiffusion-v0")                     # one plant
    sb3_envs = tisim.env.Sb3VecEnv(envs)                                   # for stable_baselines3

Importing this package registers ``tisim/ReactionDiffusion-v0`` and needs gymnasium only;
:class:`Sb3VecEnv` imports stable_baselines3 when first used.
"""

from __future__ import annotations

import gymnasium

from ..core.lazy import lazy_exports
from .episodes import draw_lambda, episode_stream
from .single import ReactionDiffusionEnv
from .vector import CONTROLLERS, ReactionDiffusionVectorEnv

__all__ = ["ENV_ID", "CONTROLLERS", "ReactionDiffusionEnv", "ReactionDiffusionVectorEnv", "Sb3VecEnv",
           "draw_lambda", "episode_stream"]

ENV_ID = "tisim/ReactionDiffusion-v0"
#: stable_baselines3 (and torch) only when the adapter is asked for
__getattr__, __dir__ = lazy_exports(__name__, {"Sb3VecEnv": "sb3"})

if ENV_ID not in gymnasium.registry:
    gymnasium.register(id=ENV_ID, entry_point="tisim.env.single:ReactionDiffusionEnv",
                       vector_entry_point="tisim.env.vector:ReactionDiffusionVectorEnv")

