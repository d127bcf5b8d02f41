"""agents/net.py and agents/step.py shapes, GatedCell == nn.LSTMCell, and gradient flow into every module."""
from __future__ import annotations

import pytest
import torch
import torch.nn.functional as F
from torch import nn

from agents import step as agent_step
from agents import world
from agents.config import ModelConfig, WorldConfig
from agents.graph import load_graph
from agents.net import DECISION_MODULES, PERCEPTION_MODULES, AgentNet, GatedCell
from learner.loss import generalized_pg_loss, reward
from learner.rollout import rollout

CFG = ModelConfig(window=3, channels=2, image_height=11, image_width=9, hidden=8, message=5, classes=7, conv1=4, conv2=6)


def _net(cfg=CFG, seed=0):
    torch.manual_seed(seed)
    return AgentNet(cfg)


def test_modules_cover_every_parameter():
    net = _net()
    grouped = {id(p) for p in net.parameters_of(PERCEPTION_MODULES + DECISION_MODULES)}
    assert grouped == {id(p) for p in net.parameters()}
    assert set(PERCEPTION_MODULES).isdisjoint(DECISION_MODULES)


def test_perceive_step_predict_shapes():
    net = _net()
    n, n_m = CFG.hidden, CFG.message
    G, L, K = 5, 3, 4  # groups, local agents per group, senders in the inbox
    rows = G * L
    obs = torch.rand(rows, CFG.channels, CFG.window, CFG.window)
    pose = torch.rand(rows, 2) * 2 - 1
    both = agent_step.perceive(net, obs, pose, decide=True)
    belief_only = agent_step.perceive(net, obs, pose, decide=False)
    assert both.shape == (rows, 8 * n) and belief_only.shape == (rows, 4 * n)
    assert torch.allclose(both[:, : 4 * n], belief_only, atol=1e-6)

    state = agent_step.initial_state(rows, n)
    assert all(s.shape == (rows, n) and not s.any() for s in state)
    inbox = torch.rand(G, K, n_m)
    mix = torch.rand(L, K)
    out = agent_step.step(net, state, both, inbox, mix, decide=True)
    assert all(s.shape == (rows, n) for s in out.state)
    assert out.message.shape == (rows, n_m)
    assert out.logits.shape == (rows, CFG.actions)
    assert agent_step.predict(net, out.state).shape == (rows, CFG.classes)

    walk = agent_step.step(net, out.state, belief_only, inbox, mix, decide=False)
    assert walk.logits is None
    assert torch.equal(walk.state.hd, out.state.hd) and torch.equal(walk.state.cd, out.state.cd)
    assert not torch.equal(walk.state.c, out.state.c)
    assert agent_step.zero_inbox(G, K, n_m).shape == (G, K, n_m)


def test_mix_messages_averages_decoded_inbox_per_local_agent():
    net = _net()
    G, L, K = 2, 3, 4
    inbox = torch.rand(G, K, CFG.message)
    mix = torch.rand(L, K)
    got = agent_step.mix_messages(net, inbox, mix).view(G, L, -1)
    for g in range(G):
        for l in range(L):
            want = sum(mix[l, k] * net.decoder(inbox[g, k]) for k in range(K))
            assert torch.allclose(got[g, l], want, atol=1e-6)


@pytest.mark.parametrize("n", [1, 5, 16])
def test_gated_cell_equals_lstm_cell(n):
    torch.manual_seed(n)
    ref = torch.nn.LSTMCell(3 * n, n)
    cell = GatedCell(n)
    cell.load_lstm_cell(ref)  # [b | λ] and [d̄ | h] columns, gates reordered (i, f, o, g)
    rows = 6
    b, dbar, lam = torch.randn(rows, n), torch.randn(rows, n), torch.randn(rows, n)
    h, c = torch.randn(rows, n), torch.randn(rows, n)
    pre = F.linear(torch.cat([b, lam], dim=1), cell.percept_weight, cell.bias)
    got_h, got_c = cell(pre, dbar, h, c)
    want_h, want_c = ref(torch.cat([b, dbar, lam], dim=1), (h, c))
    assert torch.allclose(got_h, want_h, atol=1e-6, rtol=0)
    assert torch.allclose(got_c, want_c, atol=1e-6, rtol=0)


