"""agents/env.py, world_env.py and task.py: the world and the paper's task as PettingZoo environments."""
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


# =============================================================================================
# The task (ImageClassificationTask, parallel_env, env, vector_env)

from agents.env import (  # noqa: E402
    ImageClassificationTask,
    VectorImageClassificationTask,
    parallel_env,
    team_reward,
)
from agents.graph import load_graph  # noqa: E402

# The one warning PettingZoo's api_test gives for any Dict action space; the task's action is a dict
# (move, message, vote) on purpose, so this warning alone is let through and every other one fails.
_DICT_ACTION = "Action space for each agent probably should be"


def _strict():
    w = warnings.catch_warnings()
    w.__enter__()
    warnings.simplefilter("error")
    warnings.filterwarnings("ignore", message=_DICT_ACTION)
    return w


def _task(**kw):
    images, labels = _data(**{k: kw.pop(k) for k in ("n", "c", "h", "w") if k in kw})
    return ImageClassificationTask(images, labels, classes=10, **kw)


TASK_CONFIGS = [
    {},
    {"n_agents": 3, "graph": "directed-ring", "window": 6, "stride": 2, "horizon": 4, "layout": "random"},
    {"reward": "neg-ce", "n_agents": 4, "graph": "star"},
    {"reward": "l2", "message_size": 0, "horizon": 1},
    {"c": 3, "h": 32, "w": 32, "window": 8, "layout": "corners", "vote": "scores"},
]


@pytest.mark.parametrize("kw", TASK_CONFIGS)
def test_task_parallel_api(kw):
    w = _strict()
    try:
        parallel_api_test(_task(**kw), num_cycles=50)
    finally:
        w.__exit__(None, None, None)


@pytest.mark.parametrize("kw", TASK_CONFIGS[:3])
def test_task_seed_tests(kw):
    from pettingzoo.test import seed_test

    kw = {**kw, "layout": "inner-random"}  # random starts, so the seed matters beyond the image
    parallel_seed_test(lambda: _task(**kw), num_cycles=20)
    seed_test(lambda: parallel_to_aec(_task(**kw)), num_cycles=20)


@pytest.mark.parametrize("kw", TASK_CONFIGS)
def test_task_aec_api_through_wrapper(kw):
    from pettingzoo.test import api_test

    w = _strict()
    try:
        api_test(parallel_to_aec(_task(**kw)), num_cycles=30)
    finally:
        w.__exit__(None, None, None)


def test_defaults_build_on_mnist(mnist_dir, monkeypatch):
    """parallel_env() and env() with no arguments: MNIST train, N=2, f=4, T=7, like `maic train`."""
    from pettingzoo.test import api_test

    from agents import env as env_module

    monkeypatch.setenv("MAIC_DATA_DIR", str(mnist_dir))
    env_module._images.cache_clear()
    par = parallel_env(download=False)
    assert len(par.images) == 60000 and par.classes == 10 and par.horizon == 7
    assert par.possible_agents == ["agent_0", "agent_1"]
    space = par.observation_space("agent_0")
    assert space["window"].shape == (1, 4, 4) and space["messages"].shape == (1, 12)
    assert par.action_space("agent_1")["message"].shape == (12,) and par.action_space("agent_1")["vote"].n == 10
    w = _strict()
    try:
        parallel_api_test(par, num_cycles=10)
        api_test(env_module.env(split="test", download=False), num_cycles=10)
        parallel_seed_test(lambda: parallel_env(split="test", subset=100, download=False), num_cycles=10)
    finally:
        w.__exit__(None, None, None)
    assert len(parallel_env(split="test", subset=100, download=False).images) == 100


def _act(move=world.RIGHT, message=None, vote=0):
    return {"move": move, "message": message, "vote": vote}


def test_episode_is_T_observations_and_T_minus_1_moves():
    env = _task(n_agents=1, layout="4,4", horizon=4, message_size=0)
    obs, _ = env.reset(seed=0, options={"index": 2})
    poses = [obs["agent_0"]["pose"].tolist()]
    times = [int(obs["agent_0"]["time"])]
    for t in range(4):
        assert env.agents == ["agent_0"]
        obs, rew, term, trunc, infos = env.step({"agent_0": _act(vote=int(env.labels[2]))})
        poses.append(obs["agent_0"]["pose"].tolist())
        times.append(int(obs["agent_0"]["time"]))
        assert term["agent_0"] == (t == 3) and not trunc["agent_0"]
        assert rew["agent_0"] == (1.0 if t == 3 else 0.0)
    # three moves right by the window (stride 0 = f), then the last step's move is not taken
    assert poses == [[4, 4], [4, 8], [4, 12], [4, 16], [4, 16]]
    assert times == [0, 1, 2, 3, 4]
    assert infos["agent_0"] == {"label": int(env.labels[2]), "image_index": 2, "prediction": int(env.labels[2]),
                                "correct": 1.0}
    assert env.agents == []
    with pytest.raises(RuntimeError):
        env.step({})


