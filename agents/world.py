"""The world: images, poses, the observation window o(I, p) and the motion map g(p, a).

A pose is the (y, x) pixel of a window's top-left corner, a long tensor of shape (rows, 2).
Every function is batched over rows with no Python loop over agents, rollouts or images.
Observations depend only on (image, pose): this is what lets the learner replay a trajectory.
"""
from __future__ import annotations

import math

import torch

from agents.layouts import LAYOUTS, parse_layout

# Action indices; the motion table holds (dy, dx) per action in units of the stride.
UP, DOWN, LEFT, RIGHT = 0, 1, 2, 3
_MOVES = torch.tensor([[-1, 0], [1, 0], [0, -1], [0, 1]], dtype=torch.long)



def observe(images: torch.Tensor, image_index: torch.Tensor, poses: torch.Tensor, window: int) -> torch.Tensor:
    """Windows of `images` (B, C, H, W) for each row: image `image_index[r]` at `poses[r]`.

    Returns (rows, C, f, f). One advanced-indexing gather, so it costs rows·C·f² reads.
    """
    _, channels, height, width = images.shape
    offsets = torch.arange(window, device=images.device)
    ys = poses[:, 0:1] + offsets  # (rows, f)
    xs = poses[:, 1:2] + offsets
    flat = (ys[:, :, None] * width + xs[:, None, :]).reshape(len(poses), 1, window * window)
    chans = torch.arange(channels, device=images.device).view(1, channels, 1)
    pixels = images.reshape(images.shape[0], channels, height * width)
    out = pixels[image_index.view(-1, 1, 1), chans, flat]
    return out.view(len(poses), channels, window, window)


def move(poses: torch.Tensor, actions: torch.Tensor, stride: int, height: int, width: int, window: int) -> torch.Tensor:
    """g(p, a): move each pose by `stride` pixels; a move that would leave the image stays put."""
    step = _MOVES.to(poses.device)[actions] * stride
    new = poses + step
    inside = (new[:, 0] >= 0) & (new[:, 0] <= height - window) & (new[:, 1] >= 0) & (new[:, 1] <= width - window)
    return torch.where(inside[:, None], new, poses)


def normalise_pose(poses: torch.Tensor, height: int, width: int, window: int) -> torch.Tensor:
    """Poses scaled to [-1, 1] per axis, the input of the pose embedding λ."""
    span = torch.tensor([max(height - window, 1), max(width - window, 1)], dtype=torch.float32, device=poses.device)
    return poses.float() / span * 2.0 - 1.0


def _explicit_poses(poses: list[tuple[int, int]], agents: int, hi_y: int, hi_x: int) -> torch.Tensor:
    """A 'y,x;y,x' layout as (agents, 2), refused unless it names one pose per agent, all inside."""
    if len(poses) != agents:
        raise ValueError(f"initial layout lists {len(poses)} poses for {agents} agents")
    for y, x in poses:
        if not (0 <= y <= hi_y and 0 <= x <= hi_x):
            raise ValueError(f"initial pose ({y},{x}) is outside 0..{hi_y} x 0..{hi_x}")
    return torch.tensor(poses, dtype=torch.long)


def initial_poses(
    layout: str,
    count: int,
    agents: int,
    height: int,
    width: int,
    window: int,
    generator: torch.Generator | None = None,
) -> torch.Tensor:
    """Initial poses for `count` episodes of `agents` agents: (count, agents, 2), long.

    Named layouts:
      inner         evenly spaced on a circle inside the central box (deterministic); the default,
                    because at small windows starts at the border waste steps on blank pixels
      inner-random  uniform in the central box, drawn per episode
      centre        every agent at the image centre
      corners       agent i at corner i mod 4 (the paper's figures)
      spread        evenly spaced on a circle through most of the image
      random        uniform over the whole image, per episode
    The central box is the middle 20/28 of each side (MNIST's digit box).
    """
    # long because: one short branch per named layout, listed together as the docstring lists them
    hi_y, hi_x = height - window, width - window
    if hi_y < 0 or hi_x < 0:
        raise ValueError(f"window {window} does not fit in a {height}x{width} image")
    explicit = parse_layout(layout)
    if explicit is not None:
        return _explicit_poses(explicit, agents, hi_y, hi_x).expand(count, agents, 2).clone()
    cy, cx = hi_y / 2.0, hi_x / 2.0
    # central box: the middle 20/28 of the image, as poses whose window lies inside it
    box_y = (height * 4 / 28, height * 24 / 28 - window)
    box_x = (width * 4 / 28, width * 24 / 28 - window)
    if layout == "centre":
        base = torch.tensor([[round(cy), round(cx)]] * agents, dtype=torch.long)
    elif layout == "corners":
        corners = [(0, 0), (hi_y, hi_x), (0, hi_x), (hi_y, 0)]
        base = torch.tensor([corners[i % 4] for i in range(agents)], dtype=torch.long)
    elif layout in ("inner", "spread"):
        if layout == "inner":
            ry, rx = (box_y[1] - box_y[0]) / 2 * 0.6, (box_x[1] - box_x[0]) / 2 * 0.6
        else:
            ry, rx = hi_y / 2 * 0.8, hi_x / 2 * 0.8
        angles = [math.pi * 0.75 + 2 * math.pi * i / agents for i in range(agents)]
        base = torch.tensor(
            [[round(cy - ry * math.sin(a)), round(cx + rx * math.cos(a))] for a in angles], dtype=torch.long
        )
        if agents == 1:
            base = torch.tensor([[round(cy), round(cx)]], dtype=torch.long)
    elif layout in ("inner-random", "random"):
        if layout == "inner-random":
            lo = torch.tensor([box_y[0], box_x[0]]).floor().long()
            hi = torch.tensor([box_y[1], box_x[1]]).floor().long()
        else:
            lo, hi = torch.zeros(2, dtype=torch.long), torch.tensor([hi_y, hi_x])
        limit = torch.tensor([hi_y, hi_x])
        lo = lo.clamp(min=0).minimum(limit)
        hi = hi.minimum(limit).maximum(lo)  # a window too big for the box: the box shrinks to a point
        u = torch.rand(count, agents, 2, generator=generator)
        return lo + (u * (hi - lo + 1).float()).long().minimum(hi - lo)
    else:  # pragma: no cover - parse_layout already refused it
        raise ValueError(layout)
    base = torch.stack([base[:, 0].clamp(0, hi_y), base[:, 1].clamp(0, hi_x)], dim=1)
    return base.expand(count, agents, 2).clone()
