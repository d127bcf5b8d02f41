"""One step, many drivers: the rollout's per-step and batched-over-time paths, and a per-agent
("agent process") loop over agents/step.py, all compute the same episodes."""
from __future__ import annotations

import pytest
import torch

from agents import step as agent_step
from agents import world
from agents.config import ModelConfig, WorldConfig
from agents.graph import load_graph
from agents.net import AgentNet
from learner.rollout import rollout
from support.blank import blanked, window_class

H, W = 12, 10
MODEL = ModelConfig(window=4, channels=2, image_height=H, image_width=W, hidden=12, message=5, classes=6, conv1=4, conv2=4)
TOL = dict(atol=1e-5, rtol=1e-5)


def _setup(B=2, R=3, N=3, layout="random", seed=0):
    torch.manual_seed(seed)
    net = AgentNet(MODEL)
    g = torch.Generator().manual_seed(seed + 1)
    images = torch.rand(B, MODEL.channels, H, W, generator=g)
    poses0 = world.initial_poses(layout, B * R, N, H, W, MODEL.window, g).view(B, R, N, 2)
    return net, images, poses0


def _manual_rollout(net, images, poses, mix, communicate=True):
    """The rollout loop by hand for known poses (T, B, R, N, 2), m(0) = 0: returns q and the messages."""
    T, B, R, N, _ = poses.shape
    G, rows = B * R, B * R * N
    n, n_m = net.cfg.hidden, net.cfg.message
    index = torch.arange(B).repeat_interleave(R * N)
    state = agent_step.initial_state(rows, n)
    inbox = torch.zeros(G, N, n_m)
    sent = []
    for t in range(T):
        p = poses[t].reshape(rows, 2)
        obs = world.observe(images, index, p, net.cfg.window)
        percept = agent_step.perceive(net, obs, world.normalise_pose(p, H, W, net.cfg.window), decide=False)
        out = agent_step.step(net, state, percept, inbox, mix, decide=False)
        state = out.state
        sent.append(out.message.view(B, R, N, n_m))
        if communicate:
            inbox = out.message.view(G, N, n_m)
    return agent_step.predict(net, state).view(B, R, N, -1), torch.stack(sent)


@pytest.mark.parametrize("policy", ["sample", "greedy"])
@pytest.mark.parametrize("stride,communicate", [(0, True), (2, True), (3, False)])
def test_replay_reproduces_the_per_step_path(policy, stride, communicate):
    net, images, poses0 = _setup()
    cfg = WorldConfig(window=4, stride=stride, horizon=6)
    mix = load_graph("complete", 3).mix_matrix()
    g = torch.Generator().manual_seed(7)
    live = rollout(net, images, poses0, mix, cfg, policy, generator=g, communicate=communicate)
    T, (B, R, N) = cfg.horizon, poses0.shape[:3]
    assert live.actions.shape == (T - 1, B, R, N) and live.poses.shape == (T, B, R, N, 2)
    assert torch.equal(live.poses[0], poses0)
    assert live.log_prob.shape == (B, R) and (live.log_prob < 0).all()
    replay = rollout(net, images, poses0, mix, cfg, "replay", actions=live.actions, communicate=communicate)
    assert torch.equal(replay.actions, live.actions)
    assert torch.equal(replay.poses, live.poses)
    assert torch.allclose(replay.q, live.q, **TOL)
    assert torch.allclose(replay.q_bar, live.q_bar, **TOL)
    assert torch.allclose(replay.log_prob, live.log_prob, **TOL)
    # the poses are g(p, a) of the recorded actions
    for t in range(T - 1):
        moved = world.move(live.poses[t].reshape(-1, 2), live.actions[t].reshape(-1), cfg.move, H, W, 4)
        assert torch.equal(moved, live.poses[t + 1].reshape(-1, 2))


def test_replay_of_other_actions_differs_and_uniform_matches_its_replay():
    net, images, poses0 = _setup()
    cfg = WorldConfig(window=4, stride=2, horizon=5)
    mix = load_graph("directed-ring", 3).mix_matrix()
    walk = rollout(net, images, poses0, mix, cfg, "uniform", generator=torch.Generator().manual_seed(3))
    assert not walk.log_prob.any()
    replay = rollout(net, images, poses0, mix, cfg, "replay", actions=walk.actions)
    assert torch.equal(replay.poses, walk.poses)
    assert torch.allclose(replay.q, walk.q, **TOL)  # q does not depend on the decision cell
    assert (replay.log_prob < 0).all()
    other = rollout(net, images, poses0, mix, cfg, "replay", actions=(walk.actions + 1) % 4)
    assert not torch.allclose(other.q, walk.q, **TOL)  # the test above can fail


