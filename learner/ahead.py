"""An on-policy batch's forward pass, run by the learner while the agents run the batch.

At --staleness 0 a sampled batch (stage 2) runs on the version its slot names, so the agents wait for
the learner's update of the batch before, and the learner for the agents' trajectories of this one: on
two cores each side idles while the other works. But the learner knows, from the world's `episodes`
payload alone, everything the agents' moves depend on but the last bit of π: the images, the initial
poses, the weights and the batch's draws (agents/draws.py). So it runs the batch as the vectorized
trainer would (sampled moves from those draws) as soon as the payload arrives, in a thread of the
lowest priority, which takes only the cores the agents leave idle. When the trajectories arrive,
learner/replay.replay takes this rollout where every move is the agents' (its values are then the
replay's, bit for bit: the replay takes recorded moves with the draw's own operations,
agents/step.sample_move), and replays the batch as before where one is not (a uniform that fell
between an agent's π and the batched one).
"""
from __future__ import annotations

import logging
import os
import threading
from concurrent.futures import Future, ThreadPoolExecutor
from typing import Mapping

import torch

from agents.config import WorldConfig
from agents.draws import batch_draws
from agents.net import AgentNet
from learner.rollout import Rollout, rollout

log = logging.getLogger("maic.learner")


def early_rollout(net: AgentNet, ep: Mapping, mix: torch.Tensor, cfg: WorldConfig, agents: int) -> Rollout:
    """The batch of the `episodes` payload `ep` as the vectorized trainer runs it, with autograd."""
    B, R = ep["poses0"].shape[:2]
    noise = batch_draws("sample", ep["seed"], ep["slot"], agents, cfg.horizon - 1, B, R, net.cfg.actions)
    return rollout(net, ep["images"], ep["poses0"], mix, cfg, "sample", noise=noise, communicate=ep["communicate"])


def _lowest_priority() -> None:
    """This thread at nice 19 (Linux: a thread's own; raising it needs no privilege)."""
    try:
        os.setpriority(os.PRIO_PROCESS, threading.get_native_id(), 19)
    except (AttributeError, OSError):  # no per-thread priority here: the thread runs at the process's
        pass


class Ahead:
    """At most one batch run ahead: (batch, version, its rollout to come)."""

    def __init__(self) -> None:
        self._pool: ThreadPoolExecutor | None = None
        self._early: tuple[int, int, Future] | None = None
        self.runs = self.hits = 0  # batches run ahead, and those whose moves were all the agents'

    def wants(self, b: int, ep: Mapping, version: int, stage: int) -> bool:
        """Whether batch b can run ahead: a sampled batch of this version's slot, on this version, in this stage
        (the modules that train are set: the rollout's path depends on them), not run ahead yet."""
        return (self._early is None or self._early[0] != b) and ep["policy"] == "sample" and \
            ep["slot"] == version and ep["version"] == version and ep["stage"] == stage

    def start(self, b: int, version: int, net: AgentNet, ep: Mapping, mix: torch.Tensor, cfg: WorldConfig, agents: int) -> None:
        if self._pool is None:
            self._pool = ThreadPoolExecutor(1, "maic-ahead", initializer=_lowest_priority)
        self._early = (b, version, self._pool.submit(early_rollout, net, ep, mix, cfg, agents))
        self.runs += 1

    def take(self, b: int, version: int) -> Rollout | None:
        """Batch b's rollout if it ran ahead on `version` (waiting for it to end); None otherwise. Either way
        nothing is held after."""
        early, self._early = self._early, None
        if early is None or early[:2] != (b, version):
            return None
        try:
            return early[2].result()
        except Exception as exc:  # (a bug; the replay still gives the update)
            log.warning("learner: batch %d's run ahead failed (%s: %s); replaying it", b, type(exc).__name__, exc)
            return None

    def drop(self, b: int) -> None:
        if self._early is not None and self._early[0] == b:
            self._early = None

    def summary(self) -> str:
        """'' when no batch ran ahead, else how many did, for the learner's closing line."""
        return (f"; {self.runs} sampled batch(es) ran here while their agents ran them, {self.hits} of them with every move "
                "the agents'" if self.runs else "")

    def close(self) -> None:
        if self._pool is not None:
            self._pool.shutdown(wait=True)
