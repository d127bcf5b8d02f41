"""agents/alike.py: an agent process steps its alike episodes once (same image, same pose, the same
inbox bit for bit, alike before), and its episode loop computes what it computes row by row."""
from __future__ import annotations

import pytest
import torch

from agents import alike as alike_module
from agents import episode as episode_module
from agents.config import ModelConfig
from agents.episode import run_episodes
from agents.net import AgentNet

MODEL = ModelConfig(window=4, channels=1, image_height=12, image_width=12, hidden=12, message=5, classes=6, conv1=4, conv2=4)


class _Apart(alike_module.Alike):
    """Every episode its own group: the loop row by row, the reference."""

    def __init__(self, key: torch.Tensor):
        self.episodes, self.device = len(key), key.device
        self._part(None)


def _batch(policy: str, B: int = 3, R: int = 6, T: int = 6) -> dict:
    g = torch.Generator().manual_seed(4)
    return {"batch": 7, "slot": 5, "epoch_end": False, "epoch": 0, "stage": 2, "mode": "train", "policy": policy,
            "version": 0, "seed": 3, "communicate": True, "window": 4, "stride": 2, "horizon": T, "tol": 1e-6,
            "max_rounds": 100, "image_ids": torch.arange(B), "images": torch.rand(B, 1, 12, 12, generator=g),
            "poses0": torch.tensor([4, 4]).expand(B, R, 2, 2).clone()}


def _run(net, ep, monkeypatch, grouped: bool):
    monkeypatch.setattr(episode_module, "Alike", alike_module.Alike if grouped else _Apart)
    made = []
    if grouped:
        monkeypatch.setattr(episode_module, "Alike", lambda key: made.append(alike_module.Alike(key)) or made[-1])
    G = ep["poses0"].shape[0] * ep["poses0"].shape[1]
    sent = []

    def inbox(t: int) -> torch.Tensor:  # a fixed in-neighbour whose messages differ for episodes 1 and 4 of each image
        x = torch.full((G, 1, MODEL.message), 0.1 * (t + 1))
        x.view(-1, 6, 1, MODEL.message)[:, 1] += 0.5 * (t == 2)
        x.view(-1, 6, 1, MODEL.message)[:, 4] += 1.0
        return x

    out = run_episodes(net, ep, 1, torch.ones(1, 1), 1, lambda t, m: sent.append(m.clone()), inbox, True)
    return out, sent, made


@pytest.mark.parametrize("policy", ["sample", "greedy"])
def test_an_agents_alike_episodes_stepped_once_give_its_row_by_row_values(policy, monkeypatch):
    torch.manual_seed(0)
    net = AgentNet(MODEL).eval()
    with torch.no_grad():  # π ≈ (0.9, 0.05, 0.03, 0.03): an image's rollouts stay together for a while
        net.policy[-1].weight.mul_(0.01)
        net.policy[-1].bias.copy_(torch.tensor([3.5, 0.5, 0.0, 0.0]))
    ep = _batch(policy)
    want, sent_want, _ = _run(net, ep, monkeypatch, grouped=False)
    got, sent_got, made = _run(net, ep, monkeypatch, grouped=True)
    assert torch.equal(got.actions, want.actions) and torch.equal(got.poses, want.poses)
    assert torch.allclose(got.q, want.q, atol=1e-6) and torch.allclose(got.log_prob, want.log_prob, atol=1e-6)
    assert len(sent_got) == len(sent_want) and all(torch.allclose(a, b, atol=1e-6) for a, b in zip(sent_got, sent_want))
    groups = made[0]
    assert not groups.parted and groups.count < 18  # the batch was stepped in groups to the end: not vacuous
    assert groups.member.view(3, 6)[:, 4].unique().numel() == 3  # episode 4 heard other messages: its own group


def test_a_hash_collision_parts_the_episodes_instead_of_merging_them(monkeypatch):
    monkeypatch.setattr(alike_module, "_hash_rows", lambda x: torch.zeros(len(x), dtype=torch.long))  # every row collides
    groups = alike_module.Alike(torch.zeros(8, dtype=torch.long))
    assert groups.count == 1 and not groups.parted
    inbox = torch.zeros(8, 1, 3)
    groups.advance(torch.zeros(8, dtype=torch.long), inbox)  # alike inboxes: still one group
    assert groups.count == 1 and groups.parent is None
    inbox[5] += 1.0
    groups.advance(torch.zeros(8, dtype=torch.long), inbox)  # episode 5's inbox differs, its hash does not
    assert groups.parted and groups.count == 8 and torch.equal(groups.parent, torch.zeros(8, dtype=torch.long))
