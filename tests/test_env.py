"""The RL environment: gymnasium's checker, the vector API, autoreset, seeding, divergence, simulate parity, SB3."""

import gymnasium
import numpy as np
import pytest
from conftest import ARCH
from gymnasium.utils.env_checker import check_env

import tisim
import tisim.env
from tisim.env import ReactionDiffusionVectorEnv, draw_lambda, episode_stream
from tisim.errors import InputError
from tisim.loop import group
from tisim.loop.scenario import resolve
from tisim.loop.simulate import build_plants

#: N = 21, 50 plant steps an episode: 5 env steps at frame_skip 10.
SHORT = {"grid": {"nx": 21, "dt": 1e-4, "t_end": 0.005}, "plant": {"g_range": [8.5, 9.5], "seed": 3}}


def make(num_envs=3, **kwargs):
    return ReactionDiffusionVectorEnv(num_envs, **{"scenario": SHORT, "frame_skip": 10, **kwargs})


def rollout(env, steps, actions=None, seed=7):
    """Observations, rewards, terminated, truncated of ``steps`` steps (zero actions unless given)."""
    env.reset(seed=seed)
    out = []
    for i in range(steps):
        action = np.zeros((env.num_envs, 1)) if actions is None else actions(i)
        obs, reward, terminated, truncated, _ = env.step(action)
        out.append((obs.copy(), reward.copy(), terminated.copy(), truncated.copy()))
    return [np.stack(x) for x in zip(*out, strict=True)]


def test_gymnasium_checker_passes_on_the_single_plant_env():
    env = gymnasium.make(tisim.env.ENV_ID, scenario=SHORT, frame_skip=10, controller="adaptive_fd")
    check_env(env.unwrapped, skip_render_check=True)
    obs, info = env.reset(seed=1)
    assert obs.shape == (21,) and obs.dtype == np.float32 and info["lam"].shape == (21,)


def test_make_vec_shapes_and_dtypes():
    envs = gymnasium.make_vec(tisim.env.ENV_ID, num_envs=4, vectorization_mode="vector_entry_point", scenario=SHORT,
                              frame_skip=10, controller="exact")
    obs, info = envs.reset(seed=0)
    assert obs.shape == (4, 21) and obs.dtype == np.float32 and envs.observation_space.contains(obs)
    assert info["lam"].shape == (4, 21) and info["_lam"].all()
    assert envs.action_space.shape == (4, 1)
    obs, reward, terminated, truncated, _ = envs.step(envs.action_space.sample())
    assert obs.shape == (4, 21) and reward.shape == (4,) and reward.dtype == np.float64
    assert terminated.dtype == np.bool_ and truncated.dtype == np.bool_ and np.all(reward < 0)
    sensed = make(2, sensors=[0, 5, 20])
    obs, _ = sensed.reset(seed=0)
    assert obs.shape == (2, 3) and sensed.single_observation_space.shape == (3,)
    full = make(2)
    full.reset(seed=0)
    np.testing.assert_array_equal(sensed.step(np.zeros((2, 1)))[0], full.step(np.zeros((2, 1)))[0][:, [0, 5, 20]])


def test_reward_is_documented_energy():
    env = make(2, control_cost=0.5)
    env.reset(seed=0)
    _, reward, *_ = env.step(np.full((2, 1), 3.0))
    u = env.state.u
    expected = -(np.sum(u * u, axis=1) / 20 + 0.5 * u[:, -1] ** 2) * 10 * 1e-4
    np.testing.assert_allclose(reward, expected, rtol=1e-12)


