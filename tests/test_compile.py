"""`--compile`: the random walk through torch.compile gives the eager path's predictions, messages
and gradients (learner/rollout.py compiled_walk).

One compilation (inductor, forward and backward: ~40 s on 2 cores) on a small model; replay runs the
same _known_walk with the decision cell on, which the eager tests of tests/test_step.py cover.
"""
from __future__ import annotations

import torch

from agents import world
from agents.config import ModelConfig, WorldConfig
from agents.graph import load_graph
from agents.net import AgentNet
from learner.rollout import rollout, uniform_actions

H, W = 12, 12
MODEL = ModelConfig(window=4, channels=1, image_height=H, image_width=W, hidden=8, message=3, classes=4, conv1=2, conv2=2)


def _grads(net, loss):
    net.zero_grad(set_to_none=True)
    loss.backward()
    return {name: p.grad.clone() for name, p in net.named_parameters() if p.grad is not None}


def test_compiled_walk_matches_eager():
    torch.manual_seed(0)
    net = AgentNet(MODEL)
    g = torch.Generator().manual_seed(1)
    B, R, N, T = 2, 2, 2, 3
    images = torch.rand(B, 1, H, W, generator=g)
    poses0 = world.initial_poses("inner", B * R, N, H, W, MODEL.window, g).view(B, R, N, 2)  # alike: step 0 shared
    mix = load_graph("complete", N).mix_matrix()
    cfg = WorldConfig(window=4, horizon=T)
    actions = uniform_actions(T, B, R, N, MODEL.actions, g, "cpu")
    runs = []
    for compiled in (False, True):
        out = rollout(net, images, poses0, mix, cfg, "uniform", actions=actions, record_messages=True, compile=compiled)
        loss = out.q_bar.square().sum()
        runs.append((out, _grads(net, loss)))
    (eager, g_eager), (comp, g_comp) = runs
    for name in ("q", "q_bar", "log_prob", "messages"):
        assert torch.allclose(getattr(eager, name), getattr(comp, name), atol=1e-6, rtol=1e-5), name
    assert torch.equal(eager.actions, comp.actions) and torch.equal(eager.poses, comp.poses)
    assert g_eager.keys() == g_comp.keys() and len(g_eager) > 0
    for name in g_eager:
        assert torch.allclose(g_eager[name], g_comp[name], atol=1e-6, rtol=1e-4), name
