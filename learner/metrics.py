"""The run's metrics log (JSON lines, one per epoch) and its accuracy-per-epoch figure."""
from __future__ import annotations

import json
from pathlib import Path
from typing import Any


def append(path: Path, row: dict[str, Any]) -> None:
    with open(path, "a") as fh:
        fh.write(json.dumps(row) + "\n")


def read(path: Path) -> list[dict[str, Any]]:
    if not path.exists():
        return []
    return [json.loads(line) for line in path.read_text().splitlines() if line.strip()]


def truncate(path: Path, last: int, key: str = "epoch") -> None:
    """Keep the rows whose `key` is at most `last` (a resumed run rewrites what came after)."""
    rows = [r for r in read(path) if r.get(key, 0) <= last]
    path.write_text("".join(json.dumps(r) + "\n" for r in rows))


def plot_accuracy(rows: list[dict[str, Any]], path: Path, title: str = "") -> None:
    import matplotlib

    matplotlib.use("Agg")
    import matplotlib.pyplot as plt

    fig, ax = plt.subplots(figsize=(6, 4), dpi=120)
    epochs = [r["epoch"] for r in rows]
    for key, label in (("test_uniform", "random walk"), ("test_greedy", "policy (greedy)"), ("test_sample", "policy (sampled)")):
        ys = [r.get(key) for r in rows]
        if any(y is not None for y in ys):
            ax.plot(epochs, [100 * y if y is not None else None for y in ys], marker="o", ms=3, label=label)
    walk_end = [r["epoch"] for r in rows if r.get("stage") == 1]
    if walk_end and len(walk_end) < len(rows):
        ax.axvline(max(walk_end) + 0.5, color="grey", ls=":", lw=1)
    ax.set_xlabel("epoch")
    ax.set_ylabel("test accuracy (%)")
    ax.set_title(title, fontsize=9)
    ax.grid(alpha=0.3)
    ax.legend()
    fig.tight_layout()
    fig.savefig(path)
    plt.close(fig)
