"""The training schedule: which images, initial poses, stage, policy and rollouts every batch gets.

One place for it, because three drivers must agree on it exactly: the vectorized trainer
(learner/train.py), the world process of a swarm (learner/world_node.py) and the CNN baseline
(deploy/experiments/cnn.py). Epoch e's randomness comes from generators seeded by (seed, e) alone,
so `--resume` continues exactly as an uninterrupted run, and a swarm trains on the very batches
`maic train` would.
"""
from __future__ import annotations

import math
from dataclasses import dataclass
from typing import Iterator

import torch

from agents import world
from agents.seeds import epoch_seed, order_seed, shift_seed
from learner.augment import draw_shifts
from learner.config import TrainConfig


def epoch_generator(cfg: TrainConfig, epoch: int, device: str = "cpu") -> torch.Generator:
    return torch.Generator(device=device).manual_seed(epoch_seed(cfg.seed, epoch))


def epoch_order(cfg: TrainConfig, epoch: int, count: int) -> torch.Tensor:
    """The order in which epoch `epoch` visits `count` training images."""
    return torch.randperm(count, generator=torch.Generator().manual_seed(order_seed(cfg.seed, epoch)))


def batches_per_epoch(cfg: TrainConfig, count: int) -> int:
    """P: slot s of a run is batch s % P of epoch s // P (the swarm's world and the trainer count alike)."""
    return math.ceil(count / cfg.batch_size)


def stage_of(cfg: TrainConfig, epoch: int) -> int:
    """Stage (1 random walks, 2 policy) of 0-based epoch `epoch`."""
    return 1 if epoch < cfg.epochs_walk else 2


def learning_rate(cfg: TrainConfig, epoch: int) -> float:
    """Adam's learning rate in 0-based epoch `epoch`: its stage's --lr / --lr-policy, decayed per
    epoch by --lr-schedule. Per epoch, not per update, so the swarm's learner (which sees epochs,
    not the epoch's length) sets the very same rates as the vectorized trainer."""
    stage = stage_of(cfg, epoch)
    base = cfg.lr if stage == 1 else cfg.lr_policy
    if cfg.lr_schedule == "constant":
        return base
    first, count = (0, cfg.epochs_walk) if stage == 1 else (cfg.epochs_walk, cfg.epochs_policy)
    return base * 0.5 * (1.0 + math.cos(math.pi * (epoch - first) / max(count, 1)))


def policy_of(stage: int) -> str:
    """Stage 1 walks at random (uniform actions); stage 2 samples the policy it trains."""
    return "uniform" if stage == 1 else "sample"


def draw(low: int, high: int, gen: torch.Generator) -> int:
    """Uniform in [low, high]; `high` itself when low is 0 (fixed), without touching `gen`."""
    if not low or low == high:
        return high
    return int(torch.randint(low, high + 1, (1,), generator=gen))


@dataclass(frozen=True)
class Batch:
    epoch: int
    stage: int
    policy: str  # "uniform" or "sample"
    image_ids: torch.Tensor  # (B,) indices into the training set
    poses0: torch.Tensor  # (B, R, N, 2) long, on the CPU
    horizon: int  # T of this batch (drawn per batch with --horizon-min)
    shifts: torch.Tensor | None = None  # (B, 2) long: each image's (dy, dx) with --augment-shift, else None

    @property
    def rollouts(self) -> int:
        return self.poses0.shape[1]

    @property
    def agents(self) -> int:
        return self.poses0.shape[2]


def epoch_batches(cfg: TrainConfig, epoch: int, count: int, height: int, width: int) -> Iterator[Batch]:
    """Epoch `epoch`'s batches over a training set of `count` images of height × width.

    Per batch the CPU generator draws, in this order, T (--horizon-min), N (--agents-min) and the
    initial poses of B·R episodes; with fixed T and N only the poses touch it. --augment-shift draws
    the images' shifts from a generator of its own, so it changes none of those draws.
    """
    stage = stage_of(cfg, epoch)
    policy = policy_of(stage)
    rollouts = cfg.rollouts_in(stage)
    gen = epoch_generator(cfg, epoch)
    order = epoch_order(cfg, epoch, count)
    shift_gen = torch.Generator().manual_seed(shift_seed(cfg.seed, epoch)) if cfg.augment_shift else None
    for first in range(0, count, cfg.batch_size):
        idx = order[first : first + cfg.batch_size]
        B = len(idx)
        T, N = draw(cfg.horizon_min, cfg.horizon, gen), draw(cfg.agents_min, cfg.agents, gen)
        p0 = world.initial_poses(cfg.layout, B * rollouts, N, height, width, cfg.window, gen)
        shifts = draw_shifts(B, cfg.augment_shift, shift_gen) if shift_gen is not None else None
        yield Batch(epoch, stage, policy, idx, p0.view(B, rollouts, N, 2), T, shifts)
