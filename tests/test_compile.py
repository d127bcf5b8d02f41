"""`--compile`: the random walk through torch.compile gives the eager path's predictions, messages
and gradients (learner/rollout.py compiled_walk).

One compilation (inductor, forward and backward: ~40 s on 2 cores) on a small model; replay runs the
same _known_walk with the decision cell on, which the eager tests of tests/test_step.py cover.
"""
from __future__ import annotations

import pytest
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


@pytest.mark.slow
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


def test_relu_under_compile_saves_no_bool_mask_and_matches_nn_relu():
    """agents/net.ReLU: the same values and gradients as nn.ReLU (zeros included), and under torch.compile
    the forward hands the backward no bool tensor (inductor's CPU store of one is the slow path)."""
    from functorch.compile import make_boxed_func, min_cut_rematerialization_partition
    from torch._decomp import core_aten_decompositions
    from torch._dynamo.backends.common import aot_autograd

    from agents.net import ReLU

    saved_dtypes = []

    def forward_compiler(graph, _inputs):
        (outputs,) = [node.args[0] for node in graph.graph.nodes if node.op == "output"]
        saved_dtypes.extend(arg.meta["val"].dtype for arg in outputs if hasattr(arg, "meta") and "val" in arg.meta)
        return make_boxed_func(graph)

    def decode_and_mix(x, weight, mix):  # the decoder's pattern: the ReLU's output feeds a constant matrix only
        return mix @ ReLU()(x @ weight)

    x = torch.tensor([[-1.0, 0.0, 2.0], [3.0, -0.5, 0.0]], requires_grad=True)
    weight = torch.randn(3, 4, requires_grad=True)
    mix = torch.tensor([[0.5, 0.5]])
    # inductor's way to the forward graph: core ATen decompositions (threshold_backward becomes where(out <= 0)),
    # then the min-cut partition that picks what the forward saves
    backend = aot_autograd(fw_compiler=forward_compiler, bw_compiler=lambda g, _: make_boxed_func(g),
                           partition_fn=min_cut_rematerialization_partition, decompositions=core_aten_decompositions())
    compiled = torch.compile(decode_and_mix, backend=backend)
    outs, grads = [], []
    for fn in (lambda x, w, m: m @ torch.relu(x @ w), compiled):
        out = fn(x, weight, mix)
        outs.append(out.detach())
        grads.append(torch.autograd.grad(out.square().sum(), (x, weight)))
    assert torch.equal(outs[0], outs[1])
    assert all(torch.equal(a, b) for a, b in zip(grads[0], grads[1]))
    assert saved_dtypes and torch.bool not in saved_dtypes, saved_dtypes
    z = torch.tensor([-2.0, 0.0, 1.5], requires_grad=True)  # eager: PyTorch's own ReLU, gradient 0 at 0
    (dz,) = torch.autograd.grad(ReLU()(z).sum(), z)
    assert torch.equal(dz, torch.tensor([0.0, 0.0, 1.0]))
