"""What every experiment shares: the recommended training settings and the budgets.

`recommended()` is the one place the experiments take their training settings from, so a better
default (reward, baseline, layout) changes every experiment at once. A budget sizes every cell
(one training run) of an experiment; each experiment's quick budget is `Quick` (or, with many
cells, `ManyCells`) with the sizes that fit its cells into about half an hour of one CPU core
(cost.py estimates it; docs/EXPERIMENTS.md lists the estimates).
"""
from __future__ import annotations

from dataclasses import asdict, dataclass, replace
from typing import Any

from learner.config import TrainConfig

BUDGET_NAMES = ("smoke", "quick", "paper")


def recommended(**overrides: Any) -> TrainConfig:
    """The project's recommended training settings, with `overrides` applied."""
    base = dict(reward="ce", baseline=True, layout="inner", threads=1, progress=False)
    base.update(overrides)
    return TrainConfig(**base)


@dataclass(frozen=True)
class Budget:
    """Per-cell sizes of an experiment; 0 for rollouts means the experiment's own (paper) N_r."""

    name: str = "custom"
    epochs_walk: int = 30
    epochs_policy: int = 20
    rollouts: int = 0  # N_r in both stages; 0 = the value the paper uses for this experiment
    rollouts_walk: int = 0  # N_r in stage 1 only (0 = rollouts): random walks gain more from distinct images
    lr: float = 0.0  # Adam learning rate of stage 1 (0 = recommended()'s)
    layout: str = ""  # initial poses ("" = recommended()'s inner; "corners" = the paper's figures)
    train_subset: int = 0  # first K training images (0 = all 60,000)
    test_subset: int = 0  # first K test images (0 = all 10,000)
    batch_size: int = 64
    cnn_epochs: int = 30  # the centralized CNN baseline (experiment "baselines")
    tsne_points: int = 500  # trajectories in the message t-SNE (experiment "messages")
    cell_figures: bool = True  # each cell's accuracy.png, redrawn every epoch

    def rollouts_for(self, paper_rollouts: int) -> int:
        return self.rollouts or paper_rollouts

    def to_dict(self) -> dict[str, Any]:
        return asdict(self)

    def with_(self, **changes: Any) -> "Budget":
        return replace(self, **changes)


@dataclass(frozen=True)
class Smoke(Budget):
    """For the tests only: every code path in a few seconds per experiment; the numbers mean nothing."""

    name: str = "smoke"
    epochs_walk: int = 1
    epochs_policy: int = 1
    rollouts: int = 2
    train_subset: int = 256
    test_subset: int = 200
    batch_size: int = 64
    cnn_epochs: int = 1
    tsne_points: int = 60
    cell_figures: bool = False  # drawing would cost more than the cells' training


@dataclass(frozen=True)
class Quick(Budget):
    """Base of the experiments' quick budgets: a first look in about half an hour of one CPU core
    per experiment. Each experiment sets the subset, epochs and N_r that fit its cells."""

    name: str = "quick"
    epochs_walk: int = 4
    epochs_policy: int = 3
    rollouts: int = 4
    train_subset: int = 20000
    test_subset: int = 5000
    batch_size: int = 64
    cnn_epochs: int = 8
    tsne_points: int = 500


@dataclass(frozen=True)
class ManyCells(Quick):
    """The quick recipe of the experiments with many cells (sweep, agents, generalization): each
    cell gets few updates, so stage 1 sees many distinct images once (N_r=1; more rollouts of one
    image mostly repeat its windows) with a larger step (lr 3e-3), then one short policy stage at
    N_r=4 (docs/CHOICES.md, "Rollouts" and "Learning rates"). Experiments set the image count and
    the epochs that fit their cells."""

    epochs_walk: int = 4
    epochs_policy: int = 1
    rollouts: int = 4
    rollouts_walk: int = 1
    lr: float = 3e-3
    test_subset: int = 5000


@dataclass(frozen=True)
class ManySmoke(Smoke):
    """The smoke budget of the experiments with many cells: fewer images, to stay within seconds."""

    train_subset: int = 128
    test_subset: int = 100


@dataclass(frozen=True)
class Paper(Budget):
    """The paper's protocol: each experiment's N_r, 30 random-walk then 20 policy epochs, batch 64,
    all 60,000 training and 10,000 test images. Meant for `--device cuda`: on one CPU core it takes
    hours to days per experiment (`maic experiment all --budget paper --estimate`)."""

    name: str = "paper"
    epochs_walk: int = 30
    epochs_policy: int = 20
    rollouts: int = 0
    train_subset: int = 0
    test_subset: int = 0
    batch_size: int = 64
    cnn_epochs: int = 30
    tsne_points: int = 500


def cell_config(budget: Budget, paper_rollouts: int, **settings: Any) -> TrainConfig:
    """recommended() sized by `budget`; `settings` are the experiment's own (N, f, T, graph, ...)."""
    sizes = dict(
        epochs_walk=budget.epochs_walk,
        epochs_policy=budget.epochs_policy,
        rollouts=budget.rollouts_for(paper_rollouts),
        train_subset=budget.train_subset,
        test_subset=budget.test_subset,
        batch_size=budget.batch_size,
    )
    if budget.rollouts_walk:
        sizes.update(rollouts=budget.rollouts_walk, rollouts_policy=budget.rollouts_for(paper_rollouts))
    if budget.lr:
        sizes.update(lr=budget.lr)
    if budget.layout:
        sizes.update(layout=budget.layout)
    sizes.update(settings)
    return recommended(**sizes)


def error_reduction(walk: float | None, policy: float | None) -> float | None:
    """(err_walk − err_policy) / err_walk as a fraction; None where undefined (no walk error)."""
    if walk is None or policy is None:
        return None
    err_walk, err_policy = 1.0 - walk, 1.0 - policy
    if err_walk <= 0:
        return None
    return (err_walk - err_policy) / err_walk


def percent(x: float | None) -> float | None:
    return None if x is None else 100.0 * x
