"""agents/env.py: the world as a PettingZoo ParallelEnv."""
from __future__ import annotations

import warnings

import numpy as np
import pytest
import torch
from pettingzoo.test import parallel_api_test, parallel_seed_test
from pettingzoo.utils.conversions import parallel_to_aec

from agents import world
from agents.env import ImageClassificationEnv


def _data(n=5, c=1, h=28, w=28, seed=0):
    g = torch.Generator().manual_seed(seed)
    return torch.rand(n, c, h, w, generator=g), torch.arange(n) % 10


def _env(**kw):
    images, labels = _data(**{k: kw.pop(k) for k in ("n", "c", "h", "w") if k in kw})
    return ImageClassificationEnv(images, labels, **kw)


@pytest.mark.parametrize(
    "kw",
    [
        {},
        {"n_agents": 3, "window": 6, "stride": 2, "horizon": 10, "layout": "random"},
        {"c": 3, "h": 32, "w": 32, "n_agents": 4, "window": 8, "layout": "corners"},
    ],
)
def test_pettingzoo_parallel_api(kw):
    env = _env(**kw)
    with warnings.catch_warnings():
        warnings.simplefilter("error")  # the api test reports soft failures as warnings
        parallel_api_test(env, num_cycles=50)


def test_pettingzoo_seed_test():
    parallel_seed_test(lambda: _env(layout="inner-random"), num_cycles=20)


def test_observations_in_space_through_aec_wrapper():
    from pettingzoo.test import api_test

    with warnings.catch_warnings():
        warnings.simplefilter("error")
        api_test(parallel_to_aec(_env(n_agents=3)), num_cycles=30)


def test_pettingzoo_state_test():
    from pettingzoo.test import state_test

    with warnings.catch_warnings():
        warnings.simplefilter("error")
        state_test(parallel_to_aec(_env()), _env(), num_cycles=10)


def test_spaces():
    env = _env(n_agents=2, window=4)
    obs_space = env.observation_space("agent_1")
    assert obs_space is env.observation_space("agent_1")
    assert obs_space["window"].shape == (1, 4, 4) and obs_space["window"].dtype == np.float32
    assert obs_space["pose"].dtype == np.int64
    np.testing.assert_array_equal(obs_space["pose"].high, [24, 24])
    assert env.action_space("agent_0").n == 4
    assert env.possible_agents == ["agent_0", "agent_1"]
    assert env.state_space.shape == (1, 28, 28)


@pytest.mark.parametrize("c,h,w,window", [(1, 28, 28, 4), (3, 32, 32, 8)])
def test_observations_match_world_observe(c, h, w, window):
    images, labels = _data(c=c, h=h, w=w)
    env = ImageClassificationEnv(images, labels, n_agents=3, window=window, horizon=5, layout="random")
    obs, _ = env.reset(seed=3)
    rng = np.random.default_rng(0)
    while True:
        idx = torch.full((3,), env.image_index, dtype=torch.long)
        expected = world.observe(images, idx, env.poses, window).numpy()
        for i, agent in enumerate(env.possible_agents):
            assert obs[agent]["window"].shape == (c, window, window)
            assert obs[agent]["window"].dtype == np.float32
            np.testing.assert_array_equal(obs[agent]["window"], expected[i])
            np.testing.assert_array_equal(obs[agent]["pose"], env.poses[i].numpy())
            assert env.observation_space(agent).contains(obs[agent])
        if not env.agents:
            break
        obs, *_ = env.step({a: int(rng.integers(4)) for a in env.agents})
    np.testing.assert_array_equal(env.state(), images[env.image_index].numpy())
    assert env.state().dtype == np.float32 and env.state_space.contains(env.state())


def test_infeasible_move_stays_put():
    env = _env(n_agents=2, window=4, layout="0,0;24,24")
    obs, _ = env.reset(seed=0)
    obs, *_ = env.step({"agent_0": world.UP, "agent_1": world.DOWN})
    np.testing.assert_array_equal(obs["agent_0"]["pose"], [0, 0])
    np.testing.assert_array_equal(obs["agent_1"]["pose"], [24, 24])
    obs, *_ = env.step({"agent_0": world.LEFT, "agent_1": world.RIGHT})
    np.testing.assert_array_equal(obs["agent_0"]["pose"], [0, 0])
    np.testing.assert_array_equal(obs["agent_1"]["pose"], [24, 24])
    # feasible moves go by the stride (= window when stride is 0)
    obs, *_ = env.step({"agent_0": world.DOWN, "agent_1": world.LEFT})
    np.testing.assert_array_equal(obs["agent_0"]["pose"], [4, 0])
    np.testing.assert_array_equal(obs["agent_1"]["pose"], [24, 20])


def test_explicit_stride():
    env = _env(n_agents=1, window=4, stride=3, layout="10,10")
    env.reset(seed=0)
    obs, *_ = env.step({"agent_0": world.RIGHT})
    np.testing.assert_array_equal(obs["agent_0"]["pose"], [10, 13])