def test_next_step_autoreset():
    env = make(2)
    obs0, _ = env.reset(seed=0)
    for _ in range(4):
        _, _, terminated, truncated, info = env.step(np.zeros((2, 1)))
        assert not truncated.any() and info == {}
    _, _, terminated, truncated, _ = env.step(np.zeros((2, 1)))  # t_end
    assert truncated.all() and not terminated.any()
    obs, reward, terminated, truncated, info = env.step(np.full((2, 1), 7.0))  # the reset call: action ignored
    np.testing.assert_array_equal(obs, obs0)
    assert (reward == 0).all() and not (terminated | truncated).any() and info["_lam"].all()
    assert env.episodes.tolist() == [1, 1]
    assert not np.array_equal(info["lam"][0], env.lam[1])  # each slot its own fresh lambda


def test_same_step_and_disabled_autoreset():
    env = make(2, autoreset_mode="same_step")
    obs0, _ = env.reset(seed=0)
    for _ in range(4):
        env.step(np.zeros((2, 1)))
    obs, _, _, truncated, info = env.step(np.zeros((2, 1)))
    assert truncated.all() and info["_final_obs"].all() and info["_lam"].all()
    np.testing.assert_array_equal(obs, obs0)
    assert info["final_obs"][0].shape == (21,) and not np.array_equal(info["final_obs"][0], obs0[0])
    off = make(2, autoreset_mode="disabled")
    off.reset(seed=0)
    for _ in range(5):
        _, _, _, truncated, _ = off.step(np.zeros((2, 1)))
    assert truncated.all()
    obs, info = off.reset(options={"reset_mask": np.array([True, False])})
    assert info["_lam"].tolist() == [True, False] and off.episodes.tolist() == [1, 0]
    np.testing.assert_array_equal(obs[0], obs0[0])


def test_a_seed_gives_the_same_episodes_in_any_batch_size():
    steps = 13  # crosses two autoresets
    one = rollout(make(1, controller="adaptive_fd"), steps)
    three = rollout(make(3, controller="adaptive_fd"), steps)
    for a, b in zip(one, three, strict=True):
        np.testing.assert_array_equal(a[:, 0], b[:, 0])
    two = rollout(make(2, controller="adaptive_fd"), steps)
    for a, b in zip(two, three, strict=True):
        np.testing.assert_array_equal(a, b[:, :2])
    other = rollout(make(1, controller="adaptive_fd"), steps, seed=8)
    assert not np.array_equal(other[0], one[0])


def test_episode_streams():
    config = resolve(SHORT, plants=4)
    np.testing.assert_array_equal(np.stack([draw_lambda(config, episode_stream(3, b, 0)) for b in range(4)]),
                                  build_plants(config)[0])  # episode 0 of slot b = simulate's plant b
    assert not np.array_equal(draw_lambda(config, episode_stream(3, 1, 1)), build_plants(config)[0][1])


def test_a_diverging_plant_is_terminated_alone():
    scenario = {**SHORT, "output": {"divergence_bound": 2000.0}}
    kick = lambda i: np.array([[0.0], [1e4 if i == 1 else 0.0], [0.0]])  # noqa: E731
    env = make(3, scenario=scenario, controller="adaptive_fd", action_bounds=(-1e5, 1e5))
    obs, reward, terminated, truncated = rollout(env, 4, kick)
    calm = rollout(make(3, scenario=scenario, controller="adaptive_fd"), 4)
    assert terminated[1].tolist() == [False, True, False] and not terminated[0].any()
    assert np.isfinite(obs).all() and np.isfinite(reward).all() and np.abs(obs[1, 1]).max() <= 2000.0
    for slot in (0, 2):
        np.testing.assert_array_equal(obs[:, slot], calm[0][:, slot])
        np.testing.assert_array_equal(reward[:, slot], calm[1][:, slot])
    np.testing.assert_array_equal(obs[2, 1], np.full(21, 20.0, np.float32))  # autoreset: slot 1 from u0 again


@pytest.mark.parametrize("controller,source,frame_skip", [("adaptive_fd", "fd", 20), ("exact", "exact", 20),
                                                          ("none", "open", 20), ("none", "open", 1)])