def test_windows_are_the_worlds():
    images, labels = _data(c=3, h=32, w=32)
    env = ImageClassificationTask(images, labels, n_agents=3, window=8, horizon=5, layout="random", classes=10)
    obs, _ = env.reset(seed=3)
    rng = np.random.default_rng(0)
    while env.agents:
        idx = torch.full((3,), env.image_index, dtype=torch.long)
        expected = world.observe(images, idx, env.poses, 8).numpy()
        for i, a in enumerate(env.possible_agents):
            np.testing.assert_array_equal(obs[a]["window"], expected[i])
            np.testing.assert_array_equal(obs[a]["pose"], env.poses[i].numpy())
        obs, *_ = env.step({a: _act(int(rng.integers(4))) for a in env.agents})


def test_messages_follow_the_graph():
    """Agent i reads its in-neighbours' messages of the previous step, in in_neighbours order;
    zeros at t = 0, padding rows zero, values clipped into [-1, 1]."""
    g = load_graph("star", 4)  # centre 0 hears 1, 2, 3; each leaf hears only 0
    env = _task(n_agents=4, graph="star", message_size=3, horizon=3)
    obs, _ = env.reset(seed=0)
    assert env.observation_space("agent_0")["messages"].shape == (3, 3)
    for a in env.agents:
        np.testing.assert_array_equal(obs[a]["messages"], np.zeros((3, 3), np.float32))
    sent = {f"agent_{i}": np.array([i, -i, 0.25 * i], np.float32) for i in range(4)}
    obs, *_ = env.step({a: _act(message=sent[a]) for a in env.agents})
    clip = {a: np.clip(m, -1, 1) for a, m in sent.items()}
    for i in range(4):
        ins = g.in_neighbours(i)
        got = obs[f"agent_{i}"]["messages"]
        for k, j in enumerate(ins):
            np.testing.assert_array_equal(got[k], clip[f"agent_{j}"])
        np.testing.assert_array_equal(got[len(ins):], 0.0)
    assert env.observation_space("agent_0").contains(obs["agent_0"])


def test_no_message_channel():
    env = _task(message_size=0)
    obs, _ = env.reset(seed=0)
    assert "messages" not in obs["agent_0"] and "message" not in env.action_space("agent_0").spaces


@pytest.mark.parametrize("kind", ["neg-ce", "l2"])
def test_score_rewards_are_maics(kind):
    """The task scores the team with maic's own reward of the consensus average q̄."""
    from learner.loss import reward as maic_reward

    g = torch.Generator().manual_seed(0)
    scores = torch.randn(6, 3, 10, generator=g)
    labels = torch.randint(0, 10, (6,), generator=g)
    got, prediction = team_reward(kind, scores, labels, 10)
    q_bar = scores.mean(1)
    torch.testing.assert_close(got, maic_reward(q_bar[:, None], labels, "ce" if kind == "neg-ce" else "l2")[:, 0])
    assert torch.equal(prediction, q_bar.argmax(-1))


def test_correct_reward_counts_votes_and_splits_ties():
    votes = torch.tensor([[3, 3, 1], [1, 3, 5], [2, 2, 2], [0, 1, 1]])
    labels = torch.tensor([3, 5, 2, 0])
    reward, prediction = team_reward("correct", votes, labels, 10)
    # majority right; a three-way tie with the label in it earns 1/3; unanimous; outvoted
    torch.testing.assert_close(reward, torch.tensor([1.0, 1 / 3, 1.0, 0.0]))
    assert prediction.tolist() == [3, 1, 2, 1]
    scores = torch.zeros(1, 2, 10)
    scores[0, 0, 4], scores[0, 1, 7] = 2.0, 1.0
    assert team_reward("correct", scores, torch.tensor([4]), 10)[0].item() == 1.0


def test_team_reward_through_the_env():
    env = _task(n_agents=2, horizon=2)
    env.reset(seed=0, options={"index": 4})
    label = int(env.labels[4])
    env.step({a: _act() for a in env.agents})
    _, rew, *_ , infos = env.step({"agent_0": _act(vote=label), "agent_1": _act(vote=(label + 1) % 10)})
    assert rew == {"agent_0": 0.5, "agent_1": 0.5}  # one right, one wrong: a tie, half credit
    assert infos["agent_0"]["label"] == label and infos["agent_0"]["correct"] == 0.5


