"""The per-step trace (agents/trace.py, `trace` v1 on agent/<i>/trace): it does not change what the
episode loop computes, and what it publishes is the loop's own poses, actions and class scores."""
from __future__ import annotations

import pytest
import torch

from agents.config import ModelConfig
from agents.episode import run_episodes
from agents.net import AgentNet
from agents.trace import tracer
from bus import keys, wire

MODEL = ModelConfig(window=4, channels=1, image_height=12, image_width=12, hidden=12, message=5, classes=6, conv1=4, conv2=4)


def batch(policy: str, B: int = 3, R: int = 2, N: int = 2, T: int = 5) -> dict:
    g = torch.Generator().manual_seed(1)
    return {"batch": 7, "slot": 5, "epoch_end": False, "epoch": 0, "stage": 2, "mode": "train", "policy": policy, "version": 0, "seed": 3,
            "communicate": True, "window": 4, "stride": 0, "horizon": T, "tol": 1e-6, "max_rounds": 100,
            "image_ids": torch.arange(10, 10 + B), "images": torch.rand(B, 1, 12, 12, generator=g),
            "poses0": torch.randint(0, 9, (B, R, N, 2), generator=g)}


def run(net, ep, trace=None):
    G = ep["poses0"].shape[0] * ep["poses0"].shape[1]
    sent = []
    inbox = lambda t: torch.full((G, 1, MODEL.message), 0.1 * (t + 1))  # noqa: E731 - a fixed in-neighbour
    out = run_episodes(net, ep, 1, torch.ones(1, 1), 1, lambda t, m: sent.append(m.clone()), inbox, True, trace)
    return out, sent


@pytest.mark.parametrize("policy", ["sample", "greedy", "uniform"])
def test_tracing_changes_nothing_and_publishes_the_loops_values(policy):
    torch.manual_seed(0)
    net = AgentNet(MODEL).eval()
    ep = batch(policy)
    plain, sent_plain = run(net, ep)
    published = []

    def publish(kind, **fields):  # through the codec, as a watcher receives it
        published.append(wire.decode(kind, wire.encode(kind, "r", 1, **fields), run="r", sender=1))

    traced, sent_traced = run(net, ep, tracer(net, ep, [0], 3, publish))
    for a, b in zip(plain[:4], traced[:4]):  # q, poses, actions, log_prob: bit for bit
        assert torch.equal(a, b)
    assert all(torch.equal(a, b) for a, b in zip(sent_plain, sent_traced))

    T = ep["horizon"]
    assert [p["step"] for p in published] == list(range(T))
    rows = torch.arange(3)
    for t, p in enumerate(published):
        assert torch.equal(p["rows"], rows) and torch.equal(p["image"], rows // 2)
        assert torch.equal(p["image_ids"], ep["image_ids"][rows // 2]) and p["ins"].tolist() == [0]
        assert torch.equal(p["pose"], traced.poses[t, rows])
        assert torch.equal(p["action"], traced.actions[t, rows] if t < T - 1 else torch.full((3,), -1))
        assert tuple(p["pixels"].shape) == ((3 if t == 0 else 0), 1, 12, 12)
    # the last step's scores are the agent's prediction q_i of those rows
    assert torch.allclose(published[-1]["scores"], traced.q[rows], atol=1e-6)
    expect = (ep["images"][rows // 2].clamp(0, 1) * 255).round().to(torch.uint8)
    assert torch.equal(published[0]["pixels"], expect)


def test_no_tracer_when_off_and_the_key_is_under_the_agents_own():
    net = AgentNet(MODEL).eval()
    assert tracer(net, batch("greedy"), [0], 0, lambda *a, **k: None) is None
    assert keys.agent_trace("r", 3) == "maic/r/agent/3/trace" and keys.sender_of(keys.agent_trace("r", 3)) == 3
