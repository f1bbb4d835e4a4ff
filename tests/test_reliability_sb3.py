"""The SB3 adapter's ``indices`` and use after close, against SB3's own VecEnv semantics (DummyVecEnv)."""

import numpy as np
import pytest

pytest.importorskip("stable_baselines3")
from stable_baselines3.common.vec_env import DummyVecEnv  # noqa: E402

import tisim.env  # noqa: E402
from tisim.env import ReactionDiffusionEnv, ReactionDiffusionVectorEnv  # noqa: E402
from tisim.errors import InputError, UseAfterClose  # noqa: E402

SHORT = {"grid": {"nx": 21, "dt": 1e-4, "t_end": 0.005}, "plant": {"g_range": [8.5, 9.5], "seed": 3}}


def adapter(slots=3):
    venv = tisim.env.Sb3VecEnv(ReactionDiffusionVectorEnv(slots, scenario=SHORT, frame_skip=10))
    venv.seed(0)
    venv.reset()
    venv.step(np.ones((slots, 1), dtype=np.float32))  # every slot away from its initial state
    return venv


@pytest.mark.parametrize("indices", [[0], [1], [0, 2], 2, [2, 0], None])
def test_reset_through_env_method_resets_only_the_given_slots(indices):
    venv = adapter()
    chosen = list(range(3)) if indices is None else [indices] if isinstance(indices, int) else indices
    before_u, before_episodes = venv.vector_env.state.u.copy(), venv.vector_env.episodes
    results = venv.env_method("reset", indices=indices)
    after_u, after_episodes = venv.vector_env.state.u, venv.vector_env.episodes
    for b in range(3):
        if b in chosen:
            assert after_episodes[b] == before_episodes[b] + 1 and not np.array_equal(after_u[b], before_u[b])
        else:
            assert after_episodes[b] == before_episodes[b]
            np.testing.assert_array_equal(after_u[b], before_u[b])
    # the shape SB3's DummyVecEnv gives: one (observation, info) per chosen slot, in the order given
    dummy = DummyVecEnv([lambda: ReactionDiffusionEnv(scenario=SHORT, frame_skip=10) for _ in range(3)])
    expected = dummy.env_method("reset", indices=indices)
    assert len(results) == len(expected) == len(chosen)
    for (obs, info), (dummy_obs, dummy_info) in zip(results, expected, strict=True):
        assert obs.shape == dummy_obs.shape and isinstance(info, dict) and isinstance(dummy_info, dict)
    for b, (obs, info) in zip(chosen, results, strict=True):
        np.testing.assert_array_equal(obs, venv.vector_env._observe()[b])
        np.testing.assert_array_equal(info["lam"], venv.vector_env.lam[b])


@pytest.mark.parametrize("indices, value, expected", [
    ([1], 5, [0, 5, 0]), ([0, 2], 9, [9, 0, 9]), (None, 4, [4, 4, 4]), (2, 7, [0, 0, 7])])
def test_per_slot_attributes_are_set_and_read_per_slot(indices, value, expected):
    venv = adapter()
    venv.set_attr("_seeds", value, indices=indices)
    assert venv.vector_env._seeds.tolist() == expected
    assert venv.get_attr("_seeds", indices=indices) == [expected[b] for b in venv._slots(indices)]


@pytest.mark.parametrize("call", [
    lambda v: v.set_attr("frame_skip", 5, indices=[0]),
    lambda v: v.env_method("close", indices=[1]),
    lambda v: v.env_method("step", np.zeros((3, 1)), indices=[0, 1]),
    lambda v: v.env_method("reset", indices=[3]),
    lambda v: v.get_attr("frame_skip", indices=[-1]),
])
def test_what_cannot_act_on_some_slots_is_refused(call):
    venv = adapter()
    before = venv.vector_env.state.u.copy()
    with pytest.raises(InputError, match="slot"):
        call(venv)
    np.testing.assert_array_equal(venv.vector_env.state.u, before)


def test_batch_attributes_for_every_slot_still_work():
    venv = adapter()
    assert venv.get_attr("frame_skip") == [10, 10, 10] and venv.get_attr("frame_skip", indices=[1]) == [10]
    venv.set_attr("control_cost", 0.5)
    assert venv.vector_env.control_cost == 0.5


@pytest.mark.parametrize("call", [
    lambda v: v.reset(), lambda v: v.step(np.zeros((3, 1), dtype=np.float32)), lambda v: v.get_attr("frame_skip"),
    lambda v: v.set_attr("control_cost", 1.0), lambda v: v.env_method("reset", indices=[0]), lambda v: v.get_images(),
])
def test_use_after_close_is_refused_clearly(call):
    venv = adapter()
    venv.close()
    venv.close()  # closing twice is fine
    with pytest.raises(UseAfterClose, match="closed"):
        call(venv)
