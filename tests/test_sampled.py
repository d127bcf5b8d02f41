"""learner/sampled.py (the paper's stage 2 in two passes) against the per-step autograd path: the
same episodes, log p, q, loss and gradients."""
from __future__ import annotations

import pytest
import torch

from agents import world
from agents.config import ModelConfig, WorldConfig
from agents.graph import load_graph
from agents.net import DECISION_MODULES, PERCEPTION_MODULES, AgentNet
from learner import sampled
from learner.loss import generalized_pg_loss, reward
from learner.rollout import rollout
from support.blank import blanked, classes_seen

H, W = 16, 14
MODEL = ModelConfig(window=4, channels=2, image_height=H, image_width=W, hidden=12, message=5, classes=6, conv1=4, conv2=4)


def close(a: torch.Tensor, b: torch.Tensor, rel: float = 1e-4) -> bool:
    """a equals b up to float rounding, relative to b's largest entry (gradients here are ~1e-4 in size)."""
    return bool((a - b).abs().max() <= rel * b.abs().max() + 1e-12)


def _net(seed=0):
    torch.manual_seed(seed)
    net = AgentNet(MODEL)
    for name in PERCEPTION_MODULES:
        getattr(net, name).requires_grad_(False)
    return net


def _both(net, images, labels, poses0, mix, cfg, modules=DECISION_MODULES, **kw):
    """(loss, gradients of `modules`, rollout) of each path."""
    out = []
    for fast in (True, False):
        net.zero_grad(set_to_none=True)
        ro = rollout(net, images, poses0, mix, cfg, "sample", fast=fast, **kw)
        loss = generalized_pg_loss(ro.log_prob, reward(ro.q_bar, labels, "ce"), baseline=True)
        loss.backward()
        out.append((loss.detach(), [torch.zeros_like(p) if p.grad is None else p.grad.clone() for p in net.parameters_of(modules)], ro))
    return out


@pytest.mark.parametrize("layout,graph,stride,communicate,horizon,blank", [
    ("inner", "complete", 0, True, 6, False), ("random", "directed-ring", 2, True, 5, False),
    ("corners", "star", 3, False, 4, False), ("inner", "complete", 0, True, 2, False), ("random", "complete", 2, True, 6, True)])
def test_two_passes_equal_the_per_step_path(layout, graph, stride, communicate, horizon, blank):
    """`blank`: images with blank blocks, whose blank windows the percept table shares across images."""
    net = _net()
    g = torch.Generator().manual_seed(1)
    B, R, N = 3, 4, 3 if graph != "star" else 4
    images, labels = torch.rand(B, MODEL.channels, H, W, generator=g), torch.randint(0, 6, (B,), generator=g)
    if blank:
        images = blanked(images, g)
    poses0 = world.initial_poses(layout, B * R, N, H, W, 4, g).view(B, R, N, 2)
    cfg = WorldConfig(window=4, stride=stride, horizon=horizon, layout=layout)
    noise = torch.rand(max(horizon - 1, 0), B, R, N, generator=g)
    assert sampled.applies(net, "sample", False, False)
    (fast_loss, fast_grads, fast), (slow_loss, slow_grads, slow) = _both(
        net, images, labels, poses0, load_graph(graph, N).mix_matrix(), cfg, noise=noise, communicate=communicate)
    assert torch.equal(fast.actions, slow.actions) and torch.equal(fast.poses, slow.poses)
    assert torch.allclose(fast.q, slow.q, atol=1e-5, rtol=1e-5)
    assert torch.allclose(fast.log_prob, slow.log_prob, atol=1e-5, rtol=1e-5)
    assert torch.allclose(fast_loss, slow_loss, atol=1e-6, rtol=1e-5)
    assert len(fast_grads) == len(slow_grads) == sum(1 for _ in net.parameters_of(DECISION_MODULES))
    for a, b in zip(fast_grads, slow_grads):
        assert close(a, b)
    if horizon > 1:
        assert all(gr.abs().sum() > 0 for gr in slow_grads)  # every decision weight got a gradient: not vacuous
        assert fast.log_prob.requires_grad and not fast.q.requires_grad
    classes, pairs = classes_seen(images, slow.poses, 4)
    assert (classes < pairs) == blank  # the blank case did meet windows blank in several images


