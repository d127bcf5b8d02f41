"""The world process: owns the dataset, hands out episode batches, collects every agent's class.

Observations: the `episodes` payload carries the pixels of the batch's images next to their ids
and every agent's initial pose, so agents need no dataset and compute o(I, p) themselves with
agents/world.observe (observations depend only on image and pose). The cost is B·C·H·W·4 bytes
per batch (200 KB for 64 MNIST images, once per batch, not per step); the alternative, a
queryable keyed by pose, would add a round trip to every step (docs/SWARM.md compares them).

A batch ends when every agent's result has arrived. It fails, is aborted on the bus and run again
(after the missing process is back, up to `retries` times) when an agent dies (its liveliness token
disappears: noticed within milliseconds), reports an error (a timeout naming the agent it waited
for) or says nothing within `batch_timeout`; a batch run again keeps its slot (its place in the
schedule), so the agents draw the same moves. Training (learner/world_train.py) runs the core
trainer's schedule (same epochs, image order, initial poses and stages) exactly once per update,
whatever dies; evaluation runs the vectorized evaluator's initial poses, so both compare.
"""
from __future__ import annotations

import logging
import threading
import time
from dataclasses import dataclass
from typing import Callable

import torch

from agents.config import WorldConfig
from agents.swarm_config import SwarmConfig
from bus import keys, wire
from bus.node import BusNode, Pub, Sub
from learner.swarm_stats import BatchResult, Stats

log = logging.getLogger("maic.world")


LEARNER = ("learner", 0)


class WorldError(RuntimeError):
    """The run cannot go on (a process that does not come back, a batch that keeps failing)."""


class LearnerRestarted(Exception):
    """Training: the learner died since the world last heard its version; the batch running is
    aborted, and the schedule goes on from the version the restarted learner resumes at."""


@dataclass
class BatchSpec:
    image_ids: torch.Tensor  # (B,) index of each image in its dataset
    images: torch.Tensor  # (B, C, H, W)
    labels: torch.Tensor  # (B,)
    poses0: torch.Tensor  # (B, R, N, 2)
    policy: str
    mode: str  # "train" or "eval"
    epoch: int = 0
    stage: int = 0
    slot: int = 0  # its place in the schedule: the k-th training batch of the run, or the k-th of an evaluation
    epoch_end: bool = False  # the last training batch of its epoch (the learner checkpoints after it)