def test_zero_action_is_the_controller_alone(controller, source, frame_skip):
    """Every controller at frame_skip 20, and the open loop at 1 too (its state resident in the lanes)."""
    scenario = {"grid": {"nx": 21, "dt": 1e-4, "t_end": 0.02}, "plant": {"g_range": [8.5, 9.5], "seed": 5}}
    result = tisim.simulate(scenario, plants=3, kernel={"source": source})
    env = ReactionDiffusionVectorEnv(3, scenario=scenario, frame_skip=frame_skip, controller=controller)
    episode = 200 // frame_skip
    obs, _, _, truncated = rollout(env, episode, seed=5)
    assert truncated[-1].all() and not truncated[:-1].any()
    np.testing.assert_array_equal(env.state.u, result.logs.final_u)
    np.testing.assert_array_equal(env.lambda_hat, result.logs.final_lambda_hat)
    np.testing.assert_array_equal(obs[-1], result.logs.final_u.astype(np.float32))


def _copied(env):
    """``env`` stepping a state copied into the lanes and back at every launch (not resident)."""
    env.state = env.loop.start(outputs=True, resident=False)
    return env


def _episodes(env, steps, seed=2, read_every=5):
    """Every output of ``steps`` steps with random actions (kicks of up to 50 on every sixth), by kind,
    and the state read every ``read_every`` steps (a resident env stores it back from the lanes there)."""
    rng = np.random.default_rng(seed)
    out = {"obs": [env.reset(seed=seed)[0]], "reward": [], "terminated": [], "truncated": [], "final": [], "u": []}
    for i in range(steps):
        actions = rng.uniform(-1.0, 1.0, (env.num_envs, 1)) * (50.0 if i % 6 == 0 else 5.0)
        obs, reward, terminated, truncated, info = env.step(actions)
        for name, value in (("obs", obs), ("reward", reward), ("terminated", terminated), ("truncated", truncated)):
            out[name].append(value)
        if "final_obs" in info:
            out["final"].append(np.stack([o for o in info["final_obs"] if o is not None]))
        if i % read_every == read_every - 1:
            out["u"].append(env.state.u.copy())
    return out


def _assert_same(a, b):
    assert a.keys() == b.keys()
    for name in a:
        assert len(a[name]) == len(b[name]), name
        for x, y in zip(a[name], b[name], strict=True):
            np.testing.assert_array_equal(x, y, err_msg=name)


@pytest.mark.parametrize("frame_skip,options", [(1, {}), (3, {"sensors": [0, 7, 20, 3]}), (2, {"reward": "tuned"}),
                                                (1, {"autoreset_mode": "SameStep"}), (9, {"u0_range": (-2.0, 2.0)}),
                                                (1, {"controller": "exact", "u0_range": (-1.0, 1.0)}),
                                                (4, {"controller": "exact", "u0_range": (-1.0, 1.0)})])
def test_the_open_loop_resident_in_the_lanes_gives_the_copied_states_bits(frame_skip, options):
    """controller "none" or "exact": each slot's state (and fixed kernel) stays in the lanes between steps
    (no copy in or out per launch; the arrays lag behind until read), with the bits of a state copied in
    and out at every launch:
    observations, rewards, flags, the final observations and the state read back, through divergences
    (the bound 40 against kicks of up to 50), truncations and autoresets, 21 slots (a partial group)."""
    scenario = {"grid": {"nx": 21, "dt": 1e-4, "t_end": 0.0036}, "plant": {"g_range": [8.5, 9.5], "seed": 3},
                "output": {"divergence_bound": 40.0}}
    resident = make(21, scenario=scenario, frame_skip=frame_skip, **options)
    copied = _copied(make(21, scenario=scenario, frame_skip=frame_skip, **options))
    assert resident.state.resident and not copied.state.resident
    a, b = _episodes(resident, 60), _episodes(copied, 60)
    diverged, truncated = np.sum(b["terminated"]), np.sum(b["truncated"])
    assert diverged >= 5 and (truncated >= 1 or "reward" in options)  # (tuned: ||u|| >= 40 ends every episode)
    _assert_same(a, b)
    resident.reset(seed=9)
    before = resident.state.u.copy()
    resident.step(np.zeros((21, 1)))
    lagged = resident.state._run.u.copy()  # the arrays, not read through ``u``: not stored back
    np.testing.assert_array_equal(lagged, before)
    assert not np.array_equal(resident.state.u, before)  # the step ran in the lanes