@pytest.mark.parametrize("layout,communicate,blank", [("inner", True, False), ("random", False, False), ("random", True, True)])
def test_policy_trains_all_perceives_lazily_with_the_per_step_paths_gradients(layout, communicate, blank):
    """--policy-trains all (learner/sampled_all.py): perception once per distinct window of the batch
    (`blank`: and once per pose for windows blank in several images) gives every module the per-step path's
    loss and gradients."""
    net = _net()
    net.requires_grad_(True)
    g = torch.Generator().manual_seed(4)
    B, R, N, T = 3, 4, 2, 5
    images, labels = torch.rand(B, MODEL.channels, H, W, generator=g), torch.randint(0, 6, (B,), generator=g)
    if blank:
        images = blanked(images, g)
    poses0 = world.initial_poses(layout, B * R, N, H, W, 4, g).view(B, R, N, 2)
    assert not sampled.applies(net, "sample", True, False)
    (fast_loss, fast_grads, fast), (slow_loss, slow_grads, slow) = _both(
        net, images, labels, poses0, load_graph("complete", N).mix_matrix(), WorldConfig(window=4, horizon=T, layout=layout),
        PERCEPTION_MODULES + DECISION_MODULES, noise=torch.rand(T - 1, B, R, N, generator=g), communicate=communicate)
    assert torch.equal(fast.actions, slow.actions) and torch.equal(fast.poses, slow.poses)
    assert torch.allclose(fast.q_bar, slow.q_bar, atol=1e-5) and torch.allclose(fast.log_prob, slow.log_prob, atol=1e-5)
    assert torch.allclose(fast_loss, slow_loss, atol=1e-6, rtol=1e-5)
    assert len(fast_grads) == len(list(net.parameters()))
    for a, b in zip(fast_grads, slow_grads):
        assert close(a, b)
    talking = [p.numel() for name in ("decoder", "message") for p in getattr(net, name).parameters()]
    assert sum(gr.abs().sum() > 0 for gr in slow_grads) >= len(slow_grads) - (0 if communicate else len(talking))
    classes, pairs = classes_seen(images, slow.poses, 4)
    assert (classes < pairs) == blank  # the blank case did meet windows blank in several images


def test_two_passes_draw_from_the_generator_as_the_per_step_path_does():
    net = _net(1)
    g = torch.Generator().manual_seed(2)
    images, labels = torch.rand(2, MODEL.channels, H, W, generator=g), torch.randint(0, 6, (2,), generator=g)
    poses0 = world.initial_poses("random", 6, 2, H, W, 4, g).view(2, 3, 2, 2)
    cfg = WorldConfig(window=4, horizon=5)
    mix = load_graph("complete", 2).mix_matrix()
    runs = []
    for fast in (True, False):
        ro = rollout(net, images, poses0, mix, cfg, "sample", generator=torch.Generator().manual_seed(9), fast=fast)
        runs.append(ro)
    assert torch.equal(runs[0].actions, runs[1].actions)
    assert torch.allclose(runs[0].log_prob, runs[1].log_prob, atol=1e-5)


def test_other_stages_keep_the_per_step_path():
    net = _net()
    assert sampled.applies(net, "sample", False, False)
    assert not sampled.applies(net, "sample", True, False)  # --policy-trains all
    assert not sampled.applies(net, "greedy", False, False)
    assert not sampled.applies(net, "sample", False, True)  # messages recorded
    with torch.no_grad():
        assert not sampled.applies(net, "sample", False, False)  # evaluation
    net.requires_grad_(False)
    assert not sampled.applies(net, "sample", False, False)


def test_fused_cell_equals_the_gated_cell():
    net = _net()
    g = torch.Generator().manual_seed(3)
    n = MODEL.hidden
    pre, dbar, h, c = (torch.randn(7, k, generator=g) * 3 for k in (4 * n, n, n, n))
    want_h, want_c = net.decision(pre, dbar, h, c)
    with torch.no_grad():
        got_h, got_c, gates, tc = sampled.fused_cell(net.decision, pre.clone(), dbar, h, c)
    assert torch.allclose(got_h, want_h, atol=1e-6) and torch.allclose(got_c, want_c, atol=1e-6)
    assert torch.allclose(tc, torch.tanh(want_c), atol=1e-6)


