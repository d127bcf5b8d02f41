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


@pytest.mark.parametrize("layout,graph,stride,communicate,horizon", [
    ("inner", "complete", 0, True, 6), ("random", "directed-ring", 2, True, 5), ("corners", "star", 3, False, 4),
    ("inner", "complete", 0, True, 2)])
def test_two_passes_equal_the_per_step_path(layout, graph, stride, communicate, horizon):
    net = _net()
    g = torch.Generator().manual_seed(1)
    B, R, N = 3, 4, 3 if graph != "star" else 4
    images, labels = torch.rand(B, MODEL.channels, H, W, generator=g), torch.randint(0, 6, (B,), generator=g)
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


@pytest.mark.parametrize("layout,communicate", [("inner", True), ("random", False)])
def test_policy_trains_all_perceives_lazily_with_the_per_step_paths_gradients(layout, communicate):
    """--policy-trains all (learner/sampled_all.py): perception once per distinct window of the batch
    gives every module the per-step path's loss and gradients."""
    net = _net()
    net.requires_grad_(True)
    g = torch.Generator().manual_seed(4)
    B, R, N, T = 3, 4, 2, 5
    images, labels = torch.rand(B, MODEL.channels, H, W, generator=g), torch.randint(0, 6, (B,), generator=g)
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
