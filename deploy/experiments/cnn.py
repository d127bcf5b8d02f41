"""The centralized baseline: a small CNN that sees, at once, every pixel the agents' random walks
uncovered (the masked image of the paper's Fig. 5), trained with cross-entropy.

Each epoch draws fresh random walks for the training images, as the distributed model gets
fresh walks every epoch, from the trainer's schedule (learner/schedule.py: the same epoch seeds
and image order); the test masks are fixed, the windows of the distributed model's own
random-walk evaluation. Trains into cfg.out with a checkpoint per epoch, so it resumes.
"""
from __future__ import annotations

import time
from pathlib import Path
from typing import Any

import torch
import torch.nn.functional as F
from torch import nn

from deploy.experiments import masks
from learner import checkpoint, metrics, schedule
from learner.config import TrainConfig


class MaskedCNN(nn.Module):
    def __init__(self, channels: int, height: int, width: int, classes: int):
        super().__init__()
        self.net = nn.Sequential(
            nn.Conv2d(channels, 16, 3, padding=1), nn.ReLU(), nn.MaxPool2d(2),
            nn.Conv2d(16, 32, 3, padding=1), nn.ReLU(), nn.MaxPool2d(2),
            nn.Flatten(), nn.Linear(32 * (height // 4) * (width // 4), 128), nn.ReLU(), nn.Linear(128, classes),
        )

    def forward(self, x: torch.Tensor) -> torch.Tensor:
        return self.net(x)


@torch.no_grad()
def accuracy(net: nn.Module, images: torch.Tensor, labels: torch.Tensor, device: str, batch: int = 2000) -> float:
    net.eval()
    correct = 0
    for start in range(0, len(labels), batch):
        logits = net(images[start : start + batch].to(device))
        correct += (logits.argmax(-1).cpu() == labels[start : start + batch]).sum().item()
    net.train()
    return correct / max(len(labels), 1)


def fit(train_set, test_set, cfg: TrainConfig, epochs: int) -> dict[str, Any]:
    """Train (or resume) the CNN into cfg.out; the result holds its final test accuracy."""
    out = Path(cfg.out)
    out.mkdir(parents=True, exist_ok=True)
    last, log = out / "last.pt", out / "metrics.jsonl"
    train_set, test_set = train_set.subset(cfg.train_subset), test_set.subset(cfg.test_subset)
    wcfg = cfg.world_config()
    _, C, H, W = train_set.images.shape
    torch.manual_seed(cfg.seed)
    net = MaskedCNN(C, H, W, train_set.classes).to(cfg.device)
    opt = torch.optim.Adam(net.parameters(), lr=cfg.lr)
    start_epoch = 0
    if last.exists():
        start_epoch = checkpoint.restore(checkpoint.load(last), net, opt, log)
    elif log.exists():
        log.unlink()
    test_seen = masks.test_masks(wcfg, cfg.agents, test_set, cfg.seed, cfg.eval_batch, cfg.device)
    test_images = masks.apply(test_set.images, test_seen)
    for epoch in range(start_epoch, epochs):
        seen = masks.train_masks(wcfg, cfg.agents, train_set, schedule.epoch_generator(cfg, epoch))
        order = schedule.epoch_order(cfg, epoch, len(train_set))
        begin, loss_sum, correct = time.perf_counter(), 0.0, 0
        for first in range(0, len(order), cfg.batch_size):
            idx = order[first : first + cfg.batch_size]
            x = masks.apply(train_set.images[idx], seen[idx]).to(cfg.device)
            y = train_set.labels[idx].to(cfg.device)
            logits = net(x)
            loss = F.cross_entropy(logits, y)
            opt.zero_grad(set_to_none=True)
            loss.backward()
            opt.step()
            loss_sum += loss.item() * len(idx)
            correct += (logits.argmax(-1) == y).sum().item()
        seconds = time.perf_counter() - begin
        row = {"epoch": epoch + 1, "train_loss": loss_sum / len(order), "train_accuracy": correct / len(order),
               "train_seconds": seconds, "images_per_s": len(order) / seconds if seconds > 0 else 0.0,
               "test_accuracy": accuracy(net, test_images, test_set.labels, cfg.device, cfg.eval_batch),
               "seen_fraction": seen.float().mean().item()}
        metrics.append(log, row)
        checkpoint.save(last, checkpoint.payload(cfg, net, opt, epoch + 1, row, rng=False))  # it draws from no global RNG
    rows = metrics.read(log)
    return {"accuracy": rows[-1]["test_accuracy"] if rows else None, "epochs": len(rows),
            "train_seconds": sum(r["train_seconds"] for r in rows), "test_seen_fraction": test_seen.float().mean().item()}
