"""What a swarm run measures, batch by batch: one BatchResult per episode batch, summed in Stats
into the figures `maic swarm --summary` writes and docs/SWARM.md reports."""
from __future__ import annotations

import statistics
from dataclasses import dataclass, field
from typing import Any

import torch


@dataclass
class BatchResult:
    batch: int
    classes: torch.Tensor  # (B·R,) the agents' common class per episode (a vote if they disagree)
    agree: bool
    rounds: int
    seconds: float  # episodes message to the last result
    steps_seconds: float  # the slowest agent's T steps
    exchange_seconds: float  # the slowest agent's waiting for messages
    consensus_seconds: float


@dataclass
class Stats:
    episodes: int = 0
    batches: int = 0
    failed: int = 0
    disagreements: int = 0
    seconds: float = 0.0
    steps_seconds: float = 0.0
    exchange_seconds: float = 0.0
    consensus_seconds: float = 0.0
    rounds: int = 0
    reruns: int = 0  # training batches run again (their first run's update was lost with a learner or a world)
    rewinds: int = 0  # times the schedule went back to the learner's version (a learner restart, a batch it gave up)
    failures: list[str] = field(default_factory=list)
    per_batch: list[tuple[int, float, float, float]] = field(default_factory=list)  # episodes, batch, steps, waiting s

    def add(self, res: BatchResult, episodes: int) -> None:
        self.per_batch.append((episodes, res.seconds, res.steps_seconds, res.exchange_seconds))
        self.episodes += episodes
        self.batches += 1
        self.disagreements += int(not res.agree)
        self.seconds += res.seconds
        self.steps_seconds += res.steps_seconds
        self.exchange_seconds += res.exchange_seconds
        self.consensus_seconds += res.consensus_seconds
        self.rounds += res.rounds

    def summary(self, horizon: int) -> dict[str, Any]:
        """Totals, and medians over batches (robust to a batch whose processes were descheduled)."""
        b = max(self.batches, 1)
        med = [statistics.median(col) for col in zip(*self.per_batch)] if self.per_batch else [0, 0.0, 0.0, 0.0]
        return {
            "episodes": self.episodes, "batches": self.batches, "failed_batches": self.failed,
            "reruns": self.reruns, "rewinds": self.rewinds,
            "episodes_per_s": self.episodes / self.seconds if self.seconds > 0 else 0.0,
            "batch_ms": 1e3 * self.seconds / b,
            "step_ms": 1e3 * self.steps_seconds / b / max(horizon, 1),
            "exchange_ms": 1e3 * self.exchange_seconds / b / max(horizon - 1, 1),
            "consensus_ms": 1e3 * self.consensus_seconds / b,
            "consensus_rounds": self.rounds / b,
            "disagreements": self.disagreements,
            "median_episodes_per_s": med[0] / med[1] if med[1] > 0 else 0.0,
            "median_step_ms": 1e3 * med[2] / max(horizon, 1),
            "median_exchange_ms": 1e3 * med[3] / max(horizon - 1, 1),
            "failures": self.failures[-20:],
        }
