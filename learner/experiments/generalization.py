"""generalization, from the paper's concluding remarks: a model trained with horizon T1 executed
with longer horizons T2, and a model trained with 3 agents executed with fewer or more.

Every agent runs the same weights, so a trained swarm runs with any N by building the graph
(mix matrix) for that N, and with any T by running more steps; nothing is retrained.
"""
from __future__ import annotations

from dataclasses import dataclass

import torch

from agents.config import WorldConfig
from agents.graph import load_graph
from learner.evaluate import evaluate
from learner.experiments import common, cost, figures
from learner.experiments.runner import Cell, Context, Report
from learner.experiments.table import Table
from learner.train import Run

TITLE = "generalization: trained with T1 run with T2 > T1; trained with 3 agents run with 2 and 4"
PAPER_ROLLOUTS = 30
TRAIN_HORIZON = 4
RUN_HORIZONS = (4, 5, 6, 7, 8, 10)
TRAIN_AGENTS = 3
RUN_AGENTS = (1, 2, 3, 4, 5, 6)
HORIZON_CELL = dict(agents=2, graph="complete", window=4, horizon=TRAIN_HORIZON)
AGENTS_CELL = dict(agents=TRAIN_AGENTS, graph="complete", window=4, horizon=4)
POLICIES = (("uniform", "random_walk"), ("greedy", "policy"))


@dataclass(frozen=True)
class Quick(common.Quick):
    """About 22 min on one core by cost.py: 2 cells × 60,000 images × (6 walk + 4 policy epochs)
    × N_r=6 at N·T = 8 and 12, then 12 evaluations each on all 10,000 test images."""

    epochs_walk: int = 6
    epochs_policy: int = 4
    rollouts: int = 6
    train_subset: int = 0
    test_subset: int = 0


BUDGETS = {"smoke": common.Smoke(), "quick": Quick(), "paper": common.Paper()}


def accuracies(run: Run, wcfg: WorldConfig, agents: int, mix: torch.Tensor) -> dict[str, float]:
    cfg, test = run.cfg, run.test_set
    images = test.images.to(cfg.device)
    return {key: evaluate(run.net, images, test.labels, mix.to(cfg.device), wcfg, agents, policy, cfg.eval_batch, seed=cfg.seed,
                          communicate=cfg.communicate).accuracy for policy, key in POLICIES}


def measure_horizons(run: Run, ctx: Context) -> dict:
    base = run.cfg.world_config()
    return {"runs": {str(T): accuracies(run, WorldConfig(base.window, base.stride, T, base.layout), run.cfg.agents, run.mix)
                     for T in RUN_HORIZONS}}


def measure_agents(run: Run, ctx: Context) -> dict:
    wcfg = run.cfg.world_config()
    return {"runs": {str(n): accuracies(run, wcfg, n, load_graph(run.cfg.graph, n, need_strong=n > 1).mix_matrix())
                     for n in RUN_AGENTS}}


def cells(budget: common.Budget) -> list[Cell]:
    horizon = common.cell_config(budget, PAPER_ROLLOUTS, **HORIZON_CELL)
    agents = common.cell_config(budget, PAPER_ROLLOUTS, **AGENTS_CELL)
    # the extra evaluations, in units of one evaluation at the cell's own N·T
    extra_h = sum(2 * T / TRAIN_HORIZON for T in RUN_HORIZONS)
    extra_n = sum(2 * n / TRAIN_AGENTS for n in RUN_AGENTS)
    return [Cell(f"T{TRAIN_HORIZON}", horizon, measure=measure_horizons, estimate=cost.cell_seconds(horizon, round(extra_h))),
            Cell(f"N{TRAIN_AGENTS}", agents, measure=measure_agents, estimate=cost.cell_seconds(agents, round(extra_n)))]


def report(ctx: Context, results: dict[str, dict]) -> Report:
    rows = []
    for test, cell, trained, values, unit in (("horizon", f"T{TRAIN_HORIZON}", TRAIN_HORIZON, RUN_HORIZONS, "T"),
                                             ("agents", f"N{TRAIN_AGENTS}", TRAIN_AGENTS, RUN_AGENTS, "N")):
        for v in values:
            acc = results[cell]["runs"][str(v)]
            rows.append({"test": test, "trained": f"{unit}={trained}", "executed": f"{unit}={v}", "value": v,
                         "random_walk": common.percent(acc["random_walk"]), "policy": common.percent(acc["policy"]),
                         "as_trained": "yes" if v == trained else ""})
    table = Table(
        columns=[("test", "test"), ("trained", "trained with"), ("executed", "executed with"), ("random_walk", "random walk (%)"),
                 ("policy", "policy, greedy (%)"), ("as_trained", "as trained")],
        rows=rows, title=TITLE,
        note=f"f=4, complete graph; horizon test N=2; agents test T=4; budget {ctx.budget.name}. Nothing is retrained: "
             "the same weights run with the new T, or with the mix matrix of the complete graph on the new N.",
    )
    plt = figures.pyplot()
    fig, axes = plt.subplots(1, 2, figsize=(11, 4), dpi=110)
    for ax, test, trained, xlabel in ((axes[0], "horizon", TRAIN_HORIZON, "T2 (horizon at execution)"),
                                      (axes[1], "agents", TRAIN_AGENTS, "agents at execution")):
        part = [r for r in rows if r["test"] == test]
        for key, label, colour in (("random_walk", "random walk", "tab:blue"), ("policy", "policy (greedy)", "tab:red")):
            ax.plot([r["value"] for r in part], [r[key] for r in part], "-", color=colour, marker="o", ms=3, label=label)
        ax.axvline(trained, color="grey", ls=":", lw=1, label="as trained")
        ax.set_xlabel(xlabel)
        ax.set_ylabel("test accuracy (%)")
        ax.grid(alpha=0.3)
        ax.legend(fontsize=7)
    axes[0].set_title(f"trained with N=2, T={TRAIN_HORIZON}", fontsize=9)
    axes[1].set_title(f"trained with N={TRAIN_AGENTS}, T=4", fontsize=9)
    fig.suptitle(f"generalization; budget {ctx.budget.name}", fontsize=9)
    return Report(table, [figures.save(fig, ctx.out / "generalization.png")])
