"""--augment-shift: training images translated by a few pixels, a new shift per image and epoch.

Why: with f = 8 windows the agents see most of a digit, and the network fits the training set to
100% while the test accuracy stalls at ~99.1% (docs/results/f8_T9_N3_r2/); small translations are the
classic cure on MNIST. The agents keep their poses; what moves is the digit under them.

The shifts are part of the schedule (learner/schedule.py draws them with the batch), and both drivers
take a batch's pixels from `batch_images`, so a swarm's world serves its agents exactly the shifted
images that `maic train` trains on, and the learner replays those (they travel with the episode).
"""
from __future__ import annotations

import torch


def draw_shifts(count: int, limit: int, gen: torch.Generator) -> torch.Tensor:
    """(count, 2) long: each image's (dy, dx), uniform in [-limit, limit]."""
    return torch.randint(-limit, limit + 1, (count, 2), generator=gen)


def shift_images(images: torch.Tensor, shifts: torch.Tensor) -> torch.Tensor:
    """`images` (B, C, H, W) with image b moved down by shifts[b, 0] and right by shifts[b, 1] pixels;
    what comes in at the borders is zero (the background of the datasets maic ships recipes for)."""
    B, _, H, W = images.shape
    if tuple(shifts.shape) != (B, 2):
        raise ValueError(f"shifts {tuple(shifts.shape)} for {B} images: want ({B}, 2)")
    k = int(shifts.abs().max()) if B else 0
    if k >= min(H, W):
        raise ValueError(f"a shift of {k} pixels moves a {H}x{W} image out of its frame (--augment-shift < {min(H, W)})")
    if k == 0:
        return images.clone()
    padded = torch.nn.functional.pad(images, (k, k, k, k))
    rows = torch.arange(H, device=images.device)[None, :] + k - shifts[:, :1].to(images.device)  # (B, H)
    cols = torch.arange(W, device=images.device)[None, :] + k - shifts[:, 1:].to(images.device)  # (B, W)
    b = torch.arange(B, device=images.device)[:, None, None]
    return padded.permute(0, 2, 3, 1)[b, rows[:, :, None], cols[:, None, :]].permute(0, 3, 1, 2).contiguous()


def batch_images(images: torch.Tensor, image_ids: torch.Tensor, shifts: torch.Tensor | None) -> torch.Tensor:
    """The pixels a training batch is played on: its images, shifted where the schedule says so."""
    picked = images[image_ids]
    return picked if shifts is None else shift_images(picked, shifts)
