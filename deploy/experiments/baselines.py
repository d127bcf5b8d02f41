"""baselines (the paper's Fig. 6): a centralized CNN on the masked image assembled from all agents'
random-walk windows (Fig. 5 shows one), the distributed model with random walks only, and the
learned policy; f=2, N=2, N_r=10, T=4, complete graph.

One distributed training run gives both the random-walk and the policy numbers (stage 2 leaves
the random-walk model unchanged); the CNN is its own cell, tested on the very windows the
distributed model's random-walk evaluation used.
"""
from __future__ import annotations

from deploy.experiments import cnn, common, cost, figures, masks
from deploy.experiments.runner import Cell, Context, Report
from deploy.experiments.table import Table

TITLE = "baselines: centralized CNN on the masked image vs random walk vs policy (Fig. 5, Fig. 6)"
SETTINGS = dict(agents=2, graph="complete", window=2, horizon=4)
PAPER_ROLLOUTS = 10


# the distributed model on every image at the paper's N_r=10, and the CNN for 10 epochs
BUDGETS = {"smoke": common.Smoke(),
           "quick": common.Quick(epochs_walk=8, epochs_policy=5, rollouts=10, train_subset=0, test_subset=0, cnn_epochs=10),
           "paper": common.Paper()}


def cells(budget: common.Budget) -> list[Cell]:
    cfg = common.cell_config(budget, PAPER_ROLLOUTS, **SETTINGS)
    cnn_cfg = common.cell_config(budget, PAPER_ROLLOUTS, **SETTINGS, epochs_walk=budget.cnn_epochs, epochs_policy=0)

    def fit(ctx: Context, cfg) -> dict:
        return cnn.fit(ctx.train_set, ctx.test_set, cfg, ctx.budget.cnn_epochs)

    cnn_seconds = cost.cnn_seconds(cost.train_images(cnn_cfg), cost.test_images(cnn_cfg), budget.cnn_epochs)
    return [Cell("distributed", cfg), Cell("cnn", cnn_cfg, fit=fit, estimate=cnn_seconds)]


def report(ctx: Context, results: dict[str, dict]) -> Report:
    d, c = results["distributed"], results["cnn"]
    rows = [
        {"method": "centralized CNN on the masked image (random-walk windows)", "accuracy": common.percent(c["accuracy"]),
         "epochs": c["epochs"], "train_seconds": c["train_seconds"]},
        {"method": "distributed, random walk", "accuracy": common.percent(d["walk"]), "epochs": ctx.budget.epochs_walk,
         "train_seconds": sum(r["train_seconds"] for r in ctx.curve("distributed") if r["stage"] == 1)},
        {"method": "distributed, learned policy (greedy)", "accuracy": common.percent(d["greedy"]), "epochs": d["epochs"],
         "train_seconds": d["train_seconds"]},
        {"method": "distributed, learned policy (sampled)", "accuracy": common.percent(d["sample"]), "epochs": d["epochs"],
         "train_seconds": d["train_seconds"]},
    ]
    table = Table(
        columns=[("method", "method"), ("accuracy", "test accuracy (%)"), ("epochs", "epochs"), ("train_seconds", "train time (s)")],
        rows=rows, title=TITLE,
        note=(f"f=2, N=2, T=4, complete graph, N_r={ctx.budget.rollouts_for(PAPER_ROLLOUTS)}; budget {ctx.budget.name}. "
              f"The random walks uncover {100 * c['test_seen_fraction']:.1f}% of a test image's pixels on average."),
    )
    return Report(table, [curves(ctx, rows), masked_examples(ctx)])


def curves(ctx: Context, rows: list[dict]):
    plt = figures.pyplot()
    fig, (left, right) = plt.subplots(1, 2, figsize=(11, 4), dpi=110, gridspec_kw={"width_ratios": [3, 2]})
    figures.plot_curves(left, ctx.curve("distributed"), "test accuracy per epoch", prefix="distributed, ")
    cnn_rows = ctx.curve("cnn")
    left.plot([r["epoch"] for r in cnn_rows], [100 * r["test_accuracy"] for r in cnn_rows], "-", color="tab:green",
              marker="s", ms=2.5, label="centralized CNN, masked image")
    left.set_xlabel("epoch")
    left.set_ylabel("test accuracy (%)")
    left.legend(fontsize=7)
    names = ["CNN\n(masked)", "random\nwalk", "policy\n(greedy)", "policy\n(sampled)"]
    values = [r["accuracy"] or 0.0 for r in rows]
    bars = right.bar(names, values, color=["tab:green", "tab:blue", "tab:red", "salmon"])
    for bar, v in zip(bars, values):
        right.text(bar.get_x() + bar.get_width() / 2, v, f"{v:.1f}", ha="center", va="bottom", fontsize=8)
    right.set_ylabel("test accuracy (%)")
    right.set_title(f"final, budget {ctx.budget.name}", fontsize=8)
    return figures.save(fig, ctx.out / "baselines.png")


def masked_examples(ctx: Context, count: int = 8):
    """Test digits and the masked image the CNN sees for them (the paper's Fig. 5)."""
    plt = figures.pyplot()
    cfg = common.cell_config(ctx.budget, PAPER_ROLLOUTS, **SETTINGS)
    test = ctx.test_images()
    seen = masks.test_masks(cfg.world_config(), cfg.agents, test, cfg.seed, cfg.eval_batch, ctx.device)[:count]
    images = test.images[:count]
    shown = masks.apply(images, seen)
    fig, axes = plt.subplots(2, count, figsize=(1.6 * count, 3.6), dpi=110, squeeze=False)
    for k in range(min(count, len(images))):
        axes[0, k].set_title(f"label {test.labels[k].item()}", fontsize=7)
        axes[1, k].set_xlabel(f"seen {100 * seen[k].float().mean():.1f}%", fontsize=7)
        for ax, img in ((axes[0, k], images[k]), (axes[1, k], shown[k])):
            ax.imshow(img[0].numpy(), cmap="gray", vmin=0, vmax=1)
            ax.set_xticks([])
            ax.set_yticks([])
    fig.suptitle("test images and what 2 agents' random walks (f=2, T=4) uncover: the centralized CNN's input", fontsize=8)
    return figures.save(fig, ctx.out / "baselines_masked.png")