def test_replay_needs_actions_of_the_right_shape():
    net, images, poses0 = _setup()
    cfg = WorldConfig(window=4, horizon=4)
    mix = load_graph("complete", 3).mix_matrix()
    with pytest.raises(ValueError, match="replay needs actions"):
        rollout(net, images, poses0, mix, cfg, "replay")
    with pytest.raises(ValueError, match="replay needs actions"):
        rollout(net, images, poses0, mix, cfg, "replay", actions=torch.zeros(4, 2, 3, 3, dtype=torch.long))


@pytest.mark.parametrize("communicate", [True, False])
def test_rollout_matches_a_manual_loop_and_first_inbox_is_zero(communicate):
    net, images, poses0 = _setup()
    cfg = WorldConfig(window=4, stride=3, horizon=5)
    mix = load_graph("directed-ring", 3).mix_matrix()
    out = rollout(net, images, poses0, mix, cfg, "uniform", generator=torch.Generator().manual_seed(0),
                  communicate=communicate, record_messages=True)
    assert out.messages.shape == (5, 2, 3, 3, MODEL.message)
    q, sent = _manual_rollout(net, images, out.poses, mix, communicate)  # its first inbox is zero
    assert torch.allclose(out.messages, sent, **TOL)
    assert torch.allclose(out.q, q, **TOL)
    # with a non-zero first inbox the first message would differ, so the check above can fail
    rows = poses0.numel() // 2
    p = poses0.reshape(rows, 2)
    percept = agent_step.perceive(net, world.observe(images, torch.arange(2).repeat_interleave(9), p, 4),
                                  world.normalise_pose(p, H, W, 4), decide=False)
    busy = agent_step.step(net, agent_step.initial_state(rows, MODEL.hidden), percept, torch.ones(6, 3, MODEL.message), mix, False)
    assert not torch.allclose(busy.message.view(2, 3, 3, -1), out.messages[0], **TOL)


def test_first_message_does_not_depend_on_communication_but_later_ones_do():
    net, images, poses0 = _setup()
    cfg = WorldConfig(window=4, horizon=4)
    mix = load_graph("complete", 3).mix_matrix()
    walk = rollout(net, images, poses0, mix, cfg, "uniform", generator=torch.Generator().manual_seed(1))
    on = rollout(net, images, poses0, mix, cfg, "replay", actions=walk.actions, record_messages=True)
    off = rollout(net, images, poses0, mix, cfg, "replay", actions=walk.actions, record_messages=True, communicate=False)
    assert torch.allclose(on.messages[0], off.messages[0], **TOL)  # m(0) = 0 either way
    assert not torch.allclose(on.messages[1], off.messages[1], **TOL)
    assert not torch.allclose(on.q, off.q, **TOL)


def _per_agent_rollout(net, images, poses0, graph, cfg, policy, actions=None):
    """Each agent stepped on its own, as an agent process would: rows = B·R, its own inbox and mix."""
    B, R, N, _ = poses0.shape
    G, f, n_m = B * R, cfg.window, net.cfg.message
    index = torch.arange(B).repeat_interleave(R)
    poses = [poses0[:, :, i].reshape(G, 2) for i in range(N)]
    states = [agent_step.initial_state(G, net.cfg.hidden) for _ in range(N)]
    outbox = [None] * N  # what each agent sent at the previous step (nothing before step 0)
    trail = [[p] for p in poses]
    for t in range(cfg.horizon):
        sent = []
        for i in range(N):
            ins = graph.in_neighbours(i)
            if t == 0:
                inbox = agent_step.zero_inbox(G, len(ins), n_m)  # m(0) = 0
            else:
                inbox = torch.stack([outbox[j] for j in ins], dim=1)  # (G, K, n_m), in_neighbours order
            obs = world.observe(images, index, poses[i], f)
            percept = agent_step.perceive(net, obs, world.normalise_pose(poses[i], H, W, f), decide=True)
            out = agent_step.step(net, states[i], percept, inbox, graph.local_mix(i), decide=True)
            states[i] = out.state
            sent.append(out.message)
            if t < cfg.horizon - 1:
                a = out.logits.argmax(dim=1) if policy == "greedy" else actions[t, :, :, i].reshape(G)
                poses[i] = world.move(poses[i], a, cfg.move, H, W, f)
                trail[i].append(poses[i])
        outbox = sent
    q = torch.stack([agent_step.predict(net, s) for s in states], dim=1).view(B, R, N, -1)
    trails = torch.stack([torch.stack(tr) for tr in trail], dim=2).view(cfg.horizon, B, R, N, 2)
    return q, trails