@pytest.mark.parametrize("spec,n", [("complete", 2), ("complete", 3), ("directed-ring", 3), ("star", 4), ("ring", 4)])
def test_mixer_equals_mix_messages(spec, n):
    from agents import step as agent_step

    net = _net()
    mix = load_graph(spec, n).mix_matrix()
    inbox = torch.randn(5, n, MODEL.message, generator=torch.Generator().manual_seed(6))
    want = agent_step.mix_messages(net, inbox, mix)
    got = sampled.mixer(mix)(net, inbox)
    assert got.shape == want.shape and torch.allclose(got, want, atol=1e-6)
    if spec in ("complete", "directed-ring") and (spec != "complete" or n == 2):
        assert torch.equal(got, want)  # one in-neighbour of weight 1: the very same values



def test_policy_trains_all_backward_twice_and_frees_its_tables(monkeypatch):
    """retain_graph: a second backward gives the same gradients; and once the graph is dropped the
    percept tables are freed (they sit beside autograd's graph, so a reference cycle would leak them)."""
    import gc
    import weakref

    from learner.sampled_all import LazyPercepts

    made = []
    init = LazyPercepts.__init__

    def recording_init(self, *args):
        init(self, *args)
        made.append(weakref.ref(self))

    monkeypatch.setattr(LazyPercepts, "__init__", recording_init)

    net = _net()
    net.requires_grad_(True)
    g = torch.Generator().manual_seed(5)
    images, labels = torch.rand(2, MODEL.channels, H, W, generator=g), torch.randint(0, 6, (2,), generator=g)
    poses0 = world.initial_poses("inner", 6, 2, H, W, 4, g).view(2, 3, 2, 2)
    ro = rollout(net, images, poses0, load_graph("complete", 2).mix_matrix(), WorldConfig(window=4, horizon=4), "sample",
                 noise=torch.rand(3, 2, 3, 2, generator=g))
    loss = generalized_pg_loss(ro.log_prob, reward(ro.q_bar, labels, "l2"))
    grads = []
    for retain in (True, False):
        net.zero_grad(set_to_none=True)
        loss.backward(retain_graph=retain)
        grads.append([p.grad.clone() for p in net.parameters_of(PERCEPTION_MODULES)])
    assert all(torch.allclose(a, b) for a, b in zip(*grads)) and any(a.abs().sum() > 0 for a in grads[0])
    assert len(made) == 1 and made[0]() is not None
    del ro, loss
    gc.collect()
    assert made[0]() is None


def _distinct_histories(poses: torch.Tensor, t: int) -> int:
    """Episodes whose agents' poses up to step t differ, counted per image (poses (T, B, R, N, 2))."""
    hist = poses[: t + 1].permute(1, 2, 0, 3, 4).flatten(2)
    return sum(len(torch.unique(hist[b], dim=0)) for b in range(hist.shape[0]))


@pytest.mark.parametrize("trains", ["decision", "all"])
@pytest.mark.parametrize("graph,N,recorded", [("complete", 2, False), ("directed-ring", 3, False), ("complete", 2, True)])
def test_episodes_that_have_not_parted_step_once_with_the_per_step_paths_values(trains, graph, N, recorded):
    """A confident policy keeps an image's rollouts together for a while (learner/branches.py): the groups'
    rows give the per-step path's episodes, q, log p, loss and gradients, while they hold together, split and
    part (checked: the histories below are neither all alike nor all apart)."""
    net = _net(2)
    if trains == "all":
        net.requires_grad_(True)
    with torch.no_grad():  # π ≈ (0.9, 0.05, 0.03, 0.03) for every input: rollouts part now and then
        net.policy[-1].weight.mul_(0.01)
        net.policy[-1].bias.copy_(torch.tensor([3.5, 0.5, 0.0, 0.0]))
    g = torch.Generator().manual_seed(7)
    B, R, T = 3, 5, 6
    images, labels = torch.rand(B, MODEL.channels, H, W, generator=g), torch.randint(0, 6, (B,), generator=g)
    poses0 = world.initial_poses("inner", B * R, N, H, W, 4, g).view(B, R, N, 2)
    cfg = WorldConfig(window=4, stride=2, horizon=T, layout="inner")
    if recorded:  # the swarm's learner: moves given; rollouts 0-2 of each image alike, 3 and 4 their own
        moves = torch.randint(0, 4, (T - 1, B, 1, N), generator=g).expand(T - 1, B, 3, N)
        draw = dict(actions=torch.cat([moves, torch.randint(0, 4, (T - 1, B, 2, N), generator=g)], dim=2))
    else:
        draw = dict(noise=torch.rand(T - 1, B, R, N, generator=g))
    modules = DECISION_MODULES if trains == "decision" else PERCEPTION_MODULES + DECISION_MODULES
    (fast_loss, fast_grads, fast), (slow_loss, slow_grads, slow) = _both(
        net, images, labels, poses0, load_graph(graph, N).mix_matrix(), cfg, modules, **draw)
    assert torch.equal(fast.actions, slow.actions) and torch.equal(fast.poses, slow.poses)
    # split after the first move, but stepped as groups there (at most 3/4 of the episodes apart) and never all apart
    assert B < _distinct_histories(fast.poses, 1) <= B * R * 3 // 4 and _distinct_histories(fast.poses, T - 1) < B * R
    assert torch.allclose(fast.q, slow.q, atol=1e-5, rtol=1e-5)
    assert torch.allclose(fast.log_prob, slow.log_prob, atol=1e-5, rtol=1e-5)
    assert torch.allclose(fast_loss, slow_loss, atol=1e-6, rtol=1e-5)
    for a, b in zip(fast_grads, slow_grads):
        assert close(a, b)
    assert all(gr.abs().sum() > 0 for gr in fast_grads[-4:])  # the decision cell's and policy's: not vacuous


