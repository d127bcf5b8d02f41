"""`maic show`: test digits with each agent's windows and path, and the masked image of what the
agents saw (as in the paper's Fig. 1 and Fig. 5)."""
from __future__ import annotations

from pathlib import Path

import torch

from agents.config import WorldConfig
from agents.net import AgentNet
from learner.evaluate import eval_setup
from learner.rollout import Rollout, rollout

COLOURS = ("tab:red", "tab:blue", "tab:green", "tab:orange", "tab:purple", "tab:cyan", "tab:pink", "tab:olive")


def seen_mask(poses: torch.Tensor, height: int, width: int, window: int) -> torch.Tensor:
    """(H, W) bool: pixels inside any window at `poses` (..., 2)."""
    mask = torch.zeros(height, width, dtype=torch.bool)
    for y, x in poses.reshape(-1, 2).tolist():
        mask[y : y + window, x : x + window] = True
    return mask


@torch.no_grad()
@torch.no_grad()
def episodes(net: AgentNet, images: torch.Tensor, mix: torch.Tensor, cfg: WorldConfig, agents: int, policy: str = "greedy",
             seed: int = 0, communicate: bool = True) -> Rollout:
    """The episodes `maic show` draws and `maic show --gif` animates: `maic eval`'s poses and seed, one rollout each."""
    poses0, gen = eval_setup(cfg, images, agents, seed)
    return rollout(net, images, poses0[:, None], mix, cfg, policy, generator=gen, communicate=communicate)


def show(
    net: AgentNet,
    images: torch.Tensor,
    labels: torch.Tensor,
    mix: torch.Tensor,
    cfg: WorldConfig,
    agents: int,
    path: str | Path,
    policy: str = "greedy",
    seed: int = 0,
    communicate: bool = True,
) -> Path:
    import matplotlib

    matplotlib.use("Agg")
    import matplotlib.pyplot as plt
    from matplotlib.patches import Rectangle

    count, channels, H, W = images.shape
    out = episodes(net, images, mix, cfg, agents, policy, seed, communicate)
    pred = out.q_bar[:, 0].argmax(-1)
    poses = out.poses[:, :, 0]  # (T, count, N, 2)
    f = cfg.window
    fig, axes = plt.subplots(2, count, figsize=(1.8 * count, 3.9), dpi=120, squeeze=False)
    for k in range(count):
        img = images[k].permute(1, 2, 0).squeeze(-1).numpy()
        cmap = "gray" if channels == 1 else None
        top, bottom = axes[0, k], axes[1, k]
        top.imshow(img, cmap=cmap, vmin=0, vmax=1)
        for i in range(agents):
            colour = COLOURS[i % len(COLOURS)]
            path_i = poses[:, k, i].float() + (f - 1) / 2
            top.plot(path_i[:, 1], path_i[:, 0], "-", color=colour, lw=1.2)
            for t, (y, x) in enumerate(poses[:, k, i].tolist()):
                top.add_patch(Rectangle((x - 0.5, y - 0.5), f, f, fill=False, ec=colour, lw=1.6 if t == 0 else 0.8))
        mask = seen_mask(poses[:, k], H, W, f).numpy()
        masked = img * (mask if channels == 1 else mask[..., None])
        bottom.imshow(masked, cmap=cmap, vmin=0, vmax=1)
        ok = "✓" if pred[k] == labels[k] else "✗"
        top.set_title(f"label {labels[k].item()} → {pred[k].item()} {ok}", fontsize=8)
        bottom.set_xlabel(f"seen: {mask.mean() * 100:.0f}% of pixels", fontsize=7)
        for ax in (top, bottom):
            ax.set_xticks([])
            ax.set_yticks([])
    fig.suptitle(f"{agents} agents, f={f}, T={cfg.horizon}, policy={policy}; thick box = start", fontsize=9)
    fig.tight_layout()
    path = Path(path)
    path.parent.mkdir(parents=True, exist_ok=True)
    fig.savefig(path)
    plt.close(fig)
    return path