@pytest.mark.parametrize("controller", ["none", "exact"])
@pytest.mark.parametrize("layout", [{"lanes": 1}, {"layout": "gpu"}])
def test_a_resident_state_in_every_layout_gives_the_copied_states_bits(layout, controller):
    """One plant a group and CUDA's component-major layout (run on the CPU) keep the state resident with
    the bits of the copied default layout."""
    scenario = {"grid": {"nx": 21, "dt": 1e-4, "t_end": 0.0036}, "plant": {"g_range": [8.5, 9.5], "seed": 3},
                "output": {"divergence_bound": 40.0}}
    resident = make(11, scenario=scenario, frame_skip=2, controller=controller)
    resident.state = resident.loop.start(outputs=True, **layout)
    copied = _copied(make(11, scenario=scenario, frame_skip=2, controller=controller))
    assert resident.state.resident
    reference = _episodes(copied, 30)
    assert np.sum(reference["terminated"]) >= 2
    _assert_same(_episodes(resident, 30), reference)

def test_a_resident_state_takes_what_is_written_into_its_arrays_and_refuses_what_it_cannot_hold():
    """u and lambda written in place (the docs say: through reset_plants) are taken by the next step,
    as by a copied state; an observation array the kernel cannot write flat, and residency for a source
    that adapts, are refused."""
    scenario = {"grid": {"nx": 21, "dt": 1e-4, "t_end": 0.0036}, "plant": {"g_range": [8.5, 9.5], "seed": 3},
                "output": {"divergence_bound": 40.0}}
    envs = [make(11, scenario=scenario, frame_skip=2), _copied(make(11, scenario=scenario, frame_skip=2))]
    outs = []
    for env in envs:
        env.reset(seed=1)
        env.step(np.zeros((11, 1)))
        env.state.lam[3] *= 3.0  # a faster-growing plant, written in place
        env.step(np.zeros((11, 1)))
        env.state.u[5] *= 0.5
        outs.append([env.step(np.zeros((11, 1)))[0] for _ in range(3)])
    for a, b in zip(*outs, strict=True):
        np.testing.assert_array_equal(a, b)
    resident = envs[0].state
    arrays = (np.empty((21, 11), np.float32).T, np.empty(11), np.empty(11, np.uint8), envs[0]._sensors,
              envs[0]._env_params, np.empty(11))
    with pytest.raises(ValueError, match="C-contiguous"):
        resident.advance(1, arrays)
    fd = tisim.ClosedLoop(tisim.Grid(21, dt=1e-4), np.full((2, 21), 9.0), source="fd")
    with pytest.raises(ValueError, match="cannot stay resident"):
        fd.start(outputs=True, resident=True)