def test_vector_env_matches_parallel_env():
    images, labels = _data(n=6)
    kw = dict(n_agents=3, graph="ring", horizon=5, message_size=4, reward="neg-ce", classes=10)
    vec = VectorImageClassificationTask(images, labels, num_envs=6, **kw)
    vobs, _ = vec.reset(index=torch.arange(6))
    rng = np.random.default_rng(1)
    moves = rng.integers(0, 4, (5, 6, 3))
    messages = rng.normal(size=(5, 6, 3, 4)).astype(np.float32)
    scores = rng.normal(size=(6, 3, 10)).astype(np.float32)
    vrecord, vreward = [vobs], None
    for t in range(5):
        vobs, vreward, done, info = vec.step(torch.from_numpy(moves[t]), torch.from_numpy(messages[t]),
                                             torch.from_numpy(scores) if t == 4 else None)
        vrecord.append(vobs)
        assert done == (t == 4)
    assert torch.equal(info["label"], labels)
    assert not vrecord[0]["messages"].any()  # observations handed out are copies: later steps leave them alone
    for b in range(6):
        par = ImageClassificationTask(images, labels, **kw)
        obs, _ = par.reset(options={"index": b})
        for t in range(6):
            for i, a in enumerate(par.possible_agents):
                np.testing.assert_array_equal(obs[a]["window"], vrecord[t]["window"][b, i].numpy())
                np.testing.assert_array_equal(obs[a]["messages"], vrecord[t]["messages"][b, i].numpy())
                np.testing.assert_array_equal(obs[a]["pose"], vrecord[t]["pose"][b, i].numpy())
            if t == 5:
                break
            obs, rew, *_ = par.step({a: {"move": moves[t, b, i], "message": messages[t, b, i], "vote": scores[b, i]}
                                     for i, a in enumerate(par.possible_agents)})
        assert rew["agent_0"] == pytest.approx(float(vreward[b]))


def test_task_bad_arguments():
    with pytest.raises(ValueError, match="needs class scores"):
        _task(reward="neg-ce", vote="discrete")
    with pytest.raises(ValueError, match="unknown reward"):
        _task(reward="accuracy")
    with pytest.raises(ValueError, match="labels must lie"):
        ImageClassificationTask(*_data(), classes=3)
    env = _task(horizon=2)
    env.reset(seed=0)
    with pytest.raises(ValueError, match="dict"):
        env.step({"agent_0": 1, "agent_1": 1})
    env.step({a: {"move": 0} for a in env.agents})  # message and vote may be left out before the end
    with pytest.raises(ValueError, match="needs a 'vote'"):
        env.step({a: {"move": 0} for a in env.agents})
    with pytest.raises(ValueError, match="not a class"):
        env.step({a: _act(vote=10) for a in env.agents})


def test_ippo_example_trains_a_few_iterations(mnist_dir, monkeypatch, tmp_path):
    """examples/ippo.py runs end to end on the task (tiny budget) and reports a test accuracy."""
    import importlib.util
    import json
    from pathlib import Path

    from agents import env as env_module

    monkeypatch.setenv("MAIC_DATA_DIR", str(mnist_dir))
    env_module._images.cache_clear()
    path = Path(__file__).resolve().parents[1] / "examples" / "ippo.py"
    spec = importlib.util.spec_from_file_location("maic_example_ippo", path)
    module = importlib.util.module_from_spec(spec)
    spec.loader.exec_module(module)
    out = tmp_path / "ippo.json"
    result = module.main(["--iterations", "2", "--num-envs", "64", "--hidden", "32", "--update-epochs", "1",
                          "--train-subset", "500", "--eval-images", "200", "--json", str(out)])
    assert result["iterations"] == 2 and result["episodes"] == 128 and result["eval_images"] == 200
    assert 0.0 <= result["test_accuracy"] <= 1.0
    saved = json.loads(out.read_text())
    assert saved["result"] == result and saved["log"][0]["iteration"] == 1


def test_task_renders_and_pickles():
    """render() is the world's (windows outlined); the env pickles, as process-based vectorizers need."""
    import pickle

    env = _task(n_agents=2, layout="0,0;24,24", render_mode="rgb_array")
    env.reset(seed=0)
    env.step({a: _act(world.DOWN) for a in env.agents})  # agent_0 moves down, agent_1 cannot
    frame = env.render()
    scale = 224 // 28
    np.testing.assert_array_equal(frame[4 * scale, 0], [230, 25, 75])  # agent_0's outline moved to y=4
    np.testing.assert_array_equal(frame[-1, -1], [60, 180, 75])
    clone = pickle.loads(pickle.dumps(env))
    a, *_ = env.step({x: _act() for x in env.agents})
    b, *_ = clone.step({x: _act() for x in clone.agents})
    for agent in a:
        for key in a[agent]:
            np.testing.assert_array_equal(a[agent][key], b[agent][key])
