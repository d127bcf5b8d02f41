"""What a random walk lets the swarm see, as whole images: the input of the centralized CNN.

The test masks must be the very windows the distributed model saw when it was evaluated with
random walks, so test_masks takes evaluate()'s set-up (learner.evaluate: initial poses, action
generator) and walk_poses moves the agents with the rollout's own trajectory_poses, drawing the
actions as rollout(policy="uniform") does, batch by batch as evaluate() does (a test checks it).
Running rollout() itself would need a network and run its perception for nothing.
seen_masks is deploy.show.seen_mask for a whole batch at once.
"""
from __future__ import annotations

import torch

from agents import world
from agents.config import ModelConfig, WorldConfig
from agents.data import ImageSet
from learner.evaluate import action_generator, eval_poses
from learner.rollout import trajectory_poses, uniform_actions


def walk_poses(cfg: WorldConfig, poses0: torch.Tensor, height: int, width: int, generator: torch.Generator,
               batch: int | None = None) -> torch.Tensor:
    """(T, K, N, 2) poses of uniform random walks from poses0 (K, N, 2), drawn `batch` episodes
    at a time as evaluate() draws them (one rollout per episode)."""
    count, agents, _ = poses0.shape
    device = generator.device
    batch = batch or max(count, 1)
    out = []
    for start in range(0, count, batch):
        p0 = poses0[start : start + batch].to(device)
        b = len(p0)
        # rollout()'s uniform draw, (T−1, B, R, N) with R = 1, over the network's action count
        actions = uniform_actions(cfg.horizon, b, 1, agents, ModelConfig().actions, generator, device)
        poses = trajectory_poses(p0.reshape(b * agents, 2), actions.reshape(cfg.horizon - 1, b * agents), cfg, height, width)
        out.append(poses.view(cfg.horizon, b, agents, 2).cpu())
    return torch.cat(out, dim=1) if out else torch.zeros(cfg.horizon, 0, agents, 2, dtype=torch.long)


def seen_masks(poses: torch.Tensor, height: int, width: int, window: int) -> torch.Tensor:
    """(K, H, W) bool: for each episode k, the pixels inside any window at poses[:, k] (T, K, N, 2)."""
    count = poses.shape[1]
    corners = poses.transpose(0, 1).reshape(count, -1, 2)  # (K, T·N, 2)
    offsets = torch.arange(window)
    ys = corners[:, :, 0, None, None] + offsets[:, None]  # (K, T·N, f, 1)
    xs = corners[:, :, 1, None, None] + offsets[None, :]  # (K, T·N, 1, f)
    flat = (ys * width + xs).reshape(count, -1)
    mask = torch.zeros(count, height * width, dtype=torch.bool)
    mask.scatter_(1, flat, True)
    return mask.view(count, height, width)


def train_masks(cfg: WorldConfig, agents: int, images: ImageSet, generator: torch.Generator) -> torch.Tensor:
    """(K, H, W) masks of fresh random walks from the layout's initial poses (one epoch's draw)."""
    _, _, H, W = images.images.shape
    poses0 = world.initial_poses(cfg.layout, len(images), agents, H, W, cfg.window, generator)
    return seen_masks(walk_poses(cfg, poses0, H, W, generator), H, W, cfg.window)


def test_masks(cfg: WorldConfig, agents: int, images: ImageSet, seed: int, batch: int, device: str = "cpu") -> torch.Tensor:
    """(K, H, W) masks of the random walks evaluate(policy="uniform", seed=seed, batch=batch) uses
    on `device` (eval_setup's two parts: the images stay where they are)."""
    _, _, H, W = images.images.shape
    poses0 = eval_poses(cfg, len(images), agents, H, W, seed)
    gen = action_generator(seed, device)
    return seen_masks(walk_poses(cfg, poses0, H, W, gen, batch), H, W, cfg.window)


def apply(images: torch.Tensor, masks: torch.Tensor) -> torch.Tensor:
    """Images (K, C, H, W) with every pixel no agent saw set to 0."""
    return images * masks[:, None].to(images.dtype)
