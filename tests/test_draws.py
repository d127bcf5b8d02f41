"""The agents draw the trainer's moves (agents/draws.py): an agent process's episode loop
(agents/episode.py) and the vectorized rollout fed learner/train.py's batch draws take the same
moves, row for row, for the random walk and for sampled policies; the draws follow the slot."""
from __future__ import annotations

import pytest
import torch

from agents import world
from agents.config import ModelConfig, WorldConfig
from agents.draws import agent_draws, batch_draws
from agents.episode import run_episodes
from agents.net import AgentNet
from learner.rollout import rollout

MODEL = ModelConfig(window=4, channels=1, image_height=12, image_width=12, hidden=12, message=5, classes=6, conv1=4, conv2=4)


def episodes(policy: str, slot: int, B: int = 4, R: int = 3, N: int = 3, T: int = 6) -> dict:
    g = torch.Generator().manual_seed(2)
    return {"batch": 11, "slot": slot, "epoch_end": False, "epoch": 0, "stage": 2, "mode": "train", "policy": policy,
            "version": 0, "seed": 5, "communicate": False, "window": 4, "stride": 0, "horizon": T, "tol": 1e-6,
            "max_rounds": 100, "image_ids": torch.arange(B), "images": torch.rand(B, 1, 12, 12, generator=g),
            "poses0": world.initial_poses("random", B * R, N, 12, 12, 4, g).view(B, R, N, 2)}


@pytest.mark.parametrize("policy", ["uniform", "sample"])
def test_each_agent_takes_the_moves_the_trainer_draws_for_it(policy):
    torch.manual_seed(0)
    net = AgentNet(MODEL).eval()
    ep = episodes(policy, slot=9)
    B, R, N, _ = ep["poses0"].shape
    T = ep["horizon"]
    draws = batch_draws(policy, ep["seed"], ep["slot"], N, T - 1, B, R, MODEL.actions)
    with torch.no_grad():
        # mix 0: no in-neighbours, d̄ = 0, as for an agent alone
        want = rollout(net, ep["images"], ep["poses0"], torch.zeros(N, N), WorldConfig(window=4, horizon=T), policy,
                       actions=draws if policy == "uniform" else None, noise=draws if policy == "sample" else None,
                       communicate=False)
    for i in range(N):  # each agent alone (no messages), as its own process runs it
        got = run_episodes(net, ep, i, torch.ones(1, 0), 0, lambda t, m: None, lambda t: None, True)
        assert torch.equal(got.actions, want.actions[:, :, :, i].reshape(T - 1, B * R)), i
        assert torch.equal(got.poses, want.poses[:, :, :, i].reshape(T, B * R, 2)), i
    assert len(set(want.actions.flatten().tolist())) == MODEL.actions  # every move occurs: the draws are not degenerate


def test_the_draws_follow_seed_slot_and_agent_and_nothing_else():
    a = agent_draws("uniform", 5, 9, 1, 6, 12, 4)
    assert torch.equal(a, agent_draws("uniform", 5, 9, 1, 6, 12, 4))  # a batch run again: the same moves
    for other in (agent_draws("uniform", 6, 9, 1, 6, 12, 4), agent_draws("uniform", 5, 10, 1, 6, 12, 4),
                  agent_draws("uniform", 5, 9, 2, 6, 12, 4)):
        assert not torch.equal(a, other)
    u = agent_draws("sample", 5, 9, 1, 6, 12, 4)
    assert u.dtype == torch.float32 and 0 <= float(u.min()) and float(u.max()) < 1
    assert agent_draws("greedy", 5, 9, 1, 6, 12, 4) is None and batch_draws("greedy", 5, 9, 3, 6, 4, 3, 4) is None
    whole = batch_draws("uniform", 5, 9, 3, 6, 4, 3, 4)
    assert whole.shape == (6, 4, 3, 3) and torch.equal(whole[..., 1].reshape(6, 12), a)


def test_an_agent_perceives_each_distinct_window_of_a_batch_once():
    """agents/episode.py perceives through agents/perception.SeenPercepts: rollouts of one image at the same
    pose (all of them at step 0) share one percept, a window seen at an earlier step is not perceived again,
    and q is the rollout's."""
    torch.manual_seed(0)
    net = AgentNet(MODEL).eval()
    ep = episodes("sample", slot=3)
    B, R, N, _ = ep["poses0"].shape
    ep["poses0"] = ep["poses0"][:, :1].expand(B, R, N, 2).contiguous()  # the rollouts of an image start alike
    T = ep["horizon"]
    perceived = []
    hook = net.features.register_forward_hook(lambda m, args, out: perceived.append(out.shape[0]))
    try:
        got = run_episodes(net, ep, 1, torch.ones(1, 0), 0, lambda t, m: None, lambda t: None, True)
    finally:
        hook.remove()
    image = torch.arange(B).repeat_interleave(R)
    keys = [set(map(tuple, torch.stack([image, got.poses[t, :, 0], got.poses[t, :, 1]], dim=1).tolist())) for t in range(T)]
    new = [len(k - set().union(*keys[:t])) for t, k in enumerate(keys)]  # windows no earlier step saw
    assert perceived == [n for n in new if n] and new[0] == B  # random images: no blank windows
    assert sum(new) < sum(len(k) for k in keys) < T * B * R  # fewer than once per step, which is fewer than every row
    with torch.no_grad():
        draws = batch_draws("sample", ep["seed"], ep["slot"], N, T - 1, B, R, MODEL.actions)
        want = rollout(net, ep["images"], ep["poses0"], torch.zeros(N, N), WorldConfig(window=4, horizon=T), "sample",
                       noise=draws, communicate=False)
    assert torch.equal(got.actions, want.actions[:, :, :, 1].reshape(T - 1, B * R))
    torch.testing.assert_close(got.q, want.q[:, :, 1].reshape(B * R, -1), rtol=0, atol=1e-6)
