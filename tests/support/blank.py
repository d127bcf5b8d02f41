"""Images with blank windows, and what a percept depends on, by brute force (tests of agents/perception.blank_keys
and the percept tables that use it)."""
from __future__ import annotations

import torch


def blanked(images: torch.Tensor, g: torch.Generator, blocks: int = 3, side: int = 6) -> torch.Tensor:
    """`images` (B, C, H, W) with the background (image 0's top-left pixel, all channels) painted over `blocks`
    random side×side blocks of each image, so that some windows are blank in several images, some in one,
    and most in none."""
    out = images.clone()
    _, _, H, W = out.shape
    background = out[0, :, 0, 0].clone()
    for b in range(len(out)):
        for _ in range(blocks):
            y = int(torch.randint(0, H - side // 2, (1,), generator=g))
            x = int(torch.randint(0, W - side // 2, (1,), generator=g))
            out[b, :, y : y + side, x : x + side] = background[:, None, None]
    return out


def window_class(images: torch.Tensor, image: int, y: int, x: int, f: int) -> tuple:
    """What the percept of image `image`'s f×f window at (y, x) depends on: the pose and, unless the window is
    blank (every pixel the background), the image."""
    window = images[image, :, y : y + f, x : x + f]
    return ("blank", y, x) if bool((window == images[0, :, :1, :1]).all()) else (image, y, x)


def classes_seen(images: torch.Tensor, poses: torch.Tensor, f: int) -> tuple[int, int]:
    """(distinct window classes, distinct (image, pose) pairs) over a rollout's poses (T, B, R, N, 2)."""
    T, B, R, N, _ = poses.shape
    pairs = {(b, int(p[0]), int(p[1])) for b in range(B) for p in poses[:, b].reshape(-1, 2)}
    return len({window_class(images, *pair, f) for pair in pairs}), len(pairs)
