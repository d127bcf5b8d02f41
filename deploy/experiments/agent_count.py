"""agents (the paper's Fig. 8): accuracy against the number of agents N = 1..6 on the complete
graph, f=4, N_r=25, T=4; and the same on a directed ring, which the paper does not show.

For N ≤ 2 the directed ring is the complete graph (N=1: no edges; N=2: 0→1, 1→0), so those
cells are trained once and reported for both graphs.
"""
from __future__ import annotations

from deploy.experiments import common, figures
from deploy.experiments.runner import Cell, Context, Report
from deploy.experiments.table import Table

TITLE = "agents: accuracy vs the number of agents, complete graph and directed ring (Fig. 8)"
COUNTS = (1, 2, 3, 4, 5, 6)
GRAPHS = ("complete", "directed-ring")
SETTINGS = dict(window=4, horizon=4)
PAPER_ROLLOUTS = 25


# ten cells, Σ N = 39 agents: 45,000 images, 4 walk epochs fit the quick half hour
BUDGETS = {"smoke": common.ManySmoke(), "quick": common.ManyCells(train_subset=45000), "paper": common.Paper()}


def cell_name(graph: str, agents: int) -> str:
    """The cell that trains `agents` agents on `graph` (shared where the graphs coincide)."""
    return f"{'complete' if agents <= 2 else graph}_N{agents}"


def cells(budget: common.Budget) -> list[Cell]:
    names = dict.fromkeys(cell_name(g, n) for g in GRAPHS for n in COUNTS)
    out = []
    for name in names:
        graph, agents = name.rsplit("_N", 1)
        out.append(Cell(name, common.cell_config(budget, PAPER_ROLLOUTS, **SETTINGS, agents=int(agents), graph=graph)))
    return out


def report(ctx: Context, results: dict[str, dict]) -> Report:
    rows = []
    for graph in GRAPHS:
        for n in COUNTS:
            name = cell_name(graph, n)
            r = results[name]
            rows.append({"graph": graph, "agents": n, "random_walk": common.percent(r["walk"]), "policy": common.percent(r["greedy"]),
                         "policy_sampled": common.percent(r["sample"]),
                         "error_reduction": common.percent(common.error_reduction(r["walk"], r["greedy"])),
                         "cell": name, "train_seconds": r["train_seconds"]})
    table = Table(
        columns=[("graph", "graph"), ("agents", "N"), ("random_walk", "random walk (%)"), ("policy", "policy, greedy (%)"),
                 ("policy_sampled", "policy, sampled (%)"), ("error_reduction", "error reduction (%)"), ("cell", "cell"),
                 ("train_seconds", "train time (s)")],
        rows=rows, title=TITLE,
        note=f"f=4, T=4, N_r={ctx.budget.rollouts_for(PAPER_ROLLOUTS)}; budget {ctx.budget.name}. "
             "For N ≤ 2 the directed ring is the complete graph: one cell serves both.",
    )
    plt = figures.pyplot()
    fig, ax = plt.subplots(figsize=(6.5, 4.2), dpi=110)
    for graph, style in zip(GRAPHS, ("-", "--")):
        part = [r for r in rows if r["graph"] == graph]
        for key, label, colour in (("random_walk", "random walk", "tab:blue"), ("policy", "policy", "tab:red")):
            ax.plot([r["agents"] for r in part], [r[key] for r in part], style, color=colour, marker="o", ms=3, label=f"{graph}, {label}")
    ax.set_xlabel("N (agents)")
    ax.set_ylabel("test accuracy (%)")
    ax.set_title(f"f=4, T=4; budget {ctx.budget.name}", fontsize=8)
    ax.grid(alpha=0.3)
    ax.legend(fontsize=7)
    grid = figures.curves_grid([(f"{r['graph']}, N={r['agents']}", ctx.curve(r["cell"])) for r in rows],
                               ctx.out / "agents_curves.png", columns=len(COUNTS),
                               suptitle=f"test accuracy per epoch; budget {ctx.budget.name}")
    return Report(table, [figures.save(fig, ctx.out / "agents.png"), grid])
