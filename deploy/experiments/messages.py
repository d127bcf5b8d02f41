"""messages (the paper's Fig. 9): t-SNE of the messages agent 0 sends at t=0 and at t=6 over 500
test trajectories (greedy policy), coloured by the true label. Early messages say little about
the digit; late ones should cluster by class. The table adds a number to the picture: the
leave-one-out 5-NN accuracy of the label from the messages themselves.
"""
from __future__ import annotations

import json

import torch

from deploy.experiments import common, embed, figures
from deploy.experiments.runner import Cell, Context, Report
from deploy.experiments.table import Table
from learner.evaluate import eval_setup
from learner.rollout import rollout
from learner.train import Run

TITLE = "messages: t-SNE of the messages at t=0 and t=6, by true label (Fig. 9)"
SETTINGS = dict(agents=2, graph="complete", window=4, horizon=7)
PAPER_ROLLOUTS = 30
TIMES = (0, 6)
AGENT = 0
EMBEDDING = "embedding.json"


# one cell: every image at N_r=8; the t-SNE of 500 trajectories takes seconds
BUDGETS = {"smoke": common.Smoke(),
           "quick": common.Quick(epochs_walk=6, epochs_policy=4, rollouts=8, train_subset=0, test_subset=0),
           "paper": common.Paper()}


@torch.no_grad()
def record(run: Run, count: int) -> tuple[torch.Tensor, torch.Tensor]:
    """Messages (T, K, n_m) agent AGENT sent on the first `count` test images, and their labels."""
    cfg, net = run.cfg, run.net
    test = run.test_set.subset(count)
    images = test.images.to(cfg.device)
    wcfg = cfg.world_config()
    poses0, gen = eval_setup(wcfg, images, cfg.agents, cfg.seed)  # the episodes evaluate() scores
    net.eval()
    out = rollout(net, images, poses0[:, None].to(images.device), run.mix, wcfg, "greedy", generator=gen,
                  communicate=cfg.communicate, record_messages=True)
    return out.messages[:, :, 0, AGENT].cpu(), test.labels


def measure(run: Run, ctx: Context) -> dict:
    messages, labels = record(run, ctx.budget.tsne_points)
    result, saved = {"points": len(labels)}, {"labels": labels.tolist()}
    for t in TIMES:
        points, method = embed.tsne(messages[t], run.cfg.seed)
        result[f"knn_t{t}"] = embed.knn_accuracy(messages[t], labels)
        result["method"] = method
        saved[f"t{t}"] = points.tolist()
    (ctx.cell_dir("model") / EMBEDDING).write_text(json.dumps(saved))
    return result


def cells(budget: common.Budget) -> list[Cell]:
    return [Cell("model", common.cell_config(budget, PAPER_ROLLOUTS, **SETTINGS), measure=measure)]


def report(ctx: Context, results: dict[str, dict]) -> Report:
    r = results["model"]
    rows = [{"time": t, "points": r["points"], "knn_accuracy": common.percent(r[f"knn_t{t}"]), "method": r["method"]} for t in TIMES]
    table = Table(
        columns=[("time", "t"), ("points", "trajectories"), ("knn_accuracy", "label from messages, 5-NN (%)"), ("method", "embedding")],
        rows=rows, title=TITLE,
        note=f"N=2, f=4, T=7, complete graph; messages of agent {AGENT}; budget {ctx.budget.name}; the model's test accuracy "
             f"(greedy) is {100 * r['greedy']:.2f}%. The 5-NN accuracy is leave-one-out in the message space, not in the embedding.",
    )
    saved = json.loads((ctx.cell_dir("model") / EMBEDDING).read_text())
    labels = torch.tensor(saved["labels"])
    plt = figures.pyplot()
    fig, axes = plt.subplots(1, len(TIMES), figsize=(5.2 * len(TIMES), 4.6), dpi=110, squeeze=False, layout="constrained")
    for ax, t in zip(axes[0], TIMES):
        xy = torch.tensor(saved[f"t{t}"]).numpy()
        scatter = ax.scatter(xy[:, 0], xy[:, 1], c=labels.numpy(), cmap="tab10", vmin=-0.5, vmax=9.5, s=7)
        ax.set_title(f"messages at t={t} (5-NN label accuracy {100 * r[f'knn_t{t}']:.1f}%)", fontsize=9)
        ax.set_xticks([])
        ax.set_yticks([])
    fig.colorbar(scatter, ax=axes[0].tolist(), ticks=range(10), label="true label")
    fig.suptitle(f"{r['method']} of agent {AGENT}'s messages, {r['points']} test trajectories; budget {ctx.budget.name}", fontsize=9)
    return Report(table, [figures.save(fig, ctx.out / "messages_tsne.png", tight=False)])
