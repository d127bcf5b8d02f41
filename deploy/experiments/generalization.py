"""generalization, from the paper's concluding remarks: a model trained with horizon T1 executed
with longer horizons T2, and a model trained with 3 agents executed with fewer or more.

Every agent runs the same weights, so a trained swarm runs with any N by building the graph
(mix matrix) for that N, and with any T by running more steps; nothing is retrained. Beside each
fixed-size model, one trained with T (or N) drawn per batch from a range (`--horizon-min`,
`--agents-min`) runs the same tests: does training on a range buy a model for every size?
"""
from __future__ import annotations

import torch

from agents.config import WorldConfig
from deploy.experiments import common, cost, figures
from deploy.experiments.runner import Cell, Context, Report
from deploy.experiments.table import Table
from learner.config import span
from learner.evaluate import evaluate
from learner.train import Run

TITLE = "generalization: trained with T1 run with T2 > T1; trained with 3 agents run with 2 and 4"
PAPER_ROLLOUTS = 30
TRAIN_HORIZON = 4
HORIZON_RANGE = (4, 10)  # the range-trained model: T drawn per batch from 4..10
RUN_HORIZONS = (4, 5, 6, 7, 8, 10, 12)
TRAIN_AGENTS = 3
AGENTS_RANGE = (1, 6)
RUN_AGENTS = (1, 2, 3, 4, 5, 6, 8)
HORIZON_CELL = dict(agents=2, graph="complete", window=4, horizon=TRAIN_HORIZON)
HORIZON_RANGE_CELL = dict(HORIZON_CELL, horizon=HORIZON_RANGE[1], horizon_min=HORIZON_RANGE[0])
AGENTS_CELL = dict(agents=TRAIN_AGENTS, graph="complete", window=4, horizon=4)
AGENTS_RANGE_CELL = dict(AGENTS_CELL, agents=AGENTS_RANGE[1], agents_min=AGENTS_RANGE[0])
POLICIES = (("uniform", "random_walk"), ("greedy", "policy"))


# four cells and seven evaluations each: every image, 6 walk and 2 policy epochs fit the quick half hour
BUDGETS = {"smoke": common.Smoke(),
           "quick": common.ManyCells(epochs_walk=6, epochs_policy=2, train_subset=0),
           "paper": common.Paper()}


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
    return {"runs": {str(n): accuracies(run, wcfg, n, run.cfg.load_graph(n).mix_matrix())
                     for n in RUN_AGENTS}}


# test -> (unit, executed values, measure, [(cell, settings, trained range)]); the first model of
# each test is the fixed-size one, the second the range-trained one
TESTS = {
    "horizon": ("T", RUN_HORIZONS, measure_horizons, [(f"T{TRAIN_HORIZON}", HORIZON_CELL, (TRAIN_HORIZON, TRAIN_HORIZON)),
                                                      ("T{}-{}".format(*HORIZON_RANGE), HORIZON_RANGE_CELL, HORIZON_RANGE)]),
    "agents": ("N", RUN_AGENTS, measure_agents, [(f"N{TRAIN_AGENTS}", AGENTS_CELL, (TRAIN_AGENTS, TRAIN_AGENTS)),
                                                 ("N{}-{}".format(*AGENTS_RANGE), AGENTS_RANGE_CELL, AGENTS_RANGE)]),
}


def cells(budget: common.Budget) -> list[Cell]:
    out = []
    for _, values, measure, models in TESTS.values():
        for name, settings, (low, high) in models:
            cfg = common.cell_config(budget, PAPER_ROLLOUTS, **settings)
            # the extra evaluations, in units of one evaluation at the cell's own (mean) N·T
            extra = sum(2 * v / ((low + high) / 2) for v in values)
            out.append(Cell(name, cfg, measure=measure, estimate=cost.cell_seconds(cfg, round(extra))))
    return out


def report(ctx: Context, results: dict[str, dict]) -> Report:
    rows = []
    for test, (unit, values, _, models) in TESTS.items():
        for cell, _, (low, high) in models:
            for v in values:
                acc = results[cell]["runs"][str(v)]
                rows.append({"test": test, "trained": f"{unit}={span(low, high)}", "executed": f"{unit}={v}", "value": v,
                             "cell": cell, "random_walk": common.percent(acc["random_walk"]),
                             "policy": common.percent(acc["policy"]),
                             "as_trained": ("yes" if low == high else "in range") if low <= v <= high else ""})
    table = Table(
        columns=[("test", "test"), ("trained", "trained with"), ("executed", "executed with"), ("random_walk", "random walk (%)"),
                 ("policy", "policy, greedy (%)"), ("as_trained", "as trained")],
        rows=rows, title=TITLE,
        note=f"f=4, complete graph; horizon test N=2; agents test T=4; budget {ctx.budget.name}. Nothing is retrained: "
             "the same weights run with the new T, or with the mix matrix of the complete graph on the new N. "
             "A range (T=4..10) means T was drawn per training batch from it.",
    )
    plt = figures.pyplot()
    fig, axes = plt.subplots(1, 2, figsize=(11, 4), dpi=110)
    for ax, (_, _, _, models), xlabel in zip(axes, TESTS.values(), ("T2 (horizon at execution)", "agents at execution")):
        for (cell, _, _), style in zip(models, ("-", "--")):
            part = [r for r in rows if r["cell"] == cell]
            for key, label, colour in (("random_walk", "random walk", "tab:blue"), ("policy", "policy (greedy)", "tab:red")):
                ax.plot([r["value"] for r in part], [r[key] for r in part], style, color=colour, marker="o", ms=3,
                        label=f"{label}, trained {part[0]['trained']}")
        ax.axvline(models[0][2][0], color="grey", ls=":", lw=1)  # the fixed-size model's T or N
        ax.set_xlabel(xlabel)
        ax.set_ylabel("test accuracy (%)")
        ax.grid(alpha=0.3)
        ax.legend(fontsize=7)
    axes[0].set_title(f"N=2; trained with T={TRAIN_HORIZON} (dotted line) or T drawn from {span(*HORIZON_RANGE)}", fontsize=9)
    axes[1].set_title(f"T=4; trained with N={TRAIN_AGENTS} (dotted line) or N drawn from {span(*AGENTS_RANGE)}", fontsize=9)
    fig.suptitle(f"generalization; budget {ctx.budget.name}", fontsize=9)
    return Report(table, [figures.save(fig, ctx.out / "generalization.png")])
