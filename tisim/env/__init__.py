"""Reinforcement-learning environments over the batched closed loop (gymnasium; Stable-Baselines3 optional).

    import gymnasium, tisim.env
    envs = gymnasium.make_vec("tisim/ReactionDiffusion-v0", num_envs=1024, vectorization_mode="vector_entry_point",
                              scenario="seed", frame_skip=100, controller="adaptive_fd")
    envs = gymnasium.make_vec("tisim/Transport-v0", num_envs=1024, vectorization_mode="vector_entry_point",
                              controller="exact")                            # PDEControlGym's TransportPDE1D
    env = gymnasium.make("tisim/ReactionDiffusion-v0")                     # one plant
    sb3_envs = tisim.env.Sb3VecEnv(envs)                                   # for stable_baselines3

One env class for every plant class (:class:`PDEVectorEnv`, the class from the scenario's
``plant.pde``) and its presets: :class:`ReactionDiffusionVectorEnv` and :class:`TransportVectorEnv`
(one plant: :class:`ReactionDiffusionEnv`, :class:`TransportEnv`); rewards in :mod:`tisim.env.rewards`.
Importing this package registers ``tisim/ReactionDiffusion-v0`` and ``tisim/Transport-v0`` and needs
gymnasium only; :class:`Sb3VecEnv` imports stable_baselines3 when first used.
"""

from __future__ import annotations

import gymnasium

from ..core.lazy import lazy_exports
from .episodes import draw_lambda, episode_draws, episode_stream
from .rewards import QuadraticReward, TunedReward1D
from .single import PDEEnv, ReactionDiffusionEnv, TransportEnv
from .transport import TransportVectorEnv
from .vector import CONTROLLERS, PDEVectorEnv, ReactionDiffusionVectorEnv

__all__ = ["ENV_ID", "TRANSPORT_ENV_ID", "ENV_IDS", "CONTROLLERS", "PDEVectorEnv", "PDEEnv", "ReactionDiffusionEnv",
           "ReactionDiffusionVectorEnv", "TransportEnv", "TransportVectorEnv", "QuadraticReward", "TunedReward1D",
           "Sb3VecEnv", "draw_lambda", "episode_draws", "episode_stream"]

ENV_ID = "tisim/ReactionDiffusion-v0"
TRANSPORT_ENV_ID = "tisim/Transport-v0"
#: env id -> (single-plant entry point, vector entry point)
ENV_IDS = {ENV_ID: ("tisim.env.single:ReactionDiffusionEnv", "tisim.env.vector:ReactionDiffusionVectorEnv"),
           TRANSPORT_ENV_ID: ("tisim.env.single:TransportEnv", "tisim.env.transport:TransportVectorEnv")}
#: stable_baselines3 (and torch) only when the adapter is asked for
__getattr__, __dir__ = lazy_exports(__name__, {"Sb3VecEnv": "sb3"})

for _id, (_single, _vector) in ENV_IDS.items():
    if _id not in gymnasium.registry:
        gymnasium.register(id=_id, entry_point=_single, vector_entry_point=_vector)
