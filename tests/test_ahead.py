"""learner/ahead.py: the learner's forward pass of an on-policy batch, run before the agents report, is the
replay of what they did, bit for bit, where their moves agree; where one does not, the replay runs."""
from __future__ import annotations

import pytest
import torch

from agents import world
from agents.config import ModelConfig, WorldConfig
from agents.draws import batch_draws
from agents.graph import load_graph
from agents.net import AgentNet
from learner import replay
from learner.ahead import Ahead, early_rollout
from learner.config import TrainConfig
from learner.train import make_optimizer

B, R, N, T = 5, 3, 3, 5


def _batch(policy_trains: str):
    torch.manual_seed(0)
    net = AgentNet(ModelConfig(window=4, hidden=32, message=8))
    make_optimizer(net, 2, TrainConfig(agents=N, rollouts=R, policy_trains=policy_trains))  # stage 2's trained modules
    gen = torch.Generator().manual_seed(4)
    images, labels = torch.rand(B, 1, 28, 28, generator=gen), torch.randint(0, 10, (B,), generator=gen)
    poses0 = world.initial_poses("inner-random", B, N, 28, 28, 4, gen).view(B, 1, N, 2).expand(B, R, N, 2).contiguous()
    ep = {"batch": 7, "slot": 11, "seed": 3, "version": 11, "stage": 2, "policy": "sample", "communicate": True,
          "window": 4, "stride": 0, "horizon": T, "images": images, "poses0": poses0}
    return net, ep, labels, load_graph("directed-ring", N).mix_matrix()


def _trajectories(ep, labels, actions):
    """The batch as the learner joins it, with the agents' moves `actions` (T−1, B, R, N)."""
    out_poses = torch.zeros(T, B, R, N, 2, dtype=torch.long)
    return replay.Trajectories(ep["batch"], ep["version"], "sample", torch.arange(B), ep["images"], labels, ep["poses0"],
                               actions, out_poses, torch.zeros(B, R), torch.zeros(B, R, N, 10))


@pytest.mark.parametrize("policy_trains", ["decision", "all"])
def test_the_early_rollout_is_the_replay_bit_for_bit(policy_trains):
    net, ep, labels, mix = _batch(policy_trains)
    cfg = WorldConfig(window=4, horizon=T, layout="inner-random")
    early = early_rollout(net, ep, mix, cfg, N)
    # the trainer's moves for this batch: sampled from its draws (learner/train.py draws the same blocks)
    noise = batch_draws("sample", ep["seed"], ep["slot"], N, T - 1, B, R, net.cfg.actions)
    assert noise is not None and early.actions.shape == (T - 1, B, R, N)
    traj = _trajectories(ep, labels, early.actions.clone())
    params = [p for p in net.parameters() if p.requires_grad]
    taken = replay.replay(net, traj, mix, cfg, "ce", True, True, early)
    assert taken.out is early  # every move agreed: no second forward pass
    got = torch.autograd.grad(taken.loss, params)
    again = replay.replay(net, traj, mix, cfg, "ce", True, True)  # the replay as it runs without the early pass
    assert again.out is not early
    want = torch.autograd.grad(again.loss, params)
    assert torch.equal(taken.loss, again.loss) and torch.equal(early.q, again.out.q)
    assert torch.equal(early.log_prob, again.out.log_prob)
    assert all(torch.equal(a, b) for a, b in zip(got, want))


def test_a_move_the_agents_took_otherwise_is_replayed():
    net, ep, labels, mix = _batch("decision")
    cfg = WorldConfig(window=4, horizon=T, layout="inner-random")
    early = early_rollout(net, ep, mix, cfg, N)
    moves = early.actions.clone()
    moves[2, 1, 0, 2] = (moves[2, 1, 0, 2] + 1) % net.cfg.actions  # one agent's uniform fell the other side of π's CDF
    rep = replay.replay(net, _trajectories(ep, labels, moves), mix, cfg, "ce", True, True, early)
    assert rep.out is not early and torch.equal(rep.out.actions, moves)


def test_ahead_runs_only_an_on_policy_sampled_batch_of_its_slot_and_hands_it_to_that_batch_once():
    net, ep, labels, mix = _batch("decision")
    cfg = WorldConfig(window=ep["window"], stride=ep["stride"], horizon=T, layout="inner-random")
    ahead = Ahead()
    try:
        assert ahead.wants(7, ep, 11, 2)
        for change in ({"policy": "uniform"}, {"slot": 12}, {"version": 10}, {"stage": 1}):
            assert not ahead.wants(7, {**ep, **change}, 11, 2), change
        ahead.start(7, 11, net, ep, mix, cfg, N)
        assert not ahead.wants(7, ep, 11, 2)  # running already
        assert ahead.take(8, 11) is None and ahead.take(7, 11) is None  # another batch's take drops it
        ahead.start(7, 11, net, ep, mix, cfg, N)
        assert ahead.take(7, 12) is None  # run on another version: of no use
        ahead.start(7, 11, net, ep, mix, cfg, N)
        got = ahead.take(7, 11)
        want = early_rollout(net, ep, mix, cfg, N)
        assert got is not None and torch.equal(got.q, want.q) and torch.equal(got.actions, want.actions)
        assert ahead.take(7, 11) is None and ahead.runs == 3
        assert "3 sampled batch(es) ran here" in ahead.summary()
    finally:
        ahead.close()
