"""communication (the paper's Fig. 7): agents that exchange messages during the horizon against
agents that do not (they still average their predictions at the end); N=2, f=4, N_r=40, T=6.
"""
from __future__ import annotations

from dataclasses import dataclass

from learner.experiments import common, figures
from learner.experiments.runner import Cell, Context, Report
from learner.experiments.table import Table

TITLE = "communication: with and without messages during the horizon (Fig. 7)"
SETTINGS = dict(agents=2, graph="complete", window=4, horizon=6)
PAPER_ROLLOUTS = 40
VARIANTS = (("with_messages", True), ("without_messages", False))


@dataclass(frozen=True)
class Quick(common.Quick):
    """About 22 min on one core by cost.py: 2 cells × 30,000 images × (6 walk + 4 policy epochs)
    × N_r=10 (the paper's 40 would be four times that) at N·T=12; all 10,000 test images."""

    epochs_walk: int = 6
    epochs_policy: int = 4
    rollouts: int = 10
    train_subset: int = 30000
    test_subset: int = 0


BUDGETS = {"smoke": common.Smoke(), "quick": Quick(), "paper": common.Paper()}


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