@pytest.mark.parametrize("horizon", [1, 7])
def test_truncates_exactly_after_horizon(horizon):
    images, labels = _data()
    env = ImageClassificationEnv(images, labels, horizon=horizon)
    env.reset(seed=1, options={"index": 3})
    for t in range(1, horizon + 1):
        assert env.agents == ["agent_0", "agent_1"]
        obs, rew, term, trunc, infos = env.step({a: world.RIGHT for a in env.agents})
        assert set(obs) == set(rew) == set(term) == set(trunc) == set(infos) == {"agent_0", "agent_1"}
        assert all(r == 0.0 for r in rew.values())
        assert not any(term.values())
        if t < horizon:
            assert not any(trunc.values())
            assert all("label" not in i for i in infos.values())
        else:
            assert all(trunc.values())
            assert all(i["label"] == int(labels[3]) for i in infos.values())
    assert env.agents == []
    with pytest.raises(RuntimeError):
        env.step({})


def test_seeded_resets_reproducible():
    a, b = _env(layout="inner-random"), _env(layout="inner-random")
    seq_a, seq_b = [], []
    for env, seq in ((a, seq_a), (b, seq_b)):
        for s in (7, 7, 11):
            obs, _ = env.reset(seed=s)
            seq.append((env.image_index, env.poses.clone()))
        # unseeded resets continue the seeded stream, so they are reproducible too
        for _ in range(3):
            env.reset()
            seq.append((env.image_index, env.poses.clone()))
    for (ia, pa), (ib, pb) in zip(seq_a, seq_b):
        assert ia == ib and torch.equal(pa, pb)
    assert seq_a[0][0] == seq_a[1][0] and torch.equal(seq_a[0][1], seq_a[1][1])


def test_image_choice_uniform_and_index_option():
    env = _env(n=5)
    seen = set()
    for s in range(60):
        env.reset(seed=s)
        seen.add(env.image_index)
    assert seen == set(range(5))
    env.reset(seed=0, options={"index": 2})
    assert env.image_index == 2
    with pytest.raises(IndexError):
        env.reset(options={"index": 5})


@pytest.mark.parametrize("layout", ["random", "inner-random"])
def test_random_layout(layout):
    env = _env(n_agents=4, window=4, layout=layout)
    poses = []
    for s in range(5):
        obs, _ = env.reset(seed=s)
        for a in env.agents:
            assert env.observation_space(a).contains(obs[a])
        poses.append(env.poses.clone())
    assert any(not torch.equal(poses[0], p) for p in poses[1:])  # random layouts vary per episode
    for _ in range(env.horizon):
        obs, *_ = env.step({a: env.action_space(a).sample() for a in env.agents})
        for a, o in obs.items():
            assert env.observation_space(a).contains(o)


def test_three_channel_32x32():
    images, labels = _data(n=4, c=3, h=32, w=32)
    env = ImageClassificationEnv(images.numpy(), labels.numpy(), n_agents=2, window=8, horizon=4, render_mode="rgb_array")
    obs, _ = env.reset(seed=0)
    assert obs["agent_0"]["window"].shape == (3, 8, 8)
    assert env.state().shape == (3, 32, 32)
    np.testing.assert_array_equal(env.observation_space("agent_0")["pose"].high, [24, 24])
    for _ in range(4):
        obs, *_ = env.step({a: env.action_space(a).sample() for a in env.agents})
    frame = env.render()
    assert frame.dtype == np.uint8 and frame.ndim == 3 and frame.shape[2] == 3
    assert frame.shape[0] == frame.shape[1] == 32 * (224 // 32)


def test_render_outlines_windows():
    env = _env(n_agents=2, window=4, layout="0,0;24,24", render_mode="rgb_array")
    env.reset(seed=0)
    frame = env.render()
    scale = 224 // 28
    assert frame.shape == (28 * scale, 28 * scale, 3)
    np.testing.assert_array_equal(frame[0, 0], [230, 25, 75])
    np.testing.assert_array_equal(frame[-1, -1], [60, 180, 75])
    with pytest.warns(UserWarning):
        assert _env().render() is None  # no render_mode


def test_bad_arguments():
    images, labels = _data()
    with pytest.raises(ValueError):
        ImageClassificationEnv(images * 2, labels)
    with pytest.raises(ValueError):
        ImageClassificationEnv(images, labels[:3])
    with pytest.raises(ValueError):
        ImageClassificationEnv(images, labels, layout="nowhere")
    with pytest.raises(ValueError):
        ImageClassificationEnv(images, labels, render_mode="human")
    env = ImageClassificationEnv(images, labels)
    env.reset(seed=0)
    with pytest.raises(ValueError):
        env.step({"agent_0": 0})  # agent_1 missing
    with pytest.raises(ValueError):
        env.step({"agent_0": 0, "agent_1": 4})
