"""Every seed maic derives from a run's `--seed`, in one place, so that the drivers that must draw the
same numbers (the vectorized trainer, the world process, each agent process, the evaluator and the
experiments) cannot drift apart: change a derivation here and every one of them follows.

The two multipliers are primes, so the derived seeds of different (epoch, batch, agent) do not collide
for any run of practical length.
"""
from __future__ import annotations

EPOCH_PRIME = 1_000_003  # seeds of per-epoch and per-batch draws
ORDER_PRIME = 7919  # seeds of the epoch's image order, and the batch's offset in an agent's draws


def order_seed(seed: int, epoch: int) -> int:
    """Epoch `epoch`'s shuffle of the training set."""
    return seed * ORDER_PRIME + epoch


def epoch_seed(seed: int, epoch: int) -> int:
    """Epoch `epoch`'s draws: initial poses, T and N per batch (CPU) and actions (model device)."""
    return seed * EPOCH_PRIME + epoch


SHIFT_OFFSET = 2**40  # keeps an epoch's --augment-shift draws apart from its pose draws (same epoch, same seed)


def shift_seed(seed: int, epoch: int) -> int:
    """Epoch `epoch`'s image shifts (--augment-shift): a generator of their own, so that turning the
    augmentation on changes no other draw of the run."""
    return epoch_seed(seed, epoch) + SHIFT_OFFSET


def agent_seed(seed: int, slot: int, agent: int) -> int:
    """Agent `agent`'s action draws in the episode batch at `slot` of a swarm run seeded `seed` (agents/episode.py).

    The slot is the batch's place in the schedule (the k-th training batch of the run, or the k-th batch
    of an evaluation), not the world's batch id: a batch run again after a fault (a new id) draws the
    very same moves, so its update is the one an undisturbed run makes."""
    return (seed * EPOCH_PRIME + slot * ORDER_PRIME + agent) % (2**63)


def eval_pose_seed(seed: int) -> int:
    """An evaluation's random initial poses (learner/evaluate.py): the seed itself."""
    return seed


def eval_action_seed(seed: int) -> int:
    """An evaluation's sampled or random-walk actions: seeded apart from its poses'."""
    return seed + 1