def test_resident_states_survive_other_launches_a_grown_field_and_a_new_init(reinit):
    """Two resident envs (the open loop, the exact controller) stepped in turn, closed-loop runs, a batch
    that grows the lane field and a new ``tisim.init`` in between: each takes the field from the other,
    its state stored back to its arrays first, and every env gives the bits it gives alone."""
    scenario = {"grid": {"nx": 21, "dt": 1e-4, "t_end": 0.003}, "plant": {"g_range": [8.5, 9.5], "seed": 4},
                "output": {"divergence_bound": 40.0}}
    controllers = {1: "none", 2: "exact"}
    alone = [_episodes(make(11, scenario=scenario, frame_skip=f, controller=controllers[f]), 12, seed=f)
             for f in (1, 2)]
    envs = [make(11, scenario=scenario, frame_skip=f, controller=controllers[f]) for f in (1, 2)]
    rngs = [np.random.default_rng(f) for f in (1, 2)]
    outs = [{"obs": [env.reset(seed=f)[0]], "reward": [], "terminated": [], "truncated": [], "final": [], "u": []}
            for env, f in zip(envs, (1, 2), strict=True)]
    for i in range(12):
        for env, rng, out in zip(envs, rngs, outs, strict=True):
            actions = rng.uniform(-1.0, 1.0, (env.num_envs, 1)) * (50.0 if i % 6 == 0 else 5.0)
            obs, reward, terminated, truncated, _ = env.step(actions)
            for name, value in (("obs", obs), ("reward", reward), ("terminated", terminated),
                                ("truncated", truncated)):
                out[name].append(value)
            if i % 5 == 4:
                out["u"].append(env.state.u.copy())
        if i == 3:
            reinit(arch=ARCH, precision="f64")
        if i == 6:  # other runs on both lane fields
            tisim.simulate(scenario, plants=3, kernel={"source": "open"})
            tisim.simulate(scenario, plants=3, kernel={"source": "exact"})
            # another class's nodes field, the same kernels field (its rows past the env's first plants' last rows)
            tisim.ClosedLoop(tisim.Grid(21, dt=1e-3, pde="transport"), np.full((200, 21), 1.0), plant="transport",
                             source="exact").run(2)
        if i == 9:  # a batch past the field's capacity: it grows (the old field freed)
            capacity = max(entry[1] for key, entry in group._FIELDS.items() if key[1] == "nodes")
            batch = (capacity // 21 + 1) * 8
            tisim.ClosedLoop(tisim.Grid(21, dt=1e-4), np.full((batch, 21), 9.0), source="open").run(2)
            assert max(entry[1] for key, entry in group._FIELDS.items() if key[1] == "nodes") > capacity
    assert np.sum(alone[0]["terminated"]) >= 1
    for out, reference in zip(outs, alone, strict=True):
        _assert_same(out, reference)


def test_neural_controller_takes_a_kernel_function():
    scenario = {"grid": {"nx": 21, "dt": 1e-4, "t_end": 0.005}}
    env = ReactionDiffusionVectorEnv(2, scenario=scenario, frame_skip=10, controller="adaptive_neural",
                                     kernel_function=lambda lambda_hat: tisim.solve_kernel(lambda_hat))
    fd = ReactionDiffusionVectorEnv(2, scenario=scenario, frame_skip=10, controller="adaptive_fd")
    neural, reference = rollout(env, 4), rollout(fd, 4)
    for a, b in zip(neural, reference, strict=True):  # the FD kernel supplied is the sweep's: the same bits
        np.testing.assert_array_equal(a, b)
    np.testing.assert_array_equal(env.lambda_hat, fd.lambda_hat)


def test_bad_input_is_one_clear_error():
    with pytest.raises(InputError, match="unknown controller"):
        make(controller="pid")
    with pytest.raises(InputError, match="frame_skip"):
        make(frame_skip=7)
    with pytest.raises(InputError, match="adaptive_neural"):
        make(controller="adaptive_neural")
    with pytest.raises(InputError, match="autoreset_mode"):
        make(autoreset_mode="sometimes")
    env = make(2)
    with pytest.raises(gymnasium.error.ResetNeeded):
        env.step(np.zeros((2, 1)))
    env.reset(seed=0)
    with pytest.raises(InputError, match="shape"):
        env.step(np.zeros((3, 1)))
    with pytest.raises(InputError, match="finite"):
        env.step(np.array([[0.0], [np.nan]]))
    before = env.state.u.copy()
    env.step(np.array([[1e9], [-1e9]]))  # clipped to the bounds, not refused
    assert np.isfinite(env.state.u).all() and not np.array_equal(before, env.state.u)


def test_an_environment_too_large_is_refused_before_anything_is_allocated(monkeypatch):
    import tisim.env.vector as vector
    import tisim.loop.simulate as simulate
    from tisim.errors import SizeError

    def no_work(*args, **kwargs):
        raise AssertionError("plants drawn or a loop built before the refusal")

    monkeypatch.setattr(vector, "build_loop", no_work)  # refused from the configuration, not after drawing 10^6 plants
    monkeypatch.setattr(simulate, "draw_plant", no_work)
    with pytest.raises(SizeError, match="num_envs"):
        ReactionDiffusionVectorEnv(10**6, scenario="seed", frame_skip=100, controller="adaptive_neural",
                                   kernel_function=tisim.solve_kernel)  # 10^6 stored 101 x 101 kernels


def test_a_closed_environment_says_so():
    from tisim.errors import TisimError

    env = make(2)
    env.reset(seed=0)
    env.close()
    with pytest.raises(TisimError, match="closed"):
        env.step(np.zeros((2, 1)))
    with pytest.raises(TisimError, match="closed"):
        env.reset(seed=0)


def test_sb3_adapter_resets_in_the_same_step():
    for mode in ("next_step", "same_step"):
        venv = tisim.env.Sb3VecEnv(make(2, autoreset_mode=mode))
        venv.seed(0)
        obs0 = venv.reset()
        for _ in range(4):
            _, _, dones, infos = venv.step(np.zeros((2, 1), dtype=np.float32))
            assert not dones.any() and infos == [{}, {}]
        obs, rewards, dones, infos = venv.step(np.zeros((2, 1), dtype=np.float32))
        assert dones.all() and rewards.shape == (2,)
        np.testing.assert_array_equal(obs, obs0)
        assert infos[0]["TimeLimit.truncated"] and infos[1]["terminal_observation"].shape == (21,)
        assert not np.array_equal(infos[1]["terminal_observation"], obs0[1])
        _, rewards, dones, _ = venv.step(np.zeros((2, 1), dtype=np.float32))
        assert not dones.any() and (rewards != 0).all()  # the next episode runs at once


#: An unstable plant (lambda ~ U(12, 18) > pi^2), open loop, U in [-2, 2]: boundary feedback helps.
EASY = {"grid": {"nx": 21, "dt": 1e-4, "t_end": 0.5},
        "plant": {"lambda": {"family": "constant"}, "c_range": [12.0, 18.0], "u0": 1.0}}
EASY_KW = {"scenario": EASY, "frame_skip": 100, "controller": "none", "action_bounds": (-2.0, 2.0),
           "control_cost": 0.0}


def mean_return(policy, seed=1000, plants=32):
    env = ReactionDiffusionVectorEnv(plants, autoreset_mode="disabled", **EASY_KW)
    obs, _ = env.reset(seed=seed)
    total = np.zeros(plants)
    for _ in range(env.episode_steps):
        obs, reward, *_ = env.step(policy(obs))
        total += reward
    return total.mean()


def test_ppo_on_the_adapter_beats_a_random_policy():
    torch = pytest.importorskip("torch")
    from stable_baselines3 import PPO

    torch.set_num_threads(1)
    torch.manual_seed(0)
    venv = tisim.env.Sb3VecEnv(ReactionDiffusionVectorEnv(16, **EASY_KW))
    model = PPO("MlpPolicy", venv, n_steps=64, batch_size=256, n_epochs=5, learning_rate=1e-3, seed=0, device="cpu")
    model.learn(8192)
    rng = np.random.default_rng(5)
    random = mean_return(lambda obs: rng.uniform(-2.0, 2.0, (len(obs), 1)))
    learned = mean_return(lambda obs: model.predict(obs, deterministic=True)[0])
    assert learned > random + 0.1 * abs(random), (learned, random)