def test_lstm_cell_state_is_load_lstm_cells_inverse():
    """GatedCell -> nn.LSTMCell (the plain yardstick's cell, benchmarks --init) computes the same update."""
    torch.manual_seed(2)
    n, rows = 6, 4
    cell = GatedCell(n)
    with torch.no_grad():
        cell.bias.normal_()  # PyTorch's initialisation leaves no sign of a gate order mixed up in the bias
    ref = torch.nn.LSTMCell(3 * n, n)
    ref.load_state_dict(cell.lstm_cell_state())
    b, dbar, lam, h, c = (torch.randn(rows, n) for _ in range(5))
    got_h, got_c = cell(F.linear(torch.cat([b, lam], dim=1), cell.percept_weight, cell.bias), dbar, h, c)
    want_h, want_c = ref(torch.cat([b, dbar, lam], dim=1), (h, c))
    assert torch.allclose(got_h, want_h, atol=1e-6, rtol=0) and torch.allclose(got_c, want_c, atol=1e-6, rtol=0)
    back = GatedCell(n)
    back.load_lstm_cell(ref)
    assert all(torch.allclose(a, b, atol=1e-7) for a, b in zip(back.state_dict().values(), cell.state_dict().values()))


@pytest.mark.parametrize("uses", ["h", "c", "both"])
def test_gated_cell_gradients_equal_lstm_cells(uses):
    """GatedCell's split weights and gate order give nn.LSTMCell's gradients, for every input and weight,
    with the gradient reaching h' only, c' only or both."""
    torch.manual_seed(3)
    n, rows = 8, 5
    ref = torch.nn.LSTMCell(3 * n, n).double()
    cell = GatedCell(n).double()
    cell.load_lstm_cell(ref)
    b, dbar, lam, h, c = (torch.randn(rows, n, dtype=torch.float64, requires_grad=True) for _ in range(5))
    w_h, w_c = torch.randn(rows, n, dtype=torch.float64), torch.randn(rows, n, dtype=torch.float64)

    def loss(hh, cc):
        return {"h": (hh * w_h).sum(), "c": (cc * w_c).sum(), "both": (hh * w_h).sum() + (cc * w_c).sum()}[uses]

    got = loss(*cell(F.linear(torch.cat([b, lam], 1), cell.percept_weight, cell.bias), dbar, h, c))
    want = loss(*ref(torch.cat([b, dbar, lam], 1), (h, c)))
    inputs = [b, dbar, lam, h, c]
    g_got = torch.autograd.grad(got, inputs + [cell.percept_weight, cell.recurrent_weight, cell.bias])
    g_want = torch.autograd.grad(want, inputs + [ref.weight_ih, ref.weight_hh, ref.bias_ih])
    for a, e in zip(g_got[:5], g_want[:5]):
        assert torch.allclose(a, e, atol=1e-12, rtol=0)
    order = torch.cat([torch.arange(0, 2 * n), torch.arange(3 * n, 4 * n), torch.arange(2 * n, 3 * n)])  # (i, f, o, g)
    w_ih, w_hh = g_want[5][order], g_want[6][order]
    assert torch.allclose(g_got[5], torch.cat([w_ih[:, :n], w_ih[:, 2 * n:]], 1), atol=1e-12, rtol=0)
    assert torch.allclose(g_got[6], torch.cat([w_ih[:, n:2 * n], w_hh], 1), atol=1e-12, rtol=0)
    assert torch.allclose(g_got[7], g_want[7][order], atol=1e-12, rtol=0)


def test_gated_cell_shapes_and_init_scale():
    n = 10
    cell = GatedCell(n)
    assert cell.percept_weight.shape == (4 * n, 2 * n)
    assert cell.recurrent_weight.shape == (4 * n, 2 * n)
    assert cell.bias.shape == (4 * n,)
    bound = 1 / n**0.5  # nn.LSTMCell's uniform(-1/sqrt(n), 1/sqrt(n)); bias is a sum of two
    assert cell.percept_weight.abs().max() <= bound and cell.recurrent_weight.abs().max() <= bound
    assert cell.bias.abs().max() <= 2 * bound


