"""tisim/Transport-v0: gymnasium's and SB3's checkers, TunedReward1D against an independent numpy
computation, the plant against a numpy upwind loop, the exact controller at PDEControlGym's settings,
the flags, per-episode u0, the controllers under a residual action and the refusals."""

import gymnasium
import numpy as np
import pytest
from conftest import ARCH
from gymnasium.utils.env_checker import check_env

import tisim
import tisim.env
from tisim.core.transport import solve_transport_kernel
from tisim.env import PDEVectorEnv, ReactionDiffusionVectorEnv, TransportEnv, TransportVectorEnv, TunedReward1D
from tisim.errors import InputError

#: The preset to t = 1 (10000 plant steps, 10 env steps), small initial levels: the terminal reward applies.
SHORT = {"overrides": {"grid": {"t_end": 1.0}}, "u0_range": (1.0, 3.0)}


def action_at(n: int) -> float:
    """A residual action constant over blocks of 2000 plant steps (whole frames of 1000, 100, 16 and 1)."""
    return 0.5 * np.sin(1.0 + n // 2000)


def run(env, seed=4):
    """Rewards, terminated, truncated (steps, B) and the state after each step, actions by action_at."""
    env.reset(seed=seed)
    out = []
    for k in range(env.episode_steps):
        _, reward, terminated, truncated, _ = env.step(np.full((env.num_envs, 1), action_at(k * env.frame_skip)))
        out.append((reward.copy(), terminated.copy(), truncated.copy(), env.state.u.copy()))
    return [np.stack(x) for x in zip(*out, strict=True)]


def tuned_reward_1d(u_vec, time_index, terminate, truncate, nt, truncate_penalty=-1e3, terminate_reward=3e2,
                    control_sample_rate=0.01):
    """PDEControlGym's TunedReward1D.reward, line for line (pde_control_gym/src/rewards/tuned_reward_1d.py)."""
    if terminate and np.linalg.norm(u_vec[time_index]) < 20:
        return terminate_reward - np.sum(abs(u_vec[:, -1])) / 1000 - np.linalg.norm(u_vec[time_index])
    if truncate:
        return truncate_penalty * (nt - time_index)
    return np.linalg.norm(u_vec[time_index - int(1 / control_sample_rate)]) - np.linalg.norm(u_vec[time_index])


@pytest.fixture(scope="module")
def history():
    """Every plant step's state (steps + 1, B, N) of the exact controller under action_at (frame_skip 1)."""
    env = TransportVectorEnv(2, controller="exact", frame_skip=1, **SHORT)
    rewards, _, truncated, states = run(env)
    return np.concatenate([env.initial_state[None], states]), rewards, truncated


@pytest.mark.parametrize("frame_skip", [1000, 100, 16, 1])
def test_reward_is_pde_control_gyms_tuned_reward(history, frame_skip):
    """1000: two launches a step (the lag inside it); 100: the lag one step back; 16: both; 1: 100 steps back."""
    states, reference_rewards, _ = history
    env = TransportVectorEnv(2, controller="exact", frame_skip=frame_skip, **SHORT)
    rewards, terminated, truncated, after = run(env)
    nt = states.shape[0] - 1
    assert not terminated.any() and truncated[-1].all() and not truncated[:-1].any()
    for b in range(2):
        np.testing.assert_array_equal(after[:, b], states[frame_skip::frame_skip, b])  # the same bits at any frame_skip
        expected = []
        for k in range(1, env.episode_steps + 1):
            n = k * frame_skip
            u_vec = states[:, b]
            if n < 100:  # their history's rows not yet written are zeros (a negative index wraps to them)
                u_vec = np.where(np.arange(nt + 1)[:, None] <= n, u_vec, 0.0)
            expected.append(tuned_reward_1d(u_vec, n, n >= nt, False, nt))
        np.testing.assert_allclose(rewards[:, b], expected, rtol=1e-12, atol=1e-12)
        assert 200 < rewards[-1, b] < 300  # the terminal reward applied
    if frame_skip == 1:
        np.testing.assert_array_equal(rewards, reference_rewards)


@pytest.mark.parametrize("frame_skip", [100, 4, 1])  # in the lanes; plant by plant on the state (under 8 steps)
def test_open_loop_plant_is_the_upwind_scheme(frame_skip):
    """controller none: u_j += dt ((u_{j+1} - u_j) / dx + beta_j u_0), u_{N-1} = U, in a few lines of numpy."""
    env = TransportVectorEnv(2, **SHORT, frame_skip=frame_skip)
    env.reset(seed=1)
    beta, u = env.lam.copy(), env.initial_state.copy()
    dt, ratio = 1e-4, 1e-4 / 0.01
    assert np.allclose(beta[0], 5 * np.cos(7.35 * np.arccos(np.linspace(0, 1, 101))), atol=1e-12)
    for k in range(min(env.episode_steps, 400)):
        action = np.array([[3.0], [-25.0]]) * np.cos(k)
        obs, *_ = env.step(action)
        clipped = np.clip(action[:, 0], -20.0, 20.0)
        for _ in range(frame_skip):
            u[:, :-1] = u[:, :-1] + ratio * (u[:, 1:] - u[:, :-1]) + dt * beta[:, :-1] * u[:, :1]
            u[:, -1] = clipped
        np.testing.assert_allclose(env.state.u, u, rtol=1e-12, atol=1e-12)
        np.testing.assert_array_equal(obs, env.state.u.astype(np.float32))


def test_exact_controller_regulates_at_the_gym_settings():
    """docs/math.md 8.2: ||u|| = 1.36, 0.389, 0.111, 0.031, 0.0089 at t = 1..5 for u0 = 5 (SPEC-transport's
    1.42 / 0.45 / 0.14 / 0.041 / 0.012 is PDEControlGym's one-step-later control); open loop 3.77, 11.8, 30."""
    exact, open_loop = TransportVectorEnv(2, controller="exact"), TransportVectorEnv(2)
    assert exact.episode_steps == 50 and exact.dt_control == pytest.approx(0.1)
    norms = {}
    for name, env in (("exact", exact), ("open", open_loop)):
        env.reset(seed=0)
        level = env.initial_state[:, 0]
        scaled = []
        for _ in range(env.episode_steps):
            obs, _, terminated, truncated, _ = env.step(np.zeros((2, 1)))
            scaled.append(np.sqrt(np.sum(env.state.u**2, axis=1) * 0.01) * 5.0 / level)
        norms[name] = np.stack(scaled)[9::10]  # t = 1 .. 5
        assert truncated.all() and not terminated.any()
    np.testing.assert_allclose(norms["exact"], np.repeat([[1.36], [0.389], [0.111], [0.031], [0.0089]], 2, 1), rtol=0.02)
    assert (norms["exact"] < np.array([[1.42], [0.45], [0.14], [0.041], [0.012]])).all()
    np.testing.assert_allclose(norms["open"][:3], np.repeat([[3.77], [11.8], [30.0]], 2, 1), rtol=0.01)


def test_a_slot_that_diverges_is_terminated_with_finite_figures():
    env = TransportVectorEnv(3, controller="exact")
    env.reset(seed=2)
    for _ in range(10):
        env.step(np.zeros((3, 1)))
    env.state.u[1] = np.nan  # slot 1 goes non-finite mid-episode: the loop stops it in the next step
    obs, reward, terminated, truncated, _ = env.step(np.zeros((3, 1)))
    assert terminated.tolist() == [False, True, False] and not truncated.any()
    assert np.isfinite(obs).all() and np.isfinite(reward).all() and np.abs(obs[1]).max() <= 1e10
    assert reward[1] == -1e3 * (50000 - 11 * 1000)  # truncate_penalty (nt - time_index)
    obs, reward, terminated, truncated, info = env.step(np.zeros((3, 1)))  # NEXT_STEP: slot 1 starts again
    assert reward[1] == 0.0 and not terminated.any() and info["_lam"].tolist() == [False, True, False]
    assert 1.0 <= info["u0"][1] <= 10.0 and np.all(obs[1] == np.float32(info["u0"][1]))
    big = TransportVectorEnv(2)
    big.reset(seed=2)
    big.state.u[0] = 2e9  # max |u| under the bound 1e10, ||u|| = 2e10 over it: PDEControlGym's own test
    _, reward, terminated, _, _ = big.step(np.zeros((2, 1)))
    assert terminated.tolist() == [True, False] and not big.state.stopped[0] and reward[0] == -1e3 * 49000


def test_a_slot_that_diverges_on_the_last_step():
    env = TransportVectorEnv(2, autoreset_mode="disabled")
    env.reset(seed=5)
    for _ in range(49):
        env.step(np.full((2, 1), 20.0))
    env.state.u[0] = np.inf
    obs, reward, terminated, truncated, _ = env.step(np.full((2, 1), 20.0))
    assert terminated.tolist() == [True, False] and truncated.tolist() == [False, True]
    assert reward[0] == 0.0 and np.isfinite(reward[1]) and np.isfinite(obs).all()  # penalty (nt - nt) = 0


def test_per_episode_initial_level_is_drawn_from_the_slots_stream():
    env = TransportVectorEnv(3, frame_skip=10000, autoreset_mode="same_step")
    obs, info = env.reset(seed=11)
    levels = info["u0"].copy()
    assert info["_u0"].all() and ((levels >= 1.0) & (levels <= 10.0)).all() and len(set(levels)) == 3
    for b in range(3):  # beta has no random parameter here: c is the stream's first draw
        assert levels[b] == np.random.default_rng([11, b]).uniform(1.0, 10.0)
        np.testing.assert_array_equal(obs[b], np.full(101, levels[b], dtype=np.float32))
    np.testing.assert_array_equal(env.initial_state, np.repeat(levels[:, None], 101, axis=1))
    np.testing.assert_array_equal(env.reset(seed=11)[1]["u0"], levels)
    one = TransportVectorEnv(1, frame_skip=10000)
    assert one.reset(seed=11)[1]["u0"][0] == levels[0]  # the same in any batch
    for _ in range(5):  # 5 steps of 10000 plant steps: one episode, then each slot's episode 1
        _, _, _, truncated, info = env.step(np.zeros((3, 1)))
    assert truncated.all() and env.episodes.tolist() == [1, 1, 1]
    second = info["u0"]
    assert not np.any(second == levels) and ((second >= 1.0) & (second <= 10.0)).all()
    assert second[2] == np.random.default_rng([11, 2, 1]).uniform(1.0, 10.0)
    fixed = TransportVectorEnv(2, u0_range=None, frame_skip=10000)
    obs, info = fixed.reset(seed=0)
    assert "u0" not in info and np.all(obs == 5.0)  # the scenario's plant.u0


def test_gymnasium_checker_and_registration():
    env = gymnasium.make(tisim.env.TRANSPORT_ENV_ID, controller="exact", frame_skip=10000)
    check_env(env.unwrapped, skip_render_check=True)
    obs, info = env.reset(seed=1)
    assert obs.shape == (101,) and obs.dtype == np.float32 and info["lam"].shape == (101,)
    assert 1.0 <= info["u0"] <= 10.0 and env.action_space.high[0] == 20.0
    envs = gymnasium.make_vec(tisim.env.TRANSPORT_ENV_ID, num_envs=4, vectorization_mode="vector_entry_point",
                              frame_skip=10000)
    assert isinstance(envs.unwrapped, TransportVectorEnv)
    obs, info = envs.reset(seed=0)
    assert obs.shape == (4, 101) and envs.observation_space.contains(obs) and info["_u0"].all()
    obs, reward, terminated, truncated, _ = envs.step(envs.action_space.sample())
    assert reward.shape == (4,) and reward.dtype == np.float64 and terminated.dtype == np.bool_


def test_sb3_checkers_and_adapter():
    pytest.importorskip("stable_baselines3")
    from stable_baselines3.common.env_checker import check_env as sb3_check_env
    from stable_baselines3.common.vec_env import DummyVecEnv

    sb3_check_env(TransportEnv(frame_skip=10000), warn=False)
    for mode in ("next_step", "same_step"):
        venv = tisim.env.Sb3VecEnv(TransportVectorEnv(2, frame_skip=10000, autoreset_mode=mode))
        venv.seed(0)
        obs0 = venv.reset()
        assert venv.reset_infos[0]["lam"].shape == (101,)
        for _ in range(4):
            _, _, dones, infos = venv.step(np.zeros((2, 1), dtype=np.float32))
            assert not dones.any() and infos == [{}, {}]
        obs, rewards, dones, infos = venv.step(np.zeros((2, 1), dtype=np.float32))
        assert dones.all() and infos[0]["TimeLimit.truncated"] and infos[1]["terminal_observation"].shape == (101,)
        assert not np.array_equal(obs, obs0)  # each slot's next episode, a fresh level
        np.testing.assert_array_equal(obs[:, 0], obs[:, -1])
    venv = tisim.env.Sb3VecEnv(TransportVectorEnv(3, frame_skip=10000))
    venv.seed(0)
    venv.reset()
    venv.step(np.ones((3, 1), dtype=np.float32))
    before = venv.vector_env.state.u.copy()
    results = venv.env_method("reset", indices=[2, 0])
    dummy = DummyVecEnv([lambda: TransportEnv(frame_skip=10000) for _ in range(3)]).env_method("reset", indices=[2, 0])
    assert len(results) == len(dummy) == 2 and results[0][0].shape == dummy[0][0].shape
    np.testing.assert_array_equal(venv.vector_env.state.u[1], before[1])
    assert venv.vector_env.episodes.tolist() == [1, 0, 1]


@pytest.mark.parametrize("controller,source", [("exact", "exact"), ("adaptive_fd", "fd")])
def test_zero_action_is_the_controller_alone(controller, source):
    result = tisim.simulate("transport-gym", plants=2, grid={"t_end": 0.5}, kernel={"source": source})
    env = TransportVectorEnv(2, controller=controller, u0_range=None, scenario="transport-gym",
                             overrides={"grid": {"t_end": 0.5}})
    env.reset(seed=0)
    for _ in range(env.episode_steps):
        env.step(np.zeros((2, 1)))
    np.testing.assert_array_equal(env.state.u, result.logs.final_u)
    np.testing.assert_array_equal(env.lambda_hat, result.logs.final_lambda_hat)


def test_residual_action_and_the_neural_controller():
    """The neural kernel refreshes on the host, one launch a plant step: the terminal reward's sum |u(1)|
    still spans the whole step."""
    kwargs = {"controller": "adaptive_fd", "overrides": {"grid": {"t_end": 0.5}}, "u0_range": (0.5, 1.0)}
    fd = TransportVectorEnv(2, **kwargs)
    neural = TransportVectorEnv(2, **{**kwargs, "controller": "adaptive_neural"},
                                kernel_function=lambda beta_hat: solve_transport_kernel(beta_hat, "first_order"))
    pushed = TransportVectorEnv(2, **kwargs)
    rewards = {}
    for env in (fd, neural, pushed):
        env.reset(seed=3)
        rewards[id(env)] = [env.step(np.full((2, 1), 2.0 if env is pushed else 0.0))[1] for _ in range(5)]
    np.testing.assert_allclose(neural.state.u, fd.state.u, rtol=1e-9, atol=1e-12)
    np.testing.assert_allclose(rewards[id(neural)], rewards[id(fd)], rtol=1e-9, atol=1e-12)
    assert (rewards[id(fd)][-1] > 250).all()  # the terminal reward
    assert np.abs(pushed.state.u - fd.state.u).max() > 0.1  # the action adds to U


def test_plant_class_neutral_env_and_refusals():
    env = PDEVectorEnv(2, scenario="transport-gym", frame_skip=1000, control_cost=0.5)
    env.reset(seed=0)
    _, reward, *_ = env.step(np.full((2, 1), 3.0))  # the quadratic reward on a transport plant
    u = env.state.u
    np.testing.assert_allclose(reward, -(np.sum(u * u, axis=1) / 100 + 0.5 * u[:, -1] ** 2) * 0.1, rtol=1e-12)
    with pytest.raises(InputError, match="plant.pde"):
        TransportVectorEnv(1, scenario="seed")
    with pytest.raises(InputError, match="plant.pde"):
        ReactionDiffusionVectorEnv(1, scenario="transport-gym")
    with pytest.raises(InputError, match="u0_range"):
        TransportVectorEnv(1, u0_range=(5.0, 1.0))
    with pytest.raises(InputError, match="u0_range"):
        TransportVectorEnv(1, u0_range=(1.0, np.nan))
    with pytest.raises(InputError, match="control_cost"):
        TransportVectorEnv(1, control_cost=0.1)
    with pytest.raises(InputError, match="unknown reward"):
        TransportVectorEnv(1, reward="l2")
    with pytest.raises(InputError, match="lag"):
        TunedReward1D(lag=0)
    with pytest.raises(InputError, match="terminate_reward"):
        TunedReward1D(terminate_reward=np.inf)
    with pytest.raises(InputError, match="frame_skip"):
        TransportVectorEnv(1, frame_skip=3000)
    env = TransportVectorEnv(2, reward=TunedReward1D(truncate_penalty=-1.0, terminate_reward=10.0, lag=1000))
    env.reset(seed=0)
    with pytest.raises(InputError, match="finite"):
        env.step(np.array([[0.0], [np.nan]]))
    _, reward, *_ = env.step(np.zeros((2, 1)))
    np.testing.assert_allclose(reward, np.linalg.norm(env.initial_state, axis=1) - np.linalg.norm(env.state.u, axis=1),
                               rtol=1e-12)


def test_single_precision_gives_the_same_rewards(reinit):
    """f32 runs (16 lanes): every output array in the run's precision (the fast launcher keeps one
    signature: a float64 array beside a float32 one was written past its end)."""
    reference = run(TransportVectorEnv(3, controller="exact", **SHORT))
    reinit(arch=ARCH, precision="f32")
    single = run(TransportVectorEnv(3, controller="exact", **SHORT))
    assert single[3].dtype == np.float32 and single[0].dtype == np.float64
    np.testing.assert_array_equal(single[1], reference[1])
    np.testing.assert_array_equal(single[2], reference[2])
    np.testing.assert_allclose(single[0], reference[0], rtol=1e-3, atol=1e-3)


@pytest.mark.parametrize("frame_skip", [16, 1])
def test_a_slot_reset_alone_gets_the_reward_of_a_fresh_episode(frame_skip):
    """The lag's ring of norms is shared by the slots' steps; a slot reset mid-run starts from zeros."""
    late = TransportVectorEnv(2, controller="exact", frame_skip=frame_skip, autoreset_mode="disabled", **SHORT)
    fresh = TransportVectorEnv(2, controller="exact", frame_skip=frame_skip, autoreset_mode="disabled", **SHORT)
    late.reset(seed=4)
    fresh.reset(seed=4)
    fresh.reset()  # every slot's episode 1
    for _ in range(7):
        late.step(np.zeros((2, 1)))
    late.reset(options={"reset_mask": np.array([False, True])})  # slot 1's episode 1, seven steps later
    steps = 30 if frame_skip == 16 else 250
    for k in range(steps):
        action = np.full((2, 1), action_at(k * frame_skip))
        _, reward, *_ = late.step(action)
        _, expected, *_ = fresh.step(action)
        assert reward[1] == expected[1], k
    np.testing.assert_array_equal(late.state.u[1], fresh.state.u[1])
