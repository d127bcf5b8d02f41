"""communication (the paper's Fig. 7): agents that exchange messages during the horizon against
agents that do not (they still average their predictions at the end); N=2, f=4, N_r=40, T=6.
"""
from __future__ import annotations

from deploy.experiments import common, figures
from deploy.experiments.runner import Cell, Context, Report
from deploy.experiments.table import Table

TITLE = "communication: with and without messages during the horizon (Fig. 7)"
SETTINGS = dict(agents=2, graph="complete", window=4, horizon=6)
PAPER_ROLLOUTS = 40
VARIANTS = (("with_messages", True), ("without_messages", False))


# two cells on 30,000 images at N_r=10 (the paper's 40 would take four times as long)
BUDGETS = {"smoke": common.Smoke(),
           "quick": common.Quick(epochs_walk=6, epochs_policy=4, rollouts=10, train_subset=30000, test_subset=0),
           "paper": common.Paper()}


def cells(budget: common.Budget) -> list[Cell]:
    return [Cell(name, common.cell_config(budget, PAPER_ROLLOUTS, **SETTINGS, communicate=talk)) for name, talk in VARIANTS]


def report(ctx: Context, results: dict[str, dict]) -> Report:
    rows = []
    for name, talk in VARIANTS:
        r = results[name]
        rows.append({"messages": "yes" if talk else "no", "random_walk": common.percent(r["walk"]),
                     "policy": common.percent(r["greedy"]), "policy_sampled": common.percent(r["sample"]),
                     "error_reduction": common.percent(common.error_reduction(r["walk"], r["greedy"])),
                     "train_seconds": r["train_seconds"]})
    table = Table(
        columns=[("messages", "messages during the horizon"), ("random_walk", "random walk (%)"), ("policy", "policy, greedy (%)"),
                 ("policy_sampled", "policy, sampled (%)"), ("error_reduction", "error reduction (%)"),
                 ("train_seconds", "train time (s)")],
        rows=rows, title=TITLE,
        note=f"N=2, f=4, T=6, complete graph, N_r={ctx.budget.rollouts_for(PAPER_ROLLOUTS)}; budget {ctx.budget.name}. "
             "Without messages the agents still average their predictions q at the end.",
    )
    plt = figures.pyplot()
    fig, ax = plt.subplots(figsize=(6.5, 4.2), dpi=110)
    for (name, talk), style in zip(VARIANTS, ("-", "--")):
        figures.plot_curves(ax, ctx.curve(name), prefix="with messages, " if talk else "without, ", style=style)
    ax.set_title(f"N=2, f=4, T=6; budget {ctx.budget.name}", fontsize=8)
    ax.set_xlabel("epoch")
    ax.set_ylabel("test accuracy (%)")
    ax.legend(fontsize=7)
    return Report(table, [figures.save(fig, ctx.out / "communication.png")])