def _rollout_and_reward(net, seed=0, policy="sample", graph="complete"):
    """A rollout (N=3, T=4, R=2) on random images, sampled or replaying random actions: (out, r)."""
    cfg = net.cfg
    g = torch.Generator().manual_seed(seed)
    B, R, N = 3, 2, 3
    images = torch.rand(B, cfg.channels, cfg.image_height, cfg.image_width, generator=g)
    labels = torch.randint(0, cfg.classes, (B,), generator=g)
    wcfg = WorldConfig(window=cfg.window, stride=2, horizon=4, layout="random")
    poses0 = world.initial_poses("random", B * R, N, cfg.image_height, cfg.image_width, cfg.window, g).view(B, R, N, 2)
    mix = load_graph(graph, N).mix_matrix()
    actions = torch.randint(0, cfg.actions, (wcfg.horizon - 1, B, R, N), generator=g) if policy == "replay" else None
    out = rollout(net, images, poses0, mix, wcfg, policy, actions=actions, generator=g)
    return out, reward(out.q_bar, labels, "l2")


def _sampled_loss_parts(net, seed=0):
    """A sampled rollout on the complete graph: (log p, r)."""
    out, r = _rollout_and_reward(net, seed)
    return out.log_prob, r


def _grads(net):
    return {name: p.grad for name, p in net.named_parameters()}


def _nonzero(grad):
    return grad is not None and bool(grad.abs().sum() > 0)


def test_generalized_pg_loss_reaches_every_parameter():
    net = _net()
    log_prob, r = _sampled_loss_parts(net)
    generalized_pg_loss(log_prob, r).backward()
    dead = [name for name, grad in _grads(net).items() if not _nonzero(grad)]
    assert not dead, f"no gradient reaches {dead}"


def test_decision_learns_only_through_log_prob_and_predict_only_through_reward():
    net = _net()
    log_prob, r = _sampled_loss_parts(net)
    # the reward's own term: perception, communication and prediction, never the decision modules
    (-r.mean()).backward(retain_graph=True)
    for name, grad in _grads(net).items():
        module = name.split(".")[0]
        if module in DECISION_MODULES:
            assert not _nonzero(grad), name
        else:
            assert _nonzero(grad), name
    net.zero_grad(set_to_none=True)
    # the REINFORCE term: every module that shapes π (so not the predictor)
    (-(log_prob * r.detach()).mean()).backward()
    for name, grad in _grads(net).items():
        if name.startswith("predict."):
            assert not _nonzero(grad), name
        else:
            assert _nonzero(grad), name


@pytest.mark.parametrize("policy", ["sample", "replay"])
def test_frozen_perception_stays_off_the_graph_with_the_same_decision_gradients(policy):
    """The paper's stage 2 (only decision and policy train): agents/step keeps the belief chain off
    the autograd graph, and the decision modules get exactly the gradients of the full graph."""
    from agents.step import perception_trains

    def grads(frozen: bool):
        net = _net()
        for p in net.parameters_of(PERCEPTION_MODULES):
            p.requires_grad_(not frozen)
        assert perception_trains(net) == (not frozen)
        out, r = _rollout_and_reward(net, seed=3, policy=policy, graph="ring")
        generalized_pg_loss(out.log_prob, r).backward()
        return out, r, {name: p.grad for name, p in net.named_parameters() if name.split(".")[0] in DECISION_MODULES}

    full_out, _, full = grads(frozen=False)
    out, r, fast = grads(frozen=True)
    assert torch.equal(out.actions, full_out.actions)
    assert torch.allclose(out.log_prob, full_out.log_prob, atol=1e-6)
    assert not out.q.requires_grad and not r.requires_grad  # nothing that trains depends on the belief chain
    assert full_out.q.requires_grad
    for name, grad in full.items():
        assert _nonzero(grad), name
        torch.testing.assert_close(fast[name], grad, atol=1e-6, rtol=1e-5, msg=name)


