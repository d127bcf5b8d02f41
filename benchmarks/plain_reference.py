"""A plain vectorized PyTorch implementation of the paper's model and update: the yardstick of
benchmarks/train_throughput.py (`--plain`), written as a competent first version would be.

Same network sizes and the same work per update as maic's trainer (B images × N_r rollouts × N
agents in one batch, T observations, stage 1 random walks or stage 2 sampled moves, the
generalized policy-gradient loss, Adam), with none of maic's tricks: nn.Conv2d and nn.LSTMCell,
the CNN run on every row at every step, messages computed at every step, plain Adam.
It is deliberately independent of maic's modules, so that changing those cannot move it.
"""
from __future__ import annotations

import torch
import torch.nn.functional as F
from torch import nn


class PlainAgent(nn.Module):
    def __init__(self, window: int, hidden: int = 64, message: int = 12, conv1: int = 16, conv2: int = 16,
                 classes: int = 10, actions: int = 4):
        super().__init__()
        n = hidden
        self.features = nn.Sequential(nn.Conv2d(1, conv1, 3, padding=1), nn.ReLU(), nn.Conv2d(conv1, conv2, 3, padding=1),
                                      nn.ReLU(), nn.Flatten(), nn.Linear(conv2 * window * window, n), nn.ReLU())
        self.pose = nn.Sequential(nn.Linear(2, n), nn.ReLU())
        self.decoder = nn.Sequential(nn.Linear(message, n), nn.ReLU())
        self.belief = nn.LSTMCell(3 * n, n)
        self.decision = nn.LSTMCell(3 * n, n)
        self.message = nn.Sequential(nn.Linear(n, n), nn.ReLU(), nn.Linear(n, message))
        self.policy = nn.Sequential(nn.Linear(n, n), nn.ReLU(), nn.Linear(n, actions))
        self.predict = nn.Sequential(nn.Linear(n, n), nn.ReLU(), nn.Linear(n, classes))


MOVES = torch.tensor([[-1, 0], [1, 0], [0, -1], [0, 1]])


def windows(images: torch.Tensor, index: torch.Tensor, pose: torch.Tensor, f: int) -> torch.Tensor:
    """(rows, 1, f, f) crops by unfold-free indexing."""
    ar = torch.arange(f)
    ys, xs = pose[:, 0:1] + ar, pose[:, 1:2] + ar
    return images[index[:, None, None], 0, ys[:, :, None], xs[:, None, :]][:, None]


def update(net: PlainAgent, opt: torch.optim.Optimizer, images: torch.Tensor, labels: torch.Tensor, pose0: torch.Tensor,
           mix: torch.Tensor, horizon: int, window: int, stage: int, gen: torch.Generator) -> float:
    """One generalized policy-gradient update on B images (B, 1, H, W), pose0 (B, R, N, 2)."""
    B, R, N, _ = pose0.shape
    _, _, H, W = images.shape
    rows, n = B * R * N, net.belief.hidden_size
    index = torch.arange(B).repeat_interleave(R * N)
    pose = pose0.reshape(rows, 2)
    h = c = hd = cd = torch.zeros(rows, n)
    msg = torch.zeros(rows, net.message[-1].out_features)
    log_p = torch.zeros(rows)
    for t in range(horizon):
        b = net.features(windows(images, index, pose, window))
        lam = net.pose(pose.float() / torch.tensor([H - window, W - window]).clamp(min=1))
        d = net.decoder(msg).view(B * R, N, n)
        dbar = torch.einsum("ij,gjn->gin", mix, d).reshape(rows, n)
        u = torch.cat([b, dbar, lam], dim=1)
        h, c = net.belief(u, (h, c))
        if stage == 2:
            hd, cd = net.decision(u, (hd, cd))
        msg = net.message(h)
        if t == horizon - 1:
            break
        if stage == 2:
            logp = F.log_softmax(net.policy(hd), dim=1)
            a = torch.multinomial(logp.detach().exp(), 1, generator=gen).squeeze(1)
            log_p = log_p + logp.gather(1, a[:, None]).squeeze(1)
        else:
            a = torch.randint(0, 4, (rows,), generator=gen)
        new = pose + MOVES[a] * window
        ok = (new >= 0).all(1) & (new[:, 0] <= H - window) & (new[:, 1] <= W - window)
        pose = torch.where(ok[:, None], new, pose)
    q = net.predict(c).view(B, R, N, -1).mean(dim=2)
    r = -((q - F.one_hot(labels, q.shape[-1]).float()[:, None]) ** 2).sum(-1)
    loss = -(log_p.view(B, R, N).sum(2) * r.detach() + r).mean()
    opt.zero_grad()
    loss.backward()
    opt.step()
    return loss.item()


def make(window: int, stage: int, lr: float = 1e-3, **sizes: int) -> tuple[PlainAgent, torch.optim.Optimizer]:
    net = PlainAgent(window, **sizes)
    train = ["features", "pose", "decoder", "belief", "message", "predict"] if stage == 1 else ["decision", "policy"]
    for name, module in net.named_children():
        module.requires_grad_(name in train)
    return net, torch.optim.Adam([p for p in net.parameters() if p.requires_grad], lr=lr)