@pytest.mark.parametrize("spec,n", [("directed-ring", 3), ("complete", 3), ("star", 4)])
@pytest.mark.parametrize("policy", ["greedy", "replay"])
def test_agent_process_loop_matches_the_vectorized_rollout(spec, n, policy):
    graph = load_graph(spec, n)
    net, images, poses0 = _setup(N=n)
    cfg = WorldConfig(window=4, stride=2, horizon=5)
    mix = graph.mix_matrix()
    actions = None
    if policy == "replay":
        actions = rollout(net, images, poses0, mix, cfg, "sample", generator=torch.Generator().manual_seed(5)).actions
    vec = rollout(net, images, poses0, mix, cfg, policy, actions=actions)
    q, trails = _per_agent_rollout(net, images, poses0, graph, cfg, policy, vec.actions)
    assert torch.equal(trails, vec.poses)
    assert torch.allclose(q, vec.q, **TOL)
    # messages matter here: without them the per-agent q would differ
    vec_off = rollout(net, images, poses0, mix, cfg, "replay", actions=vec.actions, communicate=False)
    assert not torch.allclose(vec_off.q, vec.q, **TOL)


def _bordered_images(B, C, g):
    """Images with a blank border, a uniform grey block and random pixels: windows that are alike
    across images (blank, grey) and windows that are not."""
    images = torch.zeros(B, C, H, W)
    images[:, :, 3:9, 2:8] = torch.rand(B, C, 6, 6, generator=g)
    images[0, :, 0:4, 6:10] = 0.5  # uniform, but only in image 0
    images[1:, :, 8:12, 0:4] = 0.5
    images[:, -1, 8:12, 6:10] = 0.25  # uniform per channel (with two, the channels differ)
    return images


@pytest.mark.parametrize("channels", [1, 2])  # one channel: uniform_windows' one-key path (MNIST's)
@pytest.mark.parametrize("decide", [False, True])
def test_perceive_rows_shares_uniform_windows_across_images_exactly(decide, channels):
    """perceive_rows computes one percept per distinct (content, pose): the same values and gradients
    as perceiving every row by itself, with blank windows of different images merged."""
    from dataclasses import replace

    from agents.perception import perceive_rows, uniform_windows

    torch.manual_seed(0)
    model = replace(MODEL, channels=channels)
    net = AgentNet(model)
    g = torch.Generator().manual_seed(5)
    B, rows = 4, 300
    images = _bordered_images(B, channels, g)
    index = torch.randint(0, B, (rows,), generator=g)
    poses = world.initial_poses("random", rows, 1, H, W, MODEL.window, g).view(rows, 2)
    obs = world.observe(images, index, poses, MODEL.window)
    groups, regroup = uniform_windows(obs, poses)
    # rows merge exactly when their windows are uniform, equal and at the same pose
    same = regroup[:, None] == regroup[None, :]
    flat = obs.reshape(rows, -1)
    uniform = (obs.reshape(rows, channels, -1) == obs.reshape(rows, channels, -1)[:, :, :1]).all(2).all(1)
    alike = (flat[:, None] == flat[None, :]).all(2) & (poses[:, None] == poses[None, :]).all(2) & uniform[:, None]
    assert torch.equal(same, alike | torch.eye(rows, dtype=torch.bool))
    assert groups == len(torch.unique(regroup)) and groups < rows
    merged_across_images = same & (index[:, None] != index[None, :])
    assert merged_across_images.any()  # the blank border of different images is one percept

    def both():
        fast = perceive_rows(net, images, index, poses, MODEL.window, decide)
        slow = agent_step.perceive(net, obs, world.normalise_pose(poses, H, W, MODEL.window), decide)
        return fast, slow

    fast, slow = both()
    assert torch.allclose(fast, slow, **TOL)
    weights = torch.randn(slow.shape, generator=g)
    grads = []
    for out in both():
        net.zero_grad()
        (out * weights).sum().backward()
        grads.append([p.grad.clone() for p in net.parameters() if p.grad is not None])
    assert len(grads[0]) == len(grads[1]) > 0
    for a, b in zip(*grads):
        assert torch.allclose(a, b, atol=1e-4, rtol=1e-4)


