"""The generalized policy gradient of the paper and its reward variants.

    Ĵ = 1/N_r Σ_k ( log p_k · r_k.detach() + r_k ),   r = −loss(q̄ − e_label)

log p_k is the sum of every agent's action log-probabilities over the horizon in rollout k;
the first term is REINFORCE for the moves, the second the reward's own (supervised) gradient.
We minimise −Ĵ averaged over the images of a batch.
"""
from __future__ import annotations

import torch
import torch.nn.functional as F

from learner.config import REWARDS


def reward(q_bar: torch.Tensor, labels: torch.Tensor, kind: str = "l2") -> torch.Tensor:
    """r for q̄ (B, R, M) and labels (B,): (B, R). Differentiable in q̄."""
    target = F.one_hot(labels, q_bar.shape[-1]).to(q_bar.dtype)[:, None, :]
    if kind == "l2":
        return -((q_bar - target) ** 2).sum(-1)
    if kind == "l2-softmax":
        return -((torch.softmax(q_bar, -1) - target) ** 2).sum(-1)
    if kind == "ce":
        return torch.log_softmax(q_bar, -1).mul(target).sum(-1)
    raise ValueError(f"unknown reward {kind!r}; choose one of {REWARDS}")


def generalized_pg_loss(log_prob: torch.Tensor, r: torch.Tensor, baseline: bool = False) -> torch.Tensor:
    """−Ĵ for log p (B, R) and r (B, R); `baseline` subtracts the per-image mean reward over rollouts."""
    advantage = r.detach()
    if baseline:
        advantage = advantage - advantage.mean(dim=1, keepdim=True)
    return -(log_prob * advantage + r).mean()


def accuracy(q_bar: torch.Tensor, labels: torch.Tensor) -> float:
    """A batch's train accuracy: q̄'s class (B, R) against the label, averaged over its B·R episodes (the
    trainer's figure, and the swarm learner's from its replay: learner/server.py sums it as the trainer does)."""
    return (q_bar.detach().argmax(-1) == labels[:, None]).float().mean().item()
