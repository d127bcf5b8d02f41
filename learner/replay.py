"""Trajectories from the swarm -> the batched rollout with the recorded actions -> the gradient.

Observations depend only on (image, pose) and poses only on the initial poses and the actions, so
re-running learner/rollout.py with policy="replay" and autograd reproduces what the agents
computed: log p of the actions they took and the q_i they ended with, for the same weights
version. The loss is then exactly the vectorized trainer's generalized policy gradient of those
episodes. With stale weights the recorded and replayed log-probs differ: `gaps` reports it.
"""
from __future__ import annotations

from dataclasses import dataclass
from typing import Mapping, Sequence

import torch

from agents.config import WorldConfig
from agents.net import AgentNet
from agents.payloads import trajectory_shape_error
from learner.loss import generalized_pg_loss, reward
from learner.rollout import Rollout, rollout


@dataclass
class Trajectories:
    """One episode batch of N agents, joined: rows (image, rollout, agent) as everywhere."""

    batch: int
    version: int  # the oldest weights version among the agents' parts
    policy: str  # the behaviour policy: uniform, sample or greedy
    image_ids: torch.Tensor  # (B,) the images' indices in the world's dataset; episode (b, r) is row b·R + r
    images: torch.Tensor  # (B, C, H, W)
    labels: torch.Tensor  # (B,)
    poses0: torch.Tensor  # (B, R, N, 2)
    actions: torch.Tensor  # (T−1, B, R, N)
    poses: torch.Tensor  # (T, B, R, N, 2) as the agents recorded them
    log_prob: torch.Tensor  # (B, R) Σ over agents and moves, as recorded
    q: torch.Tensor  # (B, R, N, M) as recorded


@dataclass
class Replayed:
    loss: torch.Tensor
    reward: torch.Tensor  # (B, R)
    out: Rollout


def join(batch: int, image_ids: torch.Tensor, images: torch.Tensor, labels: torch.Tensor, poses0: torch.Tensor,
         parts: Sequence[Mapping[str, torch.Tensor]], versions: Sequence[int], policy: str) -> Trajectories:
    """Stack the N agents' parts (part i from agent i: poses (T, G, 2), actions (T−1, G), log_prob (G,), q (G, M))."""
    B, R, N, _ = poses0.shape
    G = B * R
    if len(parts) != N:
        raise ValueError(f"batch {batch}: {len(parts)} trajectory parts for {N} agents")
    T = parts[0]["poses"].shape[0]
    M = parts[0]["q"].shape[-1]
    for i, p in enumerate(parts):
        wrong = trajectory_shape_error(p, T, G, M)
        if wrong:
            raise ValueError(f"batch {batch}: agent {i}'s {wrong}")
    actions = torch.stack([p["actions"] for p in parts], dim=-1).view(T - 1, B, R, N)
    poses = torch.stack([p["poses"] for p in parts], dim=2).view(T, B, R, N, 2)
    log_prob = torch.stack([p["log_prob"] for p in parts], dim=-1).sum(-1).view(B, R)
    q = torch.stack([p["q"] for p in parts], dim=1).view(B, R, N, M)
    if tuple(image_ids.shape) != (B,) or tuple(labels.shape) != (B,):
        raise ValueError(f"batch {batch}: {tuple(image_ids.shape)} image ids, {tuple(labels.shape)} labels for {B} images")
    return Trajectories(batch, min(versions), policy, image_ids, images, labels, poses0, actions, poses, log_prob, q)


def replay(net: AgentNet, traj: Trajectories, mix: torch.Tensor, cfg: WorldConfig, reward_kind: str = "l2",
           baseline: bool = False, communicate: bool = True, early: Rollout | None = None) -> Replayed:
    """The loss of the recorded episodes under `net`, with autograd.

    A random walk's moves do not depend on the weights (the trainer's stage 1 has log p = 0), so for
    policy "uniform" the log p term is left out, exactly as in the vectorized trainer. The rollout runs
    under the behaviour policy itself with the recorded moves in place of its draws (learner/rollout.py),
    so that it takes the trainer's very path and a swarm trains to the trainer's bits. `early` is the
    batch's rollout run before its trajectories came (learner/ahead.py), under the same weights: taken
    where its moves are the recorded ones.
    """
    policy = traj.policy if traj.policy in ("uniform", "sample") else "replay"
    if early is not None and policy == "sample" and torch.equal(early.actions, traj.actions):
        out = early
    else:
        out = rollout(net, traj.images, traj.poses0, mix, cfg, policy, actions=traj.actions, communicate=communicate)
    r = reward(out.q_bar, traj.labels, reward_kind)
    log_prob = torch.zeros_like(out.log_prob) if traj.policy == "uniform" else out.log_prob
    return Replayed(generalized_pg_loss(log_prob, r, baseline), r, out)


def gaps(traj: Trajectories, replayed: Replayed) -> dict[str, float]:
    """How far the replay is from what the agents recorded (0 up to float noise for the same version)."""
    out = replayed.out
    recorded_lp = torch.zeros_like(traj.log_prob) if traj.policy == "uniform" else traj.log_prob
    replayed_lp = torch.zeros_like(out.log_prob) if traj.policy == "uniform" else out.log_prob.detach()
    diff = replayed_lp - recorded_lp
    return {
        "logprob_gap": float(diff.abs().max()) if diff.numel() else 0.0,
        "importance_ratio": float(diff.exp().mean()) if diff.numel() else 1.0,
        "q_gap": float((out.q.detach() - traj.q).abs().max()) if traj.q.numel() else 0.0,
        "pose_mismatches": int((out.poses != traj.poses).any(-1).sum()),
    }


class ReplayCheck:
    """The replay check over a run: how far the replays of on-policy batches (staleness 0) came from what their
    agents recorded (float noise: the agents' forward passes group their rows otherwise than the batched one)."""

    def __init__(self) -> None:
        self.checked = 0  # updates whose trajectories ran on the version being trained
        self.worst_logprob = self.worst_q = 0.0  # the largest |recorded − replayed| log p and q_i among them

    def add(self, staleness: int, gap: dict[str, float]) -> None:
        if staleness == 0:
            self.checked += 1
            self.worst_logprob = max(self.worst_logprob, gap["logprob_gap"])
            self.worst_q = max(self.worst_q, gap["q_gap"])

    def summary(self, updates: int) -> str:
        return (f"replay check: max |recorded - replayed log p| = {self.worst_logprob:.3g}, max |recorded - replayed q| = "
                f"{self.worst_q:.3g} over {self.checked} on-policy updates (of {updates}; the others' batches ran on an "
                "older version)")
