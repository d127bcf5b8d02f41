"""agents (the paper's Fig. 8): accuracy against the number of agents N = 1..6 on the complete
graph, f=4, N_r=25, T=4; and the same on a directed ring, which the paper does not show.

For N ≤ 2 the directed ring is the complete graph (N=1: no edges; N=2: 0→1, 1→0), so those
cells are trained once and reported for both graphs.
"""
from __future__ import annotations

from dataclasses import dataclass

from learner.experiments import common, figures
from learner.experiments.runner import Cell, Context, Report
from learner.experiments.table import Table

TITLE = "agents: accuracy vs the number of agents, complete graph and directed ring (Fig. 8)"
COUNTS = (1, 2, 3, 4, 5, 6)
GRAPHS = ("complete", "directed-ring")
SETTINGS = dict(window=4, horizon=4)
PAPER_ROLLOUTS = 25


@dataclass(frozen=True)
class Quick(common.Quick):
    """About 20 min on one core by cost.py (N_r=1 runs about 1.8 times slower per episode than
    the model says): 10 cells (Σ N = 39 agents) × 45,000 images × 4 walk epochs at N_r=1 and lr
    3e-3, then 1 policy epoch at N_r=4, T=4, 5,000 test images. Sized like the sweep's quick
    budget, for the same reason: many cells, few updates each (docs/EXPERIMENTS.md). The first
    quick budget (15,000 images, 4 + 3 epochs at N_r=4, lr 1e-3) gave 68.06% / 72.44% (walk /
    policy) at N=2 where a 60,000-image run gets 86.88% / 92.40% (generalization)."""

    epochs_walk: int = 4
    epochs_policy: int = 1
    rollouts: int = 4
    rollouts_walk: int = 1
    lr: float = 3e-3
    train_subset: int = 45000
    test_subset: int = 5000


@dataclass(frozen=True)
class Smoke(common.Smoke):
    """Ten cells of up to six agents: fewer images than the other smoke runs."""

    train_subset: int = 128
    test_subset: int = 100


BUDGETS = {"smoke": Smoke(), "quick": Quick(), "paper": common.Paper()}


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
