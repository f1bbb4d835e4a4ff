"""Tests that kill survivors of `make mutate` (bench/mutation/REPORT.md) in the environments.

Each checks against an independent computation (PDEControlGym's reward formula on the actions
taken), never a value copied from the code."""

import numpy as np
import pytest

from tisim.env import TransportVectorEnv

#: t = 1 (10000 plant steps), small initial levels: the terminal reward applies (as test_transport_env's SHORT)
SHORT = {"overrides": {"grid": {"t_end": 1.0}}, "u0_range": (1.0, 3.0)}


@pytest.mark.parametrize("frame_skip", [4, 1000])  # plant by plant on the state (under 8 steps); in the lanes
def test_terminal_reward_counts_every_plant_steps_boundary_input(frame_skip):
    """controller none: U = the action (clipped to +-20) at every plant step, so PDEControlGym's terminal
    reward 300 - sum_n |u_n(1)| / 1000 - ||u_T|| has sum |u(1)| = |u0(1)| + sum_k frame_skip |a_k|."""
    env = TransportVectorEnv(2, frame_skip=frame_skip, **SHORT)
    env.reset(seed=3)
    effort = np.abs(env.initial_state[:, -1]).astype(np.float64)
    levels = np.array([0.2, -0.5])
    reward = None
    for k in range(env.episode_steps):
        action = levels * (1.0 + 0.1 * np.cos(k))
        _, reward, terminated, truncated, _ = env.step(action[:, None])
        effort += frame_skip * np.abs(np.clip(action, -20.0, 20.0))
    assert truncated.all() and not terminated.any()
    norm = np.linalg.norm(env.state.u, axis=1)
    assert (norm < 20).all()  # the terminal branch of the reward
    np.testing.assert_allclose(reward, 300.0 - effort / 1000.0 - norm, rtol=1e-10, atol=1e-10)
