"""Test-set evaluation: one rollout per image, with the greedy, sampled or random-walk policy."""
from __future__ import annotations

from dataclasses import dataclass

import torch

from agents import world
from agents.config import WorldConfig
from agents.net import AgentNet
from agents.seeds import eval_action_seed, eval_pose_seed
from bus.wire import POLICIES
from learner.rollout import rollout

EVAL_POLICIES = POLICIES  # every behaviour policy a batch may name (bus/wire.py)


@dataclass
class Evaluation:
    accuracy: float
    predicted: torch.Tensor  # (K,) class per image
    poses0: torch.Tensor  # (K, N, 2) the initial poses used


def eval_poses(cfg: WorldConfig, count: int, agents: int, height: int, width: int, seed: int) -> torch.Tensor:
    """Initial poses for evaluation; random layouts draw them from `seed`, so runs compare."""
    gen = torch.Generator().manual_seed(eval_pose_seed(seed))
    return world.initial_poses(cfg.layout, count, agents, height, width, cfg.window, gen)


def action_generator(seed: int, device: torch.device | str = "cpu") -> torch.Generator:
    """The generator of an evaluation's sampled or random-walk actions: seeded apart from the poses'."""
    return torch.Generator(device=device).manual_seed(eval_action_seed(seed))


def eval_setup(cfg: WorldConfig, images: torch.Tensor, agents: int, seed: int) -> tuple[torch.Tensor, torch.Generator]:
    """(initial poses (K, N, 2), action generator) of an evaluation of `images` (K, C, H, W) with
    `seed`: what evaluate() uses, so a figure or an experiment sees the episodes it scored."""
    _, _, H, W = images.shape
    return eval_poses(cfg, len(images), agents, H, W, seed), action_generator(seed, images.device)


@torch.no_grad()
def evaluate(
    net: AgentNet,
    images: torch.Tensor,
    labels: torch.Tensor,
    mix: torch.Tensor,
    cfg: WorldConfig,
    agents: int,
    policy: str = "greedy",
    batch: int = 2000,
    seed: int = 0,
    communicate: bool = True,
    poses0: torch.Tensor | None = None,
) -> Evaluation:
    """Accuracy of argmax q̄ over `images`; `seed` fixes random initial poses and sampled actions."""
    if poses0 is None:
        poses0, gen = eval_setup(cfg, images, agents, seed)
    else:
        gen = action_generator(seed, images.device)
    was_training = net.training
    net.eval()
    predicted = []
    for start in range(0, len(images), batch):
        imgs = images[start : start + batch]
        p0 = poses0[start : start + batch, None].to(images.device)
        out = rollout(net, imgs, p0, mix, cfg, policy, generator=gen, communicate=communicate)
        predicted.append(out.q_bar[:, 0].argmax(-1).cpu())
    net.train(was_training)
    pred = torch.cat(predicted) if predicted else torch.zeros(0, dtype=torch.long)
    acc = (pred == labels.cpu()).float().mean().item() if len(pred) else float("nan")
    return Evaluation(acc, pred, poses0)
