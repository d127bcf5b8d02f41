"""A rough cost model, so a budget's docstring and `maic experiment --estimate` can say how long
an experiment takes on one CPU core before anyone spends the time.

The trainer's cost is dominated by the per-agent, per-step work, so it scales with N_r·N·T and
hardly with f (measured: f=2, 4 and 8 within 10% at N=2, T=7, N_r=4).
"""
from __future__ import annotations

from learner.config import TrainConfig

TRAIN_IMAGES = 60_000
TEST_IMAGES = 10_000
# stage 1 (random walks) at f=4, T=7, N=2, N_r=4 on one core: 1,500 images/s
WALK_AGENT_STEPS_PER_S = 1500 * 4 * 2 * 7
# stage 2 (sampled policy, no reuse of windows across rollouts): 346 vs 775 images/s measured
# on the same (busy) core, benchmarks/train_throughput.py --stage 1|2
POLICY_SLOWDOWN = 2.2
# evaluation: 10,000 test images at N=2, T=7 in about a second, per policy
EVAL_AGENT_STEPS_PER_S = 10_000 * 2 * 7
EVAL_POLICIES_PER_EPOCH = 3  # greedy, sample, uniform (learner.train.evaluate_all)
EPOCH_OVERHEAD_S = 0.5  # two checkpoints and accuracy.png
# the centralized CNN (deploy/experiments/cnn.py), forward + backward, one core
CNN_IMAGES_PER_S = 2500


def train_images(cfg: TrainConfig) -> int:
    return min(cfg.train_subset or TRAIN_IMAGES, TRAIN_IMAGES)


def test_images(cfg: TrainConfig) -> int:
    return min(cfg.test_subset or TEST_IMAGES, TEST_IMAGES)


def cell_seconds(cfg: TrainConfig, extra_evals: int = 0) -> float:
    """Estimated seconds of one training run of `cfg`, plus `extra_evals` test-set evaluations."""
    # --agents-min / --horizon-min draw N and T per batch, independently and uniformly
    steps = (cfg.agents + (cfg.agents_min or cfg.agents)) / 2 * (cfg.horizon + (cfg.horizon_min or cfg.horizon)) / 2
    walk = train_images(cfg) * cfg.rollouts_in(1) * steps * cfg.epochs_walk / WALK_AGENT_STEPS_PER_S
    policy = train_images(cfg) * cfg.rollouts_in(2) * steps * cfg.epochs_policy * POLICY_SLOWDOWN / WALK_AGENT_STEPS_PER_S
    evals = (EVAL_POLICIES_PER_EPOCH * cfg.epochs + extra_evals) * test_images(cfg) * steps / EVAL_AGENT_STEPS_PER_S
    return walk + policy + evals + EPOCH_OVERHEAD_S * cfg.epochs


def cnn_seconds(train: int, test: int, epochs: int) -> float:
    return epochs * (train + test) / CNN_IMAGES_PER_S + EPOCH_OVERHEAD_S * epochs


def minutes(seconds: float) -> str:
    return f"{seconds / 60:.0f} min" if seconds < 5400 else f"{seconds / 3600:.1f} h"
