"""Test accuracy against minutes of training, from runs' metrics.jsonl (issue 24, part 2).

Minutes are the cumulative `train_seconds` of the rows (training only, not the per-epoch test
evaluations); accuracy is the greedy policy's (stage 2) or the random walks' (stage 1, `test_uniform`),
as each epoch's row reports it.

    python benchmarks/time_to_accuracy.py docs/results/f4_T7_N2_5min docs/results/f4_T7_N2_30min \
        --out docs/time_to_accuracy.png
"""
from __future__ import annotations

import argparse
import json
from pathlib import Path


def curve(folder: Path) -> tuple[list[float], list[float]]:
    """(minutes, test accuracy in %) after each epoch of the run in `folder`."""
    minutes, acc, total = [], [], 0.0
    for line in (folder / "metrics.jsonl").read_text().splitlines():
        if not line.strip():
            continue
        row = json.loads(line)
        total += row["train_seconds"]
        key = "test_greedy" if row.get("stage") == 2 else "test_uniform"
        minutes.append(total / 60)
        acc.append(100 * row[key])
    return minutes, acc


def main(argv: list[str] | None = None) -> int:
    p = argparse.ArgumentParser(description=__doc__.split("\n\n")[0])
    p.add_argument("runs", nargs="+", help="run folders holding metrics.jsonl")
    p.add_argument("--out", default="time_to_accuracy.png", help="the PNG to write (default: time_to_accuracy.png)")
    p.add_argument("--targets", default="97,98", help="horizontal lines at these accuracies, %% (default: 97,98)")
    p.add_argument("--zoom", type=float, default=96.0, help="the right panel's lowest accuracy, %% (default: 96)")
    args = p.parse_args(argv)
    import matplotlib

    matplotlib.use("Agg")
    import matplotlib.pyplot as plt

    # left: every run whole; right: the same curves near the top, where the targets lie (--zoom, %)
    fig, (ax, top) = plt.subplots(1, 2, figsize=(11, 4.6), dpi=110)
    lowest = 100.0
    for run in args.runs:
        x, y = curve(Path(run))
        lowest = min([lowest, *y])
        for a in (ax, top):
            a.plot(x, y, marker="o", ms=4 if a is top else 6, label=Path(run).name)
        for xi, yi in zip(x, y):
            print(f"{Path(run).name}: {xi:6.2f} min  {yi:6.2f}%")
    for t in filter(None, args.targets.split(",")):
        for a in (ax, top):
            a.axhline(float(t), color="grey", lw=0.8, ls="--")
            if a is top and float(t) >= args.zoom:
                a.annotate(f"{float(t):g}%", (1.0, float(t)), xycoords=("axes fraction", "data"), fontsize=7,
                           color="grey", ha="right", va="bottom")
    ax.set_xlabel("minutes of training (test evaluations not counted)")
    top.set_xlabel("minutes of training")
    ax.set_ylabel("test accuracy, %")
    ax.set_title("random walks in stage 1, the greedy policy in stage 2", fontsize=9)
    top.set_title(f"the same, from {args.zoom:g}%", fontsize=9)
    ax.set_ylim(max(0.0, min(75.0, lowest - 2)), 100)
    top.set_ylim(args.zoom, 100)
    for a in (ax, top):
        a.grid(alpha=0.3)
    ax.legend(fontsize=8)
    fig.tight_layout()
    fig.savefig(args.out)
    print(args.out)
    return 0


if __name__ == "__main__":
    raise SystemExit(main())