def test_branches_group_episodes_by_image_and_poses_so_far():
    from learner.branches import Branches

    image = torch.tensor([0, 0, 0, 1, 1, 1])
    start = torch.tensor([[3, 4], [3, 4], [3, 4], [3, 4], [3, 4], [5, 4]])  # (episodes, agents): position indices
    groups = Branches(image, start, positions=10)
    assert groups.count == 3 and groups.rows == 6 and groups.parent is None
    assert groups.member.tolist() == [0, 0, 0, 1, 1, 2]
    assert groups.rep_rows().view(-1, 2)[:, 0].tolist() in ([0, 6, 10], [2, 8, 10], [0, 8, 10], [2, 6, 10], [4, 8, 10])
    assert torch.equal(groups.episode_rows().view(6, 2)[:, 0], groups.member * 2)
    groups.advance(torch.tensor([[3, 5], [3, 5], [3, 6], [3, 4], [3, 4], [5, 5]]))  # episode 2 parts from 0 and 1
    assert groups.count == 4 and groups.parent.tolist() == [0, 0, 1, 2]
    assert groups.parent_rows().tolist() == [0, 1, 0, 1, 2, 3, 4, 5]
    assert groups.member.tolist() == [0, 0, 1, 2, 2, 3]
    groups.advance(torch.tensor([[3, 5], [3, 5], [3, 6], [3, 4], [3, 4], [5, 5]]))  # nobody moved apart: same groups
    assert groups.count == 4 and groups.parent is None and groups.parent_rows() is None
    groups.advance(torch.tensor([[1, 5], [3, 5], [3, 6], [3, 4], [7, 4], [5, 5]]))  # all apart: the episodes, in order
    assert groups.parted and groups.count == 6 and groups.parent.tolist() == [0, 0, 1, 2, 2, 3]
    assert groups.member.tolist() == list(range(6)) and groups.episode_rows() is None and groups.rep_rows() is None
    groups.advance(torch.zeros(6, 2, dtype=torch.long))  # parted episodes never merge again: their histories differ
    assert groups.count == 6 and groups.parent is None
    few = Branches(torch.zeros(8, dtype=torch.long), torch.arange(8).clamp_max(6)[:, None], positions=10)
    assert few.parted and few.count == 8 and few.episode_rows() is None  # 7 groups of 8: each episode its own


def test_branches_keys_do_not_overflow_with_many_agents_and_positions():
    from learner.branches import Branches

    g = torch.Generator().manual_seed(0)
    image = torch.arange(40).repeat_interleave(2)
    start = torch.randint(0, 1 << 20, (40, 6), generator=g).repeat_interleave(2, dim=0)  # (1<<20)^6 overflows int64
    start[1::4, 5] += 1  # every other image: its two episodes part
    groups = Branches(image, start, positions=(1 << 20) + 1)
    assert groups.count == 60 and torch.equal(groups.member[0::4], groups.member[1::4] - 1)