def test_uniform_windows_merges_nothing_in_random_images():
    from agents.perception import uniform_windows

    g = torch.Generator().manual_seed(1)
    obs = torch.rand(50, 2, 4, 4, generator=g)
    assert uniform_windows(obs, torch.zeros(50, 2, dtype=torch.long)) is None
    blank = torch.zeros(50, 2, 4, 4)
    poses = torch.stack([torch.arange(50) % 5, torch.zeros(50, dtype=torch.long)], dim=1)
    groups, regroup = uniform_windows(blank, poses)
    assert groups == 5 and torch.equal(regroup, torch.arange(50) % 5)


def test_gather_rows_equals_index_select_in_value_and_gradient():
    from agents.perception import gather_rows

    g = torch.Generator().manual_seed(2)
    src = torch.randn(7, 3, generator=g, requires_grad=True)
    index = torch.tensor([0, 3, 3, 6, 1, 3, 0])
    probe = torch.randn(7, 3, generator=g)
    got, want = gather_rows(src, index), src.index_select(0, index)
    assert torch.equal(got, want)
    (g_got,) = torch.autograd.grad((got * probe).sum(), src)
    (g_want,) = torch.autograd.grad((want * probe).sum(), src)
    assert torch.allclose(g_got, g_want, atol=1e-6)
    assert not g_got[[2, 4, 5]].any() and g_got[3].abs().sum() > 0  # rows never gathered get none


def test_blank_keys_alias_exactly_the_windows_that_are_blank_in_several_images():
    from agents.perception import blank_keys

    g = torch.Generator().manual_seed(3)
    B, f = 4, MODEL.window
    images = blanked(torch.rand(B, MODEL.channels, H, W, generator=g), g)
    alias = blank_keys(images, f)
    P, wide = (H - f + 1) * (W - f + 1), W - f + 1
    firsts = {}
    for key in range(B * P):
        image, y, x = key // P, key % P // wide, key % P % wide
        firsts.setdefault(window_class(images, image, y, x, f), key)  # keys ascend: the first image's key wins
    want = torch.tensor([firsts[window_class(images, k // P, k % P // wide, k % P % wide, f)] for k in range(B * P)])
    assert alias is not None and torch.equal(alias, want)
    assert 0 < int((alias != torch.arange(B * P)).sum()) < B * P // 2  # some windows share a key, most keep their own
    assert blank_keys(torch.rand(B, MODEL.channels, H, W, generator=g), f) is None  # nothing blank twice: no map
    assert blank_keys(images[:1], f) is None


@pytest.mark.parametrize("decide,blank", [(False, False), (True, False), (True, True)])
def test_an_agents_seen_percepts_are_every_rows_percepts_over_the_steps(decide, blank):
    """agents/perception.SeenPercepts, fed a batch's steps one after another, returns each row's percept as
    perceiving it alone would, and perceives a window only the first time any row of any step is at it (or,
    for a blank window, at that pose in any image)."""
    from agents.perception import SeenPercepts

    torch.manual_seed(0)
    net = AgentNet(MODEL).eval()
    g = torch.Generator().manual_seed(6)
    B, rows, steps = 3, 40, 5
    images = torch.rand(B, MODEL.channels, H, W, generator=g)
    if blank:
        images = blanked(images, g)
    index = torch.randint(0, B, (rows,), generator=g)
    pose = world.initial_poses("random", rows, 1, H, W, MODEL.window, g).view(rows, 2)
    seen = SeenPercepts(net, images, MODEL.window, steps * rows, decide)
    assert (seen.alias is not None) == blank
    perceived, known, pairs = [], set(), set()
    hook = net.features.register_forward_hook(lambda m, args, out: perceived.append(out.shape[0]))
    try:
        with torch.inference_mode():
            for t in range(steps):
                got = seen(index, pose)
                at = list(zip(index.tolist(), pose[:, 0].tolist(), pose[:, 1].tolist()))
                pairs |= set(at)
                new = {window_class(images, *row, MODEL.window) for row in at} - known
                known |= new
                assert perceived == ([len(new)] if new else []), t  # only the windows no earlier step saw
                obs = world.observe(images, index, pose, MODEL.window)
                want = agent_step.perceive(net, obs, world.normalise_pose(pose, H, W, MODEL.window), decide)
                assert got.shape == want.shape and torch.allclose(got, want, **TOL), t
                perceived.clear()
                pose = world.move(pose, torch.randint(0, 4, (rows,), generator=g), 2, H, W, MODEL.window)
    finally:
        hook.remove()
    assert seen.size == len(known) < steps * rows
    assert (len(known) < len(pairs)) == blank  # blank windows of several images perceived once
