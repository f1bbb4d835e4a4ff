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


@pytest.mark.parametrize("bounds", [(float("nan"), 1.0), (-1.0, float("inf")), (float("-inf"), float("nan")),
                                    (1.0, 1.0), (2.0, -2.0), (float("nan"), float("nan"))])
def test_action_bounds_must_be_finite_with_low_below_high(bounds):
    from tisim.env import PDEVectorEnv
    from tisim.errors import InputError

    with pytest.raises(InputError, match="action_bounds must be finite with low < high"):
        PDEVectorEnv._check_bounds(bounds)


def test_finite_increasing_action_bounds_are_taken_as_floats():
    from tisim.env import PDEVectorEnv

    assert PDEVectorEnv._check_bounds((-3, 0.5)) == (-3.0, 0.5)


@pytest.mark.parametrize("sensors", [[], np.array([], dtype=int), [[0, 1], [2, 3]], [0.0, 2.0], [[]], np.zeros((0, 2), dtype=int)])
def test_sensors_must_be_a_non_empty_list_of_integer_indices(sensors):
    from tisim.env import PDEVectorEnv
    from tisim.errors import InputError

    with pytest.raises(InputError, match="non-empty list of node indices"):
        PDEVectorEnv._check_sensors(sensors, 11)


def test_sensor_indices_within_the_grid_are_taken_in_order():
    from tisim.env import PDEVectorEnv
    from tisim.errors import InputError

    np.testing.assert_array_equal(PDEVectorEnv._check_sensors([10, 0, 3], 11), [10, 0, 3])
    for outside in ([0, 11], [-1, 3]):
        with pytest.raises(InputError, match=r"node indices in \[0, 10\]"):
            PDEVectorEnv._check_sensors(outside, 11)