def test_random_walk_gives_the_decision_modules_no_gradient():
    net = _net()
    cfg = net.cfg
    B, R, N = 2, 2, 2
    g = torch.Generator().manual_seed(0)
    images = torch.rand(B, cfg.channels, cfg.image_height, cfg.image_width, generator=g)
    poses0 = torch.zeros(B, R, N, 2, dtype=torch.long)
    out = rollout(net, images, poses0, load_graph("complete", N).mix_matrix(), WorldConfig(window=3, horizon=3), "uniform", generator=g)
    assert not out.log_prob.any()
    generalized_pg_loss(out.log_prob, reward(out.q_bar, torch.tensor([1, 2]))).backward()
    for name, grad in _grads(net).items():
        assert _nonzero(grad) == (name.split(".")[0] in PERCEPTION_MODULES), name


@pytest.mark.parametrize("channels,out,f", [(1, 16, 4), (16, 16, 4), (3, 8, 2), (1, 8, 8), (16, 16, 8)])
def test_window_conv_equals_conv2d_in_value_and_gradient(channels, out, f):
    # (16, 16, 8) has 1024 inputs: past dense_limit, so the ordinary convolution path is checked too
    from agents.net import WindowConv2d

    torch.manual_seed(f + channels)
    conv = WindowConv2d(channels, out, 3, padding=1)
    x = torch.randn(7, channels, f, f)
    got = conv(x)
    want = F.conv2d(x, conv.weight, conv.bias, padding=1)
    _same_in_value_and_gradient(got, want, conv)


@pytest.mark.parametrize("kwargs", [dict(stride=2, padding=1), dict(padding=2, dilation=2), dict(padding=1, groups=2),
                                    dict(padding=0, kernel_size=2), dict(padding=1, padding_mode="circular")])
def test_window_conv_equals_conv2d_for_other_strides_dilations_groups_and_paddings(kwargs):
    from agents.net import WindowConv2d

    torch.manual_seed(3)
    conv = WindowConv2d(4, 6, kwargs.pop("kernel_size", 3), **kwargs)
    ref = nn.Conv2d(4, 6, conv.kernel_size, **kwargs)
    ref.load_state_dict(conv.state_dict())
    x = torch.randn(5, 4, 4, 4)
    _same_in_value_and_gradient(conv(x), ref(x), conv, ref)


def _same_in_value_and_gradient(got, want, conv, ref=None):
    ref = ref or conv
    assert got.shape == want.shape
    assert torch.allclose(got, want, atol=1e-5)
    probe = torch.randn_like(want)
    g_got = torch.autograd.grad((got * probe).sum(), (conv.weight, conv.bias))
    g_want = torch.autograd.grad((want * probe).sum(), (ref.weight, ref.bias))
    for a, b in zip(g_got, g_want):
        assert torch.allclose(a, b, atol=1e-4)


def test_window_conv_reuses_its_matrix_only_while_the_weights_stay_the_same():
    """Frozen or without autograd the dense matrix is built once per weights version; a weights
    update (in place, as Adam's) or a load builds it again, and the result is nn.Conv2d's throughout."""
    from agents.net import WindowConv2d

    torch.manual_seed(0)
    conv = WindowConv2d(16, 16, 3, padding=1)
    x = torch.randn(5, 16, 4, 4)
    with torch.inference_mode():
        first = conv(x)
        assert conv._dense is not None and torch.equal(conv(x), first)
    opt = torch.optim.Adam(conv.parameters(), lr=0.1, fused=True)  # fused Adam bumps no version counter
    conv(x).sum().backward()
    opt.step()
    conv.weight.requires_grad_(False)
    conv.bias.requires_grad_(False)
    got = conv(x)  # grad mode on, weights frozen (stage 2): cached, then usable outside inference mode
    assert torch.allclose(got, F.conv2d(x, conv.weight, conv.bias, padding=1), atol=1e-5)
    assert not torch.allclose(got, first)
    conv.load_state_dict({"weight": torch.zeros(16, 16, 3, 3), "bias": torch.ones(16)})
    assert torch.equal(conv(x), torch.ones(5, 16, 4, 4))
    xg = x.clone().requires_grad_(True)
    (conv(xg) * torch.randn(5, 16, 4, 4)).sum().backward()  # a gradient to the input through the cached matrix
    assert xg.grad is not None
