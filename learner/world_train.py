"""`maic train`'s schedule through the swarm, every update applied exactly once, in order, whatever dies.

The schedule is a row of *slots*: slot s is the s-th training batch of the run (epoch s // P, its
(s % P)-th batch, P batches per epoch; learner/schedule.py makes each one from the seed alone), and
the test evaluation of epoch e falls between slots e·P − 1 and e·P. The learner's weights version is
the number of updates it has applied, so it is also the next slot it can apply: it applies slot s
only at version s, once (learner/server.py). The world keeps its journal (learner/journal.py) and
drives the run from three facts:

- the learner's version v (asked of the live learner whenever it (re)starts): the next slot to run;
- the journal: which slots already ran (their train accuracy) and which metrics rows are written;
- liveliness: a learner death aborts whatever runs (LearnerRestarted) and the schedule goes back to
  the restarted learner's version, re-running the batches whose updates died with it; an agent's
  death re-runs its batch (same slot, same draws); the world's own death is a restart from the
  journal at the live learner's version.

A batch's train accuracy is journaled before its outcome is published, so the journal is always at
or beyond the learner (v ≤ position), and a restarted world never needs a batch the learner has
already passed. At --staleness 0 every batch runs on the version equal to its slot, so a run
disturbed by any number of deaths ends with the same bits as an undisturbed one; with --staleness > 0
updates are still applied exactly once and in order, on versions that depend on timing.
"""
from __future__ import annotations

import json
import logging
import os
import time
from collections import deque
from pathlib import Path
from typing import Any

import torch

from agents.data import ImageSet
from bus import keys
from learner.augment import batch_images
from learner.config import TrainConfig
from learner.journal import BATCH_IDS, Journal
from learner.schedule import Batch, batches_per_epoch, epoch_batches, stage_of
from learner.world_node import BatchSpec, LearnerRestarted, WorldError, WorldNode, log as world_log

log = logging.getLogger("maic.world")
METRICS = "swarm_metrics.jsonl"


class Rewind(Exception):
    """The learner could not apply a slot (a part never reached it): run the schedule again from `slot`."""

    def __init__(self, slot: int):
        super().__init__(f"slot {slot}")
        self.slot = slot


