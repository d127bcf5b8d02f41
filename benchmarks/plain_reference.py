"""A plain vectorized PyTorch implementation of the paper's model and update: the yardstick of
benchmarks/train_throughput.py and benchmarks/paired_updates.py (`--plain`), written as a competent
first version would be. It imports nothing from maic, so that changing maic cannot move it.

What it is: the same network (2 conv + FC features, pose and decoder FCs, belief and decision
LSTMs of n units, message / policy / prediction MLPs), the same rollouts and the same loss as maic's
trainer, for each stage — stage 1 (random walks train perception, communication, prediction),
stage 2 with the paper's split (`policy_trains="decision"`: the decision LSTM and the policy train)
and stage 2 with every module training (`"all"`). Same initial weights and draws give the same
loss and gradients as maic's update (tests/test_benchmarks.py checks it).

What it has (the ordinary care of a first version):
- one batch of all B images × N_r rollouts × N agents, a Python loop over the T steps only;
- nn.Conv2d (F.conv2d) on each step's windows, cut out with one advanced-indexing gather;
  nn.LSTMCell for both cells, nn.Linear for the rest;
- no work the loss does not need: no decision LSTM or policy in stage 1, no decision step after
  the last observation, no message after the last step; in the paper's stage 2 the whole belief
  chain (features, pose, decoder, belief LSTM, messages, prediction) runs under torch.no_grad(),
  since nothing in it trains and the reward is a constant there;
- cheap sampling: a random walk's moves drawn in one torch.randint, stage 2's moves by inverting
  π's CDF against uniforms drawn in one torch.rand (no Python loop per row);
- fused Adam (`torch.optim.Adam(..., fused=True)`) over the stage's parameters only.

What it deliberately lacks (maic's tricks): perception computed once per distinct (image, pose)
window, the first step shared by an image's rollouts, the feature CNN batched over all T steps of
a random walk, the [b, λ] gate projection out of the time loop, convolutions as dense matmuls,
hand-tuned backward passes, torch.compile, data parallelism.
"""
from __future__ import annotations

import torch
import torch.nn.functional as F
from torch import nn

MOVES = torch.tensor([[-1, 0], [1, 0], [0, -1], [0, 1]])  # up, down, left, right (dy, dx)
PERCEPTION = ("features", "pose", "decoder", "belief", "message", "predict")
DECISION = ("decision", "policy")


class PlainAgent(nn.Module):
    def __init__(self, window: int, hidden: int = 64, message: int = 12, conv1: int = 16, conv2: int = 16,
                 classes: int = 10, actions: int = 4, channels: int = 1):
        super().__init__()
        n = hidden
        self.features = nn.Sequential(nn.Conv2d(channels, conv1, 3, padding=1), nn.ReLU(), nn.Conv2d(conv1, conv2, 3, padding=1),
                                      nn.ReLU(), nn.Flatten(), nn.Linear(conv2 * window * window, n), nn.ReLU())
        self.pose = nn.Sequential(nn.Linear(2, n), nn.ReLU())
        self.decoder = nn.Sequential(nn.Linear(message, n), nn.ReLU())
        self.belief = nn.LSTMCell(3 * n, n)  # input u = [b, d̄, λ]
        self.decision = nn.LSTMCell(3 * n, n)
        self.message = nn.Sequential(nn.Linear(n, n), nn.ReLU(), nn.Linear(n, message))
        self.policy = nn.Sequential(nn.Linear(n, n), nn.ReLU(), nn.Linear(n, actions))
        self.predict = nn.Sequential(nn.Linear(n, n), nn.ReLU(), nn.Linear(n, classes))


def windows(images: torch.Tensor, index: torch.Tensor, pose: torch.Tensor, f: int) -> torch.Tensor:
    """(rows, C, f, f): image index[r]'s f×f window at pose[r] (top-left corner), one gather."""
    ar = torch.arange(f)
    ys, xs = pose[:, 0:1] + ar, pose[:, 1:2] + ar
    return images[index[:, None, None], :, ys[:, :, None], xs[:, None, :]].permute(0, 3, 1, 2)


def draws(stage: int, horizon: int, rows: int, gen: torch.Generator) -> torch.Tensor:
    """The update's randomness, drawn at once: (T−1, rows) moves (stage 1) or uniforms (stage 2)."""
    if stage == 1:
        return torch.randint(0, MOVES.shape[0], (horizon - 1, rows), generator=gen)
    return torch.rand((horizon - 1, rows), generator=gen)


