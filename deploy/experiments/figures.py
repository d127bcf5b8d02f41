"""Plotting helpers shared by the experiments' reports (matplotlib, Agg, PNG)."""
from __future__ import annotations

import math
from pathlib import Path
from typing import Any, Sequence


def pyplot():
    import matplotlib

    matplotlib.use("Agg")
    import matplotlib.pyplot as plt

    return plt


def save(fig, path: Path, tight: bool = True) -> Path:
    path.parent.mkdir(parents=True, exist_ok=True)
    if tight:
        fig.tight_layout()
    fig.savefig(path)
    pyplot().close(fig)
    return path


CURVES = (("test_uniform", "random walk", "tab:blue"), ("test_greedy", "policy (greedy)", "tab:red"))


def plot_curves(ax, rows: list[dict[str, Any]], title: str = "", prefix: str = "", style: str = "-") -> None:
    """Test accuracy per epoch (the paper's Fig. 3): random walk, and the policy in stage 2."""
    for key, label, colour in CURVES:
        points = [(r["epoch"], 100 * r[key]) for r in rows if r.get(key) is not None and (key == "test_uniform" or r.get("stage") == 2)]
        if points:
            xs, ys = zip(*points)
            ax.plot(xs, ys, style, color=colour, marker="o", ms=2.5, lw=1.2, label=prefix + label)
    walk = [r["epoch"] for r in rows if r.get("stage") == 1]
    if walk and len(walk) < len(rows):
        ax.axvline(max(walk) + 0.5, color="grey", ls=":", lw=1)
    ax.set_title(title, fontsize=8)
    ax.grid(alpha=0.3)
    ax.xaxis.get_major_locator().set_params(integer=True)


def curves_grid(panels: Sequence[tuple[str, list[dict[str, Any]]]], path: Path, columns: int, suptitle: str = "") -> Path:
    """One small accuracy-per-epoch panel per cell."""
    plt = pyplot()
    rows = math.ceil(len(panels) / columns)
    fig, axes = plt.subplots(rows, columns, figsize=(2.4 * columns, 2.0 * rows + 0.4), dpi=110, squeeze=False, sharey=True)
    for ax in axes.flat[len(panels):]:
        ax.axis("off")
    for ax, (title, curve) in zip(axes.flat, panels):
        plot_curves(ax, curve, title)
        ax.tick_params(labelsize=7)
    fullest = max(axes.flat[: len(panels)], key=lambda ax: len(ax.get_lines()))
    handles, labels = fullest.get_legend_handles_labels()
    if handles:
        fig.legend(handles, labels, fontsize=7, loc="upper right", ncol=len(handles))
    for ax in axes[-1]:
        ax.set_xlabel("epoch", fontsize=7)
    for ax in axes[:, 0]:
        ax.set_ylabel("test acc. (%)", fontsize=7)
    if suptitle:
        fig.suptitle(suptitle, fontsize=9)
    # tight_layout costs seconds on a grid of twenty panels; fixed margins do as well here
    fig.subplots_adjust(left=0.06, right=0.98, bottom=0.1 / rows + 0.02, top=1 - 0.28 / rows - 0.03, wspace=0.12, hspace=0.45)
    return save(fig, path, tight=False)


def heatmap(ax, values: list[list[float | None]], xlabels: Sequence[Any], ylabels: Sequence[Any], title: str,
            xlabel: str, ylabel: str, cmap: str = "viridis") -> None:
    """Annotated heatmap; None cells are left blank and marked n/a."""
    import numpy as np

    data = np.array([[np.nan if v is None else v for v in row] for row in values], dtype=float)
    finite = data[np.isfinite(data)]
    vmin, vmax = (float(finite.min()), float(finite.max())) if finite.size else (0.0, 1.0)
    image = ax.imshow(np.ma.masked_invalid(data), cmap=cmap, vmin=vmin, vmax=vmax if vmax > vmin else vmin + 1, aspect="auto")
    for i in range(data.shape[0]):
        for j in range(data.shape[1]):
            v = data[i, j]
            text = "n/a" if not np.isfinite(v) else f"{v:.1f}"
            bright = np.isfinite(v) and (v - vmin) > 0.6 * (vmax - vmin)
            ax.text(j, i, text, ha="center", va="center", fontsize=7, color="black" if bright or not np.isfinite(v) else "white")
    ax.set_xticks(range(len(xlabels)), [str(x) for x in xlabels])
    ax.set_yticks(range(len(ylabels)), [str(y) for y in ylabels])
    ax.set_xlabel(xlabel)
    ax.set_ylabel(ylabel)
    ax.set_title(title, fontsize=9)
    ax.figure.colorbar(image, ax=ax, fraction=0.046, pad=0.04)
