"""sweep: test accuracy over window size f × horizon T with N=2 on the complete graph, for random
walks and the learned policy, and the policy's error reduction (the paper's Fig. 4), with every
cell's accuracy-per-epoch curve (Fig. 3).

T=1 has no moves, so there is no policy to learn: those cells skip stage 2 and their error
reduction is undefined (n/a).
"""
from __future__ import annotations

from deploy.experiments import common, figures
from deploy.experiments.runner import Cell, Context, Report
from deploy.experiments.table import Table

TITLE = "sweep: accuracy over f x T, random walk vs policy (Fig. 3, Fig. 4)"
WINDOWS = (2, 4, 6, 8)
HORIZONS = (1, 3, 5, 7, 9)
AGENTS = 2
PAPER_ROLLOUTS = 30


# 48,000 images, 4 walk epochs: the twenty cells fit the quick half hour
BUDGETS = {"smoke": common.ManySmoke(), "quick": common.ManyCells(train_subset=48000), "paper": common.Paper()}


def cell_name(window: int, horizon: int) -> str:
    return f"f{window}_T{horizon}"


def cells(budget: common.Budget) -> list[Cell]:
    out = []
    for f in WINDOWS:
        for T in HORIZONS:
            cfg = common.cell_config(budget, PAPER_ROLLOUTS, agents=AGENTS, graph="complete", window=f, horizon=T,
                                     epochs_policy=0 if T == 1 else budget.epochs_policy)
            out.append(Cell(cell_name(f, T), cfg))
    return out


def report(ctx: Context, results: dict[str, dict]) -> Report:
    rows = []
    for f in WINDOWS:
        for T in HORIZONS:
            r = results[cell_name(f, T)]
            walk, policy = r["walk"], r["greedy"]
            reduction = None if T == 1 else common.error_reduction(walk, policy)
            rows.append({"window": f, "horizon": T, "random_walk": common.percent(walk), "policy": common.percent(policy),
                         "policy_sampled": common.percent(r["sample"]), "error_reduction": common.percent(reduction),
                         "epochs": r["epochs"], "train_seconds": r["train_seconds"]})
    table = Table(
        columns=[("window", "f"), ("horizon", "T"), ("random_walk", "random walk (%)"), ("policy", "policy, greedy (%)"),
                 ("policy_sampled", "policy, sampled (%)"), ("error_reduction", "error reduction (%)"),
                 ("epochs", "epochs"), ("train_seconds", "train time (s)")],
        rows=rows, title=TITLE,
        note=f"N={AGENTS}, complete graph; budget {ctx.budget.name}. Error reduction = (err_walk − err_policy) / err_walk; "
             "n/a at T=1 (no moves, so no policy).",
    )
    return Report(table, [heatmaps(ctx, rows), curves(ctx)])


def heatmaps(ctx: Context, rows: list[dict]) -> object:
    plt = figures.pyplot()
    grid = {(r["window"], r["horizon"]): r for r in rows}
    fig, axes = plt.subplots(1, 3, figsize=(14, 3.8), dpi=110)
    for ax, (key, title, cmap) in zip(axes, (("random_walk", "random walk: test accuracy (%)", "viridis"),
                                             ("policy", "learned policy: test accuracy (%)", "viridis"),
                                             ("error_reduction", "error reduction (%)", "magma"))):
        values = [[grid[(f, T)][key] for T in HORIZONS] for f in WINDOWS]
        figures.heatmap(ax, values, HORIZONS, WINDOWS, title, "T (observations)", "f (window side)", cmap)
    fig.suptitle(f"N={AGENTS}, complete graph, budget {ctx.budget.name}", fontsize=9)
    return figures.save(fig, ctx.out / "sweep_heatmaps.png")


def curves(ctx: Context) -> object:
    panels = [(f"f={f}, T={T}", ctx.curve(cell_name(f, T))) for f in WINDOWS for T in HORIZONS]
    return figures.curves_grid(panels, ctx.out / "sweep_curves.png", columns=len(HORIZONS),
                               suptitle=f"test accuracy per epoch (dotted: start of the policy stage); budget {ctx.budget.name}")
