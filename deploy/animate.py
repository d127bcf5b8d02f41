"""`maic show CKPT --gif OUT.gif` (or `--mp4`): test episodes animated step by step — each agent's
window moving over the digit with its path so far, the masked image filling in with what the agents
have seen, and each agent's class scores after every observation.

The episodes are `maic show`'s (the same poses, actions and seed as `maic eval`); the scores after
t observations are the prediction of a rollout that replays the first t − 1 moves with horizon t,
which is the agent's cell state after its t-th observation. matplotlib's animation writers only
(PillowWriter; FFMpegWriter where ffmpeg exists): no new dependency.
"""
from __future__ import annotations

import shutil
from dataclasses import replace
from pathlib import Path
from typing import Sequence

import torch

from agents.config import WorldConfig
from agents.net import AgentNet
from deploy.show import COLOURS, episodes, seen_mask
from learner.rollout import rollout


class NoFFmpeg(RuntimeError):
    """--mp4 where no ffmpeg is on PATH."""


@torch.no_grad()
def scores_per_step(net: AgentNet, images, poses0, mix, cfg: WorldConfig, actions, communicate: bool) -> torch.Tensor:
    """(T, K, N, M) softmax class scores of every agent after each of its T observations."""
    out = []
    for t in range(1, cfg.horizon + 1):
        r = rollout(net, images, poses0[:, None], mix, replace(cfg, horizon=t), "replay", actions=actions[: t - 1],
                    communicate=communicate)
        out.append(torch.softmax(r.q[:, 0].float(), -1))
    return torch.stack(out)


@torch.no_grad()
def animate(net: AgentNet, images: torch.Tensor, labels: torch.Tensor, mix: torch.Tensor, cfg: WorldConfig, agents: int,
            paths: str | Path | Sequence[str | Path], policy: str = "greedy", seed: int = 0, communicate: bool = True,
            fps: float = 2.0) -> list[Path]:
    """Write the animation of `images` (K, C, H, W) to each of `paths` (.gif with Pillow, .mp4 with ffmpeg): one
    frame per step, from one run of the episodes however many files are written."""
    # long because: one figure, three rows of panels and their per-frame update, kept together to read as one picture
    import matplotlib

    matplotlib.use("Agg")
    import matplotlib.pyplot as plt
    from matplotlib.animation import FFMpegWriter, FuncAnimation, PillowWriter
    from matplotlib.patches import Rectangle

    paths = [Path(p) for p in ([paths] if isinstance(paths, (str, Path)) else paths)]
    for path in paths:
        if path.suffix.lower() == ".mp4" and shutil.which("ffmpeg") is None:
            raise NoFFmpeg(f"{path}: an mp4 needs ffmpeg on PATH; write a .gif instead (--gif)")
    count, channels, H, W = images.shape
    out = episodes(net, images, mix, cfg, agents, policy, seed, communicate)
    poses, actions = out.poses[:, :, 0], out.actions  # (T, K, N, 2), (T−1, K, 1, N)
    scores = scores_per_step(net, images, out.poses[0, :, 0], mix, cfg, actions, communicate)  # (T, K, N, M)
    pred = out.q_bar[:, 0].argmax(-1)
    T, f, M = cfg.horizon, cfg.window, scores.shape[-1]
    fig, axes = plt.subplots(3, count, figsize=(1.9 * count, 5.6), dpi=80, squeeze=False,
                             gridspec_kw={"height_ratios": [1, 1, 0.8]})
    cmap = "gray" if channels == 1 else None
    pics = [images[k].permute(1, 2, 0).squeeze(-1).numpy() for k in range(count)]

    def frame(t: int) -> list:
        for k in range(count):
            top, mid, bottom = axes[0, k], axes[1, k], axes[2, k]
            for ax in (top, mid, bottom):
                ax.clear()
            top.imshow(pics[k], cmap=cmap, vmin=0, vmax=1)
            for i in range(agents):
                c = COLOURS[i % len(COLOURS)]
                centre = poses[: t + 1, k, i].float() + (f - 1) / 2
                top.plot(centre[:, 1], centre[:, 0], "-", color=c, lw=1.2)
                y, x = poses[t, k, i].tolist()
                top.add_patch(Rectangle((x - 0.5, y - 0.5), f, f, fill=False, ec=c, lw=2))
            mask = seen_mask(poses[: t + 1, k], H, W, f).numpy()
            mid.imshow(pics[k] * (mask if channels == 1 else mask[..., None]), cmap=cmap, vmin=0, vmax=1)
            width = 0.8 / agents
            for i in range(agents):
                bottom.bar((torch.arange(M) + (i - (agents - 1) / 2) * width).numpy(), scores[t, k, i].numpy(), width,
                           color=COLOURS[i % len(COLOURS)])
            bottom.set_ylim(0, 1)
            bottom.set_xticks(range(M))
            bottom.tick_params(labelsize=6)
            done = t == T - 1
            verdict = f" → {pred[k].item()} {'✓' if pred[k] == labels[k] else '✗'}" if done else ""
            top.set_title(f"label {labels[k].item()}{verdict}", fontsize=8)
            mid.set_xlabel(f"seen: {mask.mean() * 100:.0f}%", fontsize=7)
            for ax in (top, mid):
                ax.set_xticks([])
                ax.set_yticks([])
        fig.suptitle(f"{agents} agents, f={f}, step {t + 1}/{T}, policy {policy}; bars: each agent's class scores",
                     fontsize=9)
        return []

    frame(0)
    fig.tight_layout(rect=(0, 0, 1, 0.95))
    anim = FuncAnimation(fig, frame, frames=T, blit=False)
    for path in paths:
        path.parent.mkdir(parents=True, exist_ok=True)
        anim.save(str(path), writer=FFMpegWriter(fps=fps) if path.suffix.lower() == ".mp4" else PillowWriter(fps=fps))
    plt.close(fig)
    return paths