def reward(q: torch.Tensor, labels: torch.Tensor, kind: str) -> torch.Tensor:
    """r (B, R) of the team's average prediction q (B, R, M)."""
    target = F.one_hot(labels, q.shape[-1]).to(q.dtype)[:, None]
    if kind == "l2":
        return -((q - target) ** 2).sum(-1)
    if kind == "l2-softmax":
        return -((q.softmax(-1) - target) ** 2).sum(-1)
    return (q.log_softmax(-1) * target).sum(-1)  # "ce"


def loss_of(net: PlainAgent, images: torch.Tensor, labels: torch.Tensor, pose0: torch.Tensor, mix: torch.Tensor,
            horizon: int, window: int, stage: int, drawn: torch.Tensor, reward_kind: str = "l2",
            baseline: bool = False) -> torch.Tensor:
    """−Ĵ of the generalized policy gradient for B images (B, C, H, W), initial poses (B, R, N, 2),
    mixing matrix (N, N) and the update's draws (see draws()): T observations, T−1 moves."""
    # long because: one episode loop with the stage's three variants in it reads best as one piece
    B, R, N, _ = pose0.shape
    _, _, H, W = images.shape
    rows, n = B * R * N, net.belief.hidden_size
    trains = any(p.requires_grad for name in PERCEPTION for p in getattr(net, name).parameters())
    belief_grad = torch.enable_grad() if trains else torch.no_grad()  # the paper's stage 2: a constant chain
    index = torch.arange(B).repeat_interleave(R * N)
    span = torch.tensor([max(H - window, 1), max(W - window, 1)], dtype=torch.float32)
    pose = pose0.reshape(rows, 2)
    h = c = hd = cd = torch.zeros(rows, n)
    msg = torch.zeros(B * R, N, net.message[-1].out_features)
    log_p = torch.zeros(rows)
    for t in range(horizon):
        last = t == horizon - 1
        with belief_grad:
            b = net.features(windows(images, index, pose, window))
            lam = net.pose(pose.float() / span * 2 - 1)
            dbar = torch.einsum("ij,gjn->gin", mix, net.decoder(msg)).reshape(rows, n)
            u = torch.cat([b, dbar, lam], dim=1)
            h, c = net.belief(u, (h, c))
            if not last:
                msg = net.message(h).view(B * R, N, -1)
        if last:
            break
        if stage == 1:
            a = drawn[t]
        else:
            hd, cd = net.decision(u, (hd, cd))
            logp = F.log_softmax(net.policy(hd), dim=1)
            cdf = logp.detach().exp().cumsum(dim=1)
            a = (cdf < drawn[t][:, None]).sum(dim=1).clamp_max(logp.shape[1] - 1)
            log_p = log_p + logp.gather(1, a[:, None]).squeeze(1)
        new = pose + MOVES[a] * window
        ok = (new >= 0).all(1) & (new[:, 0] <= H - window) & (new[:, 1] <= W - window)
        pose = torch.where(ok[:, None], new, pose)
    with belief_grad:
        r = reward(net.predict(c).view(B, R, N, -1).mean(dim=2), labels, reward_kind)
    advantage = r.detach()
    if baseline:
        advantage = advantage - advantage.mean(dim=1, keepdim=True)
    return -(log_p.view(B, R, N).sum(2) * advantage + r).mean()


def update(net: PlainAgent, opt: torch.optim.Optimizer, images: torch.Tensor, labels: torch.Tensor, pose0: torch.Tensor,
           mix: torch.Tensor, horizon: int, window: int, stage: int, gen: torch.Generator, reward_kind: str = "l2",
           baseline: bool = False) -> float:
    """One update: draw, roll out, −Ĵ, backward, Adam."""
    drawn = draws(stage, horizon, pose0[..., 0].numel(), gen)
    loss = loss_of(net, images, labels, pose0, mix, horizon, window, stage, drawn, reward_kind, baseline)
    opt.zero_grad(set_to_none=True)
    loss.backward()
    opt.step()
    return loss.item()


def trained_modules(stage: int, policy_trains: str = "decision") -> tuple[str, ...]:
    return PERCEPTION if stage == 1 else PERCEPTION + DECISION if policy_trains == "all" else DECISION


def make(window: int, stage: int, lr: float = 1e-3, policy_trains: str = "decision",
         **sizes: int) -> tuple[PlainAgent, torch.optim.Optimizer]:
    """A fresh network with the stage's modules trainable (the others frozen) and fused Adam over them."""
    net = PlainAgent(window, **sizes)
    train = trained_modules(stage, policy_trains)
    for name, module in net.named_children():
        module.requires_grad_(name in train)
    return net, torch.optim.Adam([p for p in net.parameters() if p.requires_grad], lr=lr, fused=True)