class WorldNode(BusNode):
    def __init__(self, agents: int, classes: int, wcfg: WorldConfig, swarm: SwarmConfig, communicate: bool = True,
                 seed: int = 0, serve_hub: bool = False):
        super().__init__(swarm.run, swarm.bus(agents, serve_hub), "world", 0)
        self.n = agents
        self.classes = classes
        self.wcfg = wcfg
        self.swarm = swarm
        self.communicate = communicate
        self.seed = seed
        self.next_batch = 0
        self.version = -1
        self.stats = Stats()
        self.training = False  # in a training run a learner death aborts the batch running (LearnerRestarted)
        self.learner_lives = 0  # learner deaths when the world last heard the live learner's version
        self.on_trained: Callable[[BatchSpec, BatchResult], None] | None = None  # before a training batch's outcome
        self._deaths: dict[tuple[str, int], int] = {}
        self._stopping = False  # after stop, processes leaving is the plan, not news
        self._running = (-1, 0)  # (batch, rows) whose results are awaited: any other result is dropped
        self._status_lock = threading.Lock()

    # ------------------------------------------------------------------------------- the bus

    def __enter__(self) -> "WorldNode":
        run = self.run
        self.open({"episodes": Pub(keys.episodes(run)), "control": Pub(keys.control(run)), "outcome": Pub(keys.outcome(run))},
                  [Sub(keys.agent_results(run), "result", self._on_result, keys.sender_of),
                   Sub(keys.status(run), "status", self._on_status)])
        return self

    def __exit__(self, *exc) -> None:
        self.close()

    def _on_result(self, msg: dict) -> None:
        if not 0 <= msg["sender"] < self.n:
            raise wire.WireError(f"result from agent {msg['sender']} of a {self.n}-agent swarm")
        b, rows = self._running
        if msg["batch"] != b:  # a replay, or a result that came after its batch was given up
            raise wire.WireError(f"result for batch {msg['batch']}, batch {b} is running")
        if not msg["error"] and not self._classes_fit(msg["classes"], rows):
            raise wire.WireError(f"agent {msg['sender']} batch {b}: classes of shape {tuple(msg['classes'].shape)} for {rows} episodes")
        with self._status_lock:
            if self.box.get(("result", b, msg["sender"])) is not None:
                raise wire.WireError(f"a second result of agent {msg['sender']} for batch {b}")
            self.box.put(("result", b, msg["sender"]), msg)

    def _classes_fit(self, c: torch.Tensor, rows: int) -> bool:
        """One class per episode of the batch, each within the dataset's classes."""
        return tuple(c.shape) == (rows,) and (not len(c) or 0 <= int(c.min()) <= int(c.max()) < self.classes)

    def _on_status(self, msg: dict) -> None:
        """Keep the newest status: versions only rise, so an older one is a replay (dropped, counted)."""
        with self._status_lock:
            st = self.box.get(("status",))
            if st is not None and (msg["version"], msg["batch"]) < (st["version"], st["batch"]):
                raise wire.WireError(f"status of version {msg['version']} batch {msg['batch']}, older than "
                                     f"version {st['version']} batch {st['batch']}")
            self.box.put(("status",), msg)

    def _ask_status(self) -> None:
        self.ask(keys.status(self.run), "status", self._on_status, 1.0)

    def on_alive(self, who: tuple[str, int], alive: bool) -> None:
        if who[0] in ("world", "supervisor"):
            return
        name = f"{who[0]} {who[1]}" if who[0] == "agent" else who[0]
        if alive:
            if self._deaths.get(who):
                log.info("%s is back", name)
            self.box.put(("alive",) + who, True)
        else:
            self._deaths[who] = self._deaths.get(who, 0) + 1
            self.box.pop(("alive",) + who)
            if who == LEARNER:  # a restarted learner goes back to its checkpoint's version: its status is not older
                with self._status_lock:
                    self.box.pop(("status",))
            if not self._stopping:
                log.warning("%s died: its liveliness token %s is gone", name, keys.alive(self.run, *who))
            self.box.notify()

    def stop(self, reason: str = "done") -> None:
        """Tell every process the run is over."""
        self._stopping = True
        self.publish("control", batch=-1, command="stop", reason=reason)

    # --------------------------------------------------------------------------- membership

    def members(self, learner: bool = True) -> list[tuple[str, int]]:
        return [("agent", i) for i in range(self.n)] + ([("learner", 0)] if learner else [])

    def wait_members(self, learner: bool = True) -> None:
        """Block until every agent (and the learner) holds a liveliness token; error naming who is missing."""
        need = self.members(learner)

        def ready(items):
            return True if all(("alive",) + m in items for m in need) else None

        def missing() -> str:
            return (f"{_names([m for m in need if not self.is_alive(m)])} not alive after {self.swarm.join_timeout:g} s "
                    f"(no liveliness token under {keys.alive_all(self.run)[:-3]})")

        if self.wait(ready, 0.0):
            return
        log.info("waiting for %s (liveliness tokens under %s)", _names([m for m in need if not self.is_alive(m)]),
                 keys.alive_all(self.run)[:-3])
        self.wait(ready, self.swarm.join_timeout, missing, WorldError)

    def wait_version(self, newer_than: int = -1) -> dict:
        """The learner's status once its weights version is above `newer_than`."""

        def ready(items):
            st = items.get(("status",))
            return st if st is not None and st["version"] > newer_than else None

        deadline = time.monotonic() + self.swarm.join_timeout
        st = self.wait(ready, 0.0)
        while st is None and time.monotonic() < deadline:  # the status may have been published before we joined: ask
            self._ask_status()
            st = self.wait(ready, min(1.0, max(0.0, deadline - time.monotonic())))
        if st is None:
            raise WorldError(f"no weights version above {newer_than} from the learner within {self.swarm.join_timeout:g} s "
                             f"(key {keys.status(self.run)})")
        self.version = st["version"]
        return st

    # ---------------------------------------------------------------------------- batches

    def learner_died(self) -> bool:
        return self.training and self._deaths.get(LEARNER, 0) > self.learner_lives

    def run_batch(self, spec: BatchSpec) -> BatchResult:
        """Run one episode batch to its end, re-running it after a failure once everyone is back
        (LearnerRestarted, training, when the learner died since the world last heard its version)."""
        for attempt in range(self.swarm.retries + 1):
            self.wait_members(learner=True)
            if self.learner_died():
                raise LearnerRestarted()
            b = self.next_batch
            self.next_batch += 1
            self._name_newest_weights(spec)
            out = self._attempt(b, spec)
            if isinstance(out, BatchResult):
                return out
            if out is LearnerRestarted:
                self.fail_batch(b, spec, "the learner died")
                raise LearnerRestarted()
            self.stats.failed += 1
            self.stats.failures.append(f"batch {b}: {out}")
            log.warning("batch %d failed: %s%s", b, out, "; running it again" if attempt < self.swarm.retries else "")
            self.fail_batch(b, spec, out)
        raise WorldError(f"an episode batch failed {self.swarm.retries + 1} times; last: {out}")

    def _name_newest_weights(self, spec: BatchSpec) -> None:
        """A training batch names the learner's newest version up to its slot: an overlapped random walk
        (learner/world_train.py) names slot − 1 while the learner applies it, and an agent restarted since
        can fetch only the newest weights (the learner's queryable), so a run again of that batch must name
        those (the update is the learner's replay either way: the same bits)."""
        st = self.box.get(("status",))
        if spec.mode == "train" and st is not None and self.version < st["version"] <= spec.slot:
            self.version = st["version"]

    def fail_batch(self, b: int, spec: BatchSpec | None, reason: str) -> None:
        """Abort batch b on the bus: the agents drop it, and so does the learner (a failed outcome)."""
        self.publish("control", batch=b, command="abort", reason=reason)
        labels = spec.labels if spec is not None else torch.zeros(0, dtype=torch.long)
        self.publish("outcome", batch=b, ok=False, reason=reason, labels=labels, predicted=torch.zeros(0, dtype=torch.long),
                     agree=False, seconds=0.0)
        self.box.discard(lambda k: k[0] == "result" and k[1] == b)

    def _attempt(self, b: int, spec: BatchSpec) -> BatchResult | str | type[LearnerRestarted]:
        # long because: publish, wait (deaths, errors, results) and fold the N results, in the order the protocol has
        rows = spec.poses0.shape[0] * spec.poses0.shape[1]
        deaths = {m: self._deaths.get(m, 0) for m in self.members()}
        self._running = (b, rows)
        start = time.perf_counter()
        self.publish(
            "episodes", batch=b, slot=spec.slot, epoch_end=spec.epoch_end, epoch=spec.epoch, stage=spec.stage, mode=spec.mode,
            policy=spec.policy,
            version=self.version, seed=self.seed, communicate=self.communicate, window=self.wcfg.window,
            stride=self.wcfg.stride, horizon=self.wcfg.horizon, consensus=self.swarm.consensus, tol=self.swarm.tol,
            max_rounds=self.swarm.max_rounds,
            image_ids=spec.image_ids, images=spec.images, poses0=spec.poses0,
        )

        def ready(items):
            if self.learner_died():  # training: the schedule goes back to the restarted learner's version
                return LearnerRestarted
            for m, count in deaths.items():  # (in an evaluation the learner's death loses nothing)
                if m[0] == "agent" and self._deaths.get(m, 0) > count:
                    return f"agent {m[1]} died during batch {b} (liveliness token {keys.alive(self.run, *m)} gone)"
            got = []
            for i in range(self.n):
                r = items.get(("result", b, i))
                if r is None:
                    continue
                if r["error"]:
                    return f"agent {i} reported: {r['error']}"  # (the classes of the others were checked on arrival)
                got.append(r)
            return got if len(got) == self.n else None

        out = self.wait(ready, self.swarm.batch_timeout)
        seconds = time.perf_counter() - start
        if out is None:
            missing = [i for i in range(self.n) if self.box.get(("result", b, i)) is None]
            return f"no result from agent {', '.join(map(str, missing))} within {self.swarm.batch_timeout:g} s"
        if isinstance(out, str) or out is LearnerRestarted:
            return out
        self.box.discard(lambda k: k[0] == "result" and k[1] == b)
        classes = torch.stack([r["classes"] for r in out])  # (N, rows)
        agree = bool((classes == classes[0]).all())
        voted = classes[0] if agree else torch.mode(classes, dim=0).values
        res = BatchResult(
            batch=b, classes=voted, agree=agree, rounds=max(r["rounds"] for r in out), seconds=seconds,
            steps_seconds=max(r["steps_seconds"] for r in out), exchange_seconds=max(r["exchange_seconds"] for r in out),
            consensus_seconds=max(r["consensus_seconds"] for r in out),
        )
        if not agree:
            log.warning("batch %d: the agents ended with different classes on %d episodes (consensus %s after %d rounds)",
                        b, int((classes != classes[0]).any(0).sum()), "converged" if all(r["converged"] for r in out) else
                        "hit the round cap", res.rounds)
        if spec.mode == "train" and self.on_trained is not None:
            self.on_trained(spec, res)  # (the world's journal: before the learner can apply the batch)
        self.publish("outcome", batch=b, ok=True, reason="", labels=spec.labels, predicted=voted, agree=agree, seconds=seconds)
        self.stats.add(res, rows)
        return res

    # ------------------------------------------------------------------------- evaluation

    def evaluate(self, images: torch.Tensor, labels: torch.Tensor, poses0: torch.Tensor, policy: str,
                 per_batch: int, progress: bool = True) -> tuple[float, torch.Tensor]:
        """Accuracy and class per image, one episode per image, `per_batch` images per batch."""
        predicted = []
        last = time.monotonic()
        for start in range(0, len(images), per_batch):
            end = min(start + per_batch, len(images))
            spec = BatchSpec(torch.arange(start, end), images[start:end], labels[start:end], poses0[start:end, None],
                             policy, "eval", slot=start // per_batch)
            predicted.append(self.run_batch(spec).classes)
            if progress and (time.monotonic() - last > 1.0 or end == len(images)):
                last = time.monotonic()
                done = torch.cat(predicted)
                log.info("eval: %d/%d images, accuracy %.2f%%, %.0f episodes/s", end, len(images),
                         100 * (done == labels[:end]).float().mean().item(), self.stats.summary(self.wcfg.horizon)["episodes_per_s"])
        pred = torch.cat(predicted) if predicted else torch.zeros(0, dtype=torch.long)
        acc = (pred == labels).float().mean().item() if len(pred) else float("nan")
        return acc, pred

    # ------------------------------------------------------------------------ the learner

    def status_of_live_learner(self) -> dict:
        """The status of the learner that holds the token now: asked of its queryable (a dead learner
        answers nothing), since its first publication may have arrived before its token did."""
        self.box.pop(("status",))
        deadline = time.monotonic() + self.swarm.join_timeout
        while time.monotonic() < deadline:
            self._ask_status()
            st = self.wait(lambda items: items.get(("status",)), 1.0)
            if st is not None:
                return st
        raise WorldError(f"the learner came back but answered no status query within {self.swarm.join_timeout:g} s "
                         f"(key {keys.status(self.run)})")

    def sync_learner(self) -> dict:
        """Training: wait for the live learner and take its status as the truth (its version is the
        number of updates it has applied, so the next slot it can apply); deaths before now are seen."""
        while True:
            self.wait_members()
            lives = self._deaths.get(LEARNER, 0)
            st = self.status_of_live_learner()
            if self._deaths.get(LEARNER, 0) == lives:  # (else it died again while answering: ask the next one)
                self.learner_lives = lives
                self.version = st["version"]
                return st


def _names(members: list[tuple[str, int]]) -> str:
    return ", ".join(f"agent {i}" if role == "agent" else role for role, i in members)