class Trainer:
    def __init__(self, node: WorldNode, cfg: TrainConfig, train_set: ImageSet, test_set: ImageSet,
                 test_poses: torch.Tensor, journal: Journal, out: Path):
        self.node, self.cfg, self.train_set, self.test_set, self.test_poses = node, cfg, train_set, test_set, test_poses
        self.journal, self.out = journal, out
        self.per = batches_per_epoch(cfg, len(train_set))
        self.total = self.per * cfg.epochs
        self.pending: deque[tuple[int, int]] = deque()  # (slot, batch id) run but not yet applied by the learner
        self._epoch: tuple[int, list[Batch]] = (-1, [])
        self._tries: dict[int, int] = {}  # rewinds to a slot whose update the learner could not apply
        self._last_log = 0.0
        node.training = True
        node.on_trained = self._journal_slot

    # ----------------------------------------------------------------------------- the run

    def run(self) -> list[dict[str, Any]]:
        """Every slot's update applied once, every epoch's metrics row written; the rows."""
        if self.journal.state.done:  # a world restarted after the end: nothing left to run
            return self.rows()
        k = self.journal.start()
        self.node.next_batch = k * BATCH_IDS  # ids above any earlier start's: old payloads cannot pass as new
        self._write_metrics()
        slot = self._sync("start")
        while True:
            try:
                if self._run_from(slot):
                    self.journal.finish()
                    return self.rows()
            except Rewind as r:
                slot = self._rewind(r.slot)
            except LearnerRestarted:
                slot = self._sync("restart")

    def _run_from(self, slot: int) -> bool:
        """Run the schedule from `slot` to its end (LearnerRestarted / Rewind when it must go back)."""
        while True:
            epoch, k = divmod(slot, self.per)
            if k == 0 and epoch not in self.journal.state.rows:
                self._catch_up(everything=True)  # every update before it applied: the version is the epoch's end
                self._test_row(epoch)
            if slot >= self.total:
                self._catch_up(everything=True)
                return True
            overlap = k > 0 and self.batch_of(slot).policy == "uniform"  # a random walk's moves need no weights
            self._catch_up(overlap=overlap)
            if self.node.swarm.staleness == 0 and self.node.version != slot and not (overlap and self.node.version == slot - 1):
                log.warning("the learner is at version %d, the schedule at slot %d: going on from slot %d",
                            self.node.version, slot, self.node.version)
                slot = self._check_position(self.node.version)
                continue
            self._run_slot(slot)
            slot += 1

    def _run_slot(self, slot: int) -> None:
        batch = self.batch_of(slot)
        idx = batch.image_ids
        spec = BatchSpec(idx, batch_images(self.train_set.images, idx, batch.shifts), self.train_set.labels[idx],
                         batch.poses0, batch.policy, "train", batch.epoch, batch.stage, slot=slot,
                         epoch_end=slot % self.per == self.per - 1)
        if slot in self.journal.state.slots:
            self.node.stats.reruns += 1
        res = self.node.run_batch(spec)
        self.pending.append((slot, res.batch))
        self._progress(slot, batch)

    def _journal_slot(self, spec: BatchSpec, res) -> None:
        B, R = spec.poses0.shape[:2]
        correct = (res.classes.view(B, R) == spec.labels[:, None]).float().mean().item() * B
        self.journal.slot(spec.slot, correct, B, self.node.version)

    def batch_of(self, slot: int) -> Batch:
        """The schedule's batch at `slot` (learner/schedule.py; one epoch's batches made at a time)."""
        epoch, k = divmod(slot, self.per)
        if self._epoch[0] != epoch:
            _, _, H, W = self.train_set.images.shape
            self._epoch = (epoch, list(epoch_batches(self.cfg, epoch, len(self.train_set), H, W)))
        return self._epoch[1][k]

    # ------------------------------------------------------------------------- the learner

    def _sync(self, why: str) -> int:
        """The live learner's version, which is where the schedule goes on; batches in flight are dropped."""
        for slot, b in self.pending:  # superseded: the learner must not apply them (a failed outcome drops them)
            self.node.fail_batch(b, None, "superseded: the learner restarted")
        self.pending.clear()
        st = self.node.sync_learner()
        v = st["version"]
        if why == "restart":
            self.node.stats.rewinds += 1
            # the journaled slots from v on: each runs again (batches complete out of order, so slots below the
            # journal's position can be missing: those run for the first time)
            again = sum(1 for slot in self.journal.state.slots if slot >= v)
            log.warning("the learner restarted at weights version %d (its checkpoint): the schedule goes on from slot %d, "
                        "running again the %d batch(es) it had run from there", v, v, again)
        elif v:
            log.info("the learner is at weights version %d: the schedule goes on from slot %d of %d", v, v, self.total)
        if st["note"]:
            log.info("learner: %s", st["note"])
        return self._check_position(v)

    def _check_position(self, v: int) -> int:
        position = self.journal.state.position
        if v > position or v > self.total:
            raise WorldError(f"the learner is at version {v} (updates applied) but this run's journal has only "
                             f"{position} of {self.total} training batches: the learner's checkpoint is not of this run")
        return v

    def _rewind(self, slot: int) -> int:
        self._tries[slot] = self._tries.get(slot, 0) + 1
        if self._tries[slot] > self.node.swarm.retries + 1:
            raise WorldError(f"the learner could not apply slot {slot} after {self._tries[slot] - 1} re-runs")
        for _, b in self.pending:
            self.node.fail_batch(b, None, f"superseded: slot {slot} runs again")
        self.pending.clear()
        self.node.stats.rewinds += 1
        log.warning("the learner could not apply slot %d: running the schedule again from it", slot)
        return slot

    def _catch_up(self, everything: bool = False, overlap: bool = False) -> None:
        """Wait until at most --staleness run batches (none with `everything`) await the learner.

        Slot s is applied once the learner's version is above s; a status naming batch b or later at a
        version ≤ s says the learner gave batch b up (Rewind); the learner's death: LearnerRestarted."""
        limit = 0 if everything else max(self.node.swarm.staleness, int(overlap))
        node = self.node
        while len(self.pending) > limit:
            slot, b = self.pending[0]

            def ready(items):
                if node.learner_died():
                    return ("died", None)
                st = items.get(("status",))
                if st is not None and st["version"] > slot:
                    return ("applied", st)
                if st is not None and st["batch"] >= b:
                    return ("gave up", st)
                return None

            how, st = node.wait(ready, node.swarm.update_timeout, f"the learner did not apply batch {b} (slot {slot}) within "
                                f"{node.swarm.update_timeout:g} s (key {keys.status(node.run)})", WorldError)
            if how == "died":
                raise LearnerRestarted()
            if st["note"]:
                log.info("learner: %s", st["note"])
            node.version = st["version"]
            if how == "gave up":
                raise Rewind(st["version"])
            while self.pending and self.pending[0][0] < st["version"]:
                self.pending.popleft()

    # ------------------------------------------------------------------------------- rows

    def _test_row(self, epoch: int) -> None:
        extra: dict[str, Any] = {}
        if epoch:
            extra["train_accuracy"] = self._train_accuracy(epoch - 1)
        stage = stage_of(self.cfg, epoch - 1) if epoch else 1
        node = self.node
        acc, _ = node.evaluate(self.test_set.images, self.test_set.labels, self.test_poses, "greedy", node.swarm.episodes,
                               progress=False)
        row = {"epoch": epoch, "stage": stage, "version": node.version, **extra, "test_greedy": acc,
               **{k: v for k, v in node.stats.summary(node.wcfg.horizon).items() if k != "failures"}}
        self.journal.row(row)
        self._write_metrics()
        world_log.info("epoch %d (stage %d): version %d, %stest accuracy %.2f%%", epoch, stage, node.version,
                       f"train accuracy {100 * extra['train_accuracy']:.2f}%, " if "train_accuracy" in extra else "", 100 * acc)

    def _train_accuracy(self, epoch: int) -> float:
        """Epoch `epoch`'s train accuracy as the trainer reports it: from the learner's replays, under the
        weights each update trains (its status, once every update of the epoch is in). Where the newest
        status does not cover the whole epoch (none heard), the agents' own decisions, the journal's."""
        st = self.node.box.get(("status",))
        if st is not None and st["train_epoch"] == epoch and st["train_seen"] == len(self.train_set):
            return st["train_correct"] / st["train_seen"]
        log.warning("the learner's status holds no train accuracy of epoch %d: the row takes the agents' decisions",
                    epoch + 1)
        correct, seen = 0.0, 0
        for c, n in (self.journal.state.slots[s] for s in range(epoch * self.per, (epoch + 1) * self.per)):
            correct += c
            seen += n
        return correct / max(seen, 1)

    def rows(self) -> list[dict[str, Any]]:
        return [self.journal.state.rows[e] for e in sorted(self.journal.state.rows)]

    def _write_metrics(self) -> None:
        """swarm_metrics.jsonl: the journal's rows, written whole (temporary file, rename)."""
        self.out.mkdir(parents=True, exist_ok=True)
        tmp = self.out / (METRICS + ".tmp")
        tmp.write_text("".join(json.dumps(r) + "\n" for r in self.rows()))
        os.replace(tmp, self.out / METRICS)

    def _progress(self, slot: int, batch: Batch) -> None:
        now = time.monotonic()
        if now - self._last_log <= 1.0:
            return
        self._last_log = now
        epoch, k = divmod(slot, self.per)
        done = [self.journal.state.slots[s] for s in range(epoch * self.per, slot + 1) if s in self.journal.state.slots]
        seen = sum(n for _, n in done)
        log.info("train epoch %d (stage %d): %d/%d images, weights version %d, train accuracy %.2f%%, %.0f episodes/s",
                 epoch + 1, batch.stage, seen, len(self.train_set), self.node.version,
                 100 * sum(c for c, _ in done) / max(seen, 1), self.node.stats.summary(self.node.wcfg.horizon)["episodes_per_s"])
