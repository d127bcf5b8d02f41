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
