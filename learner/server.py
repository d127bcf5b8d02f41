"""The learner process: joins the agents' trajectories, replays them, updates, broadcasts weights.

Per training batch b it needs three things from the bus: the world's `episodes` (images, initial
poses, stage), every agent's `trajectory` (actions, log-probs, q_i, weights version) and the
world's `outcome` (labels; a failed batch is dropped). It then replays the batch through the
same batched network (learner/replay.py), steps the core trainer's optimizer (Adam over the
stage's modules, learner/train.make_optimizer), and publishes weights version v+1 and a status
that acknowledges b and reports the replay check (recorded vs replayed log-probs, staleness).

Exactly once, in order: the weights version is the number of updates applied, and the batch of
slot s (its place in the schedule, which the `episodes` payload names) is applied only at version s;
a batch of an applied slot is a replay, dropped and counted, and one whose parts never all arrive is
given up (the status says so, the version stays, and the world runs that slot again). The learner
checkpoints (learner/checkpoint.py, the core's format, so `maic eval` reads it; fsynced, the
previous one kept) every `checkpoint_every` updates and after each epoch's last batch, before
publishing; a restarted learner resumes at its checkpoint's version, and the world re-runs the
batches after it (learner/world_train.py). Weights and status are also queryables, so a process
that (re)joins asks for them instead of waiting for the next update. In evaluation it only serves
a checkpoint's weights.
"""
from __future__ import annotations

import logging
import os
import time
from pathlib import Path
from typing import Any

import torch

from agents.config import ModelConfig, WorldConfig
from agents.graph import Graph
from agents.net import AgentNet
from agents.payloads import check_episodes, trajectory_fits
from agents.swarm_config import SwarmConfig
from bus import keys, wire
from bus.node import BusNode, Pub, Stop, Sub
from learner import checkpoint, metrics, replay
from learner.ahead import Ahead
from learner.config import TrainConfig
from learner.loss import accuracy
from learner.schedule import stage_of
from learner.tensorboard import open_writer
from learner.train import make_optimizer, set_learning_rate

log = logging.getLogger("maic.learner")

UPDATES = "learner_updates.jsonl"  # one row per update: batch, version, loss, reward, gaps, staleness
PARTS = ("ep", "traj", "took", "ok")  # mailbox keys (kind, batch, ...) of one batch's parts
INCOMPLETE_GRACE = 5.0  # seconds a batch the world finished may stay incomplete here before it is skipped


class LearnerNode(BusNode):
    def __init__(self, cfg: TrainConfig, swarm: SwarmConfig, graph: Graph, net: AgentNet, version: int = 0,
                 train: bool = True, out: str | Path = "", last_batch: int = -1, optimizer_state: dict | None = None,
                 stage: int | None = None, note: str = ""):
        super().__init__(swarm.run, swarm.bus(graph.n), "learner", 0)
        self.cfg, self.swarm, self.graph, self.n, self.mix = cfg, swarm, graph, graph.n, graph.mix_matrix()
        self.net, self.version, self.training, self.out, self.last_batch = net, version, train, Path(out or cfg.out), last_batch
        self.stage = stage if stage is not None else stage_of(cfg, 0)
        self.epoch = self.updates = 0
        self.opt = make_optimizer(net, self.stage, cfg) if train else None
        if optimizer_state is not None and self.opt is not None:
            self.opt.load_state_dict(optimizer_state)
        self._last: dict[str, Any] = {"loss": 0.0, "reward": 0.0, "logprob_gap": 0.0, "q_gap": 0.0, "staleness": 0}
        # the epoch's train accuracy from the replays, summed as learner/train.py sums it: (epoch, Σ accuracy·B, Σ B)
        self.train_sums: tuple[int, float, int] = (-1, 0.0, 0)
        self._note = note
        self.check = replay.ReplayCheck()
        self._weights_bytes = self._status_bytes = b""
        self._floor = -1  # the last batch applied or given up by this process: older payloads are replays
        self._stale: set[int] = set()  # batches whose episodes came for an applied slot: their other parts are replays too
        self._saved = version  # the version of the newest checkpoint on disk
        self.ahead = Ahead()  # an on-policy batch's forward pass, run while its agents run it (learner/ahead.py)
        self.tb = open_writer(train and cfg.tensorboard, self.out)  # --tensorboard: each update's row, as scalars

    # ----------------------------------------------------------------------------- building

    @classmethod
    def fresh(cls, cfg: TrainConfig, swarm: SwarmConfig, graph: Graph, channels: int, height: int, width: int,
              classes: int) -> "LearnerNode":
        """The network `learner.train.prepare` would build for cfg (same seed, same initial weights)."""
        torch.manual_seed(cfg.seed)
        net = AgentNet(cfg.model_config(channels, height, width, classes))
        for stale in (UPDATES, checkpoint.previous("last.pt").name):  # another run's: never a fallback of this one
            (Path(cfg.out) / stale).unlink(missing_ok=True)
        return cls(cfg, swarm, graph, net, version=0, train=True, note="fresh weights")

    @classmethod
    def resume(cls, path: Path, cfg: TrainConfig, swarm: SwarmConfig, graph: Graph) -> "LearnerNode":
        """Continue from the newest checkpoint at `path` that loads (else the previous one), at its version:
        the updates after it are lost here, and the world runs their batches again."""
        path, data, why = checkpoint.load_swarm_run(path, cfg.to_dict())
        if why:
            log.warning("learner: %s", why)
        net = AgentNet(ModelConfig.from_dict(data["model_config"]))
        net.load_state_dict(data["model"])
        saved = int(data.get("weights_version", 0))
        info = data["swarm"]
        node = cls(cfg, swarm, graph, net, version=saved, train=True, out=path.parent,
                   last_batch=int(info.get("batch", -1)), optimizer_state=data.get("optimizer"),
                   stage=int(data.get("stage", stage_of(cfg, 0))),
                   note=f"resumed from {path} at version {saved} ({saved} updates applied)")
        node.epoch = int(info.get("epoch_index", 0))
        if "train_sums" in info:
            e, c, n = info["train_sums"]
            node.train_sums = (int(e), float(c), int(n))
        node.updates = int(info.get("updates", 0))
        node._last.update({k: data["metrics"][k] for k in node._last if k in data.get("metrics", {})})
        if "torch_rng" in data:  # (nothing here draws, but the checkpoint then holds what an undisturbed run's does)
            torch.set_rng_state(data["torch_rng"])
        metrics.truncate(path.parent / UPDATES, saved, key="version")  # the updates after the checkpoint are lost
        return node

    @classmethod
    def serving(cls, path: Path, swarm: SwarmConfig, graph: Graph) -> "LearnerNode":
        """Evaluation: serve a checkpoint's weights under its weights version, never update."""
        net, data = checkpoint.load_model(path)
        cfg = TrainConfig.from_dict(data["config"])
        return cls(cfg, swarm, graph, net, version=int(data.get("weights_version", 0)), train=False,
                   note=f"serving {path}")

    # ------------------------------------------------------------------------------- the bus

    def _open(self) -> None:
        run = self.run
        subs = [Sub(keys.control(run), "control", self._on_control)]
        if self.training:
            subs += [Sub(keys.episodes(run), "episodes", self._on_episodes),
                     Sub(keys.trajectories(run), "trajectory", self._on_trajectory, keys.sender_of),
                     Sub(keys.outcome(run), "outcome", self._on_outcome)]
        self.open({"weights": Pub(keys.weights(run)), "status": Pub(keys.status(run))}, subs,
                  {keys.weights(run): self._on_query_weights, keys.status(run): self._on_query_status}, alive_history=False)

    def _on_control(self, msg: dict) -> None:
        if msg["command"] == "stop":
            self.box.put(("stop",), msg["reason"])

    def _not_old(self, msg: dict, what: str) -> None:
        """Batches this learner applied or gave up are over: a payload of one is a replay (dropped, counted);
        so are the parts of a batch whose episodes came for a slot already applied (even before a restart).
        Batch ids rise across the world's restarts too (learner/journal.py), so the marks hold."""
        if msg["batch"] <= self._floor:
            raise wire.WireError(f"{what} of batch {msg['batch']}: batch {self._floor} is already applied here")
        if msg["batch"] in self._stale:
            raise wire.WireError(f"{what} of batch {msg['batch']}: its slot is already applied here")

    def _on_episodes(self, msg: dict) -> None:
        if msg["mode"] == "train":
            self._not_old(msg, "episodes")
            if msg["slot"] < self.version:  # the version is the count of updates applied: slots 0..version−1
                if len(self._stale) > 4096:
                    self._stale.clear()
                self._stale.add(msg["batch"])
                raise wire.WireError(f"episodes of batch {msg['batch']}: slot {msg['slot']} is already applied here "
                                     f"(version {self.version})")
            check_episodes(msg, self.n, self.net.cfg)
            if self.box.get(("ep", msg["batch"])) is not None:
                raise wire.WireError(f"episodes of batch {msg['batch']} again")
            self.box.put(("ep", msg["batch"]), msg, replace=False)

    def _on_trajectory(self, msg: dict) -> None:
        if not 0 <= msg["sender"] < self.n:
            raise wire.WireError(f"trajectory from agent {msg['sender']} of a {self.n}-agent swarm")
        self._not_old(msg, "trajectory")
        if self.box.get(("took", msg["batch"], msg["sender"])) is not None:  # _pick took one already
            raise wire.WireError(f"a trajectory of agent {msg['sender']} for batch {msg['batch']} after one was taken")
        if self.box.append(("traj", msg["batch"], msg["sender"]), msg):  # candidates: the first that fits is taken
            raise wire.WireError(f"more than 16 trajectories of agent {msg['sender']} for batch {msg['batch']}")

    def _on_outcome(self, msg: dict) -> None:
        self._not_old(msg, "outcome")
        if msg["ok"]:
            self.box.put(("ok", msg["batch"]), (msg, time.monotonic()))
        else:
            b = msg["batch"]
            self.box.discard(lambda k: k[0] in PARTS and k[1] == b)

    def on_alive(self, who: tuple[str, int], alive: bool) -> None:
        if who == ("world", 0) and not alive:  # a restarted world runs again whatever was in flight
            self.box.discard(lambda k: k[0] in PARTS)
        if who[0] != "agent" or alive or self.box.get(("stop",)):
            return
        # the world fails the running batch (its outcome says so) and this learner drops that batch's parts then
        log.warning("learner: agent %d died (its liveliness token is gone)", who[1])

    def _on_query_weights(self, query) -> None:
        if not self._weights_bytes:  # (asked before the first broadcast: the asker asks again)
            return
        try:
            query.reply(keys.weights(self.run), self._weights_bytes)
        except Exception as exc:  # a query that went away: nothing to do
            log.debug("weights query: %s", exc)

    def _on_query_status(self, query) -> None:
        if not self._status_bytes:
            return
        try:
            query.reply(keys.status(self.run), self._status_bytes)
        except Exception as exc:
            log.debug("status query: %s", exc)

    def _broadcast(self, note: str = "") -> None:
        tensors = {k: v.detach().clone() for k, v in self.net.state_dict().items()}
        self._weights_bytes = wire.encode("weights", self.run, 0, version=self.version, batch=self.last_batch,
                                          model_config=self.net.cfg.to_dict(), tensors=tensors)
        e, correct, seen = self.train_sums
        self._status_bytes = wire.encode("status", self.run, 0, version=self.version, batch=self.last_batch,
                                         epoch=self.epoch, stage=self.stage, updates=self.updates, note=note,
                                         train_epoch=e, train_correct=correct, train_seen=seen, **self._last)
        self.pubs["weights"].put(self._weights_bytes)
        self.pubs["status"].put(self._status_bytes)

    # ------------------------------------------------------------------------------ the loop

    def serve(self) -> int:
        torch.set_num_threads(max(1, self.cfg.threads))
        try:
            self._open()
            log.info("learner up: %s; weights version %d", self._note, self.version)
            self._broadcast(self._note)
            while True:
                job = self._next_batch()
                if job is not None:
                    self._update(*job)
        except Stop as stop:
            log.info("learner: stop (%s) after %d updates; weights version %d", stop, self.updates, self.version)
            if self.training:
                log.info("learner: %s%s", self.check.summary(self.updates), self.ahead.summary())
            if self.training and self.updates and self._saved != self.version:
                path = self.save(final=True)
                log.info("learner: checkpoint %s", path)
            elif self.training and self.updates:
                log.info("learner: checkpoint %s (version %d)", self.out / "last.pt", self._saved)
            return 0
        finally:
            self.ahead.close()
            self.tb.close()
            self.close()

    def _next_batch(self) -> tuple[int, dict, list[dict], dict] | None:
        """The batch of the next slot (the one at this version) that the world finished and whose episodes
        and N trajectories are all here, taken out of the mailbox whole: (batch, episodes, parts, outcome).
        A finished batch of an applied slot is dropped; one still incomplete INCOMPLETE_GRACE s after
        its outcome is given up (the world runs its slot again)."""

        def ready(items):
            for b in sorted(k[1] for k in items if k[0] == "ok"):
                ep = items.get(("ep", b))
                if ep is not None and ep["slot"] < self.version:
                    return ("old", b)
                if ep is not None and ep["slot"] > self.version:
                    continue  # later in the schedule: its turn comes
                if ep is not None and all(self._pick(items, b, i) for i in range(self.n)):
                    return ("apply", b, items.pop(("ep", b)), [items.pop(("took", b, i)) for i in range(self.n)],
                            items.pop(("ok", b))[0])
                if time.monotonic() - items[("ok", b)][1] > INCOMPLETE_GRACE:
                    return ("give up", b)
            for key in items:  # nothing to apply yet: run the next on-policy batch ahead, while its agents run it
                if key[0] == "ep" and self.ahead.wants(key[1], items[key], self.version, self.stage):
                    return ("ahead", key[1], items[key])
            return None

        job = self.wait(ready, 1.0)
        if job is None:
            return None
        if job[0] == "ahead":
            self.net.train()
            self.ahead.start(job[1], self.version, self.net, job[2], self.mix, self._world_config(job[2]), self.n)
            return None
        if job[0] == "old":
            self._discard(job[1], "its slot is already applied")
            return None
        if job[0] == "give up":
            self._give_up(job[1])
            return None
        return job[1:]

    def _world_config(self, ep: dict) -> WorldConfig:
        """The world of an `episodes` payload: its window, stride and horizon; the run's layout."""
        return WorldConfig(window=ep["window"], stride=ep["stride"], horizon=ep["horizon"], layout=self.cfg.layout)

    def _pick(self, items: dict, b: int, i: int) -> bool:
        """Agent i's trajectory of batch b: the first candidate ("traj", a list) that fits the batch, kept
        under ("took", b, i); the other candidates are dropped (counted)."""
        if ("took", b, i) in items:
            return True
        parts = items.pop(("traj", b, i), [])
        ep = items[("ep", b)]
        why = [trajectory_fits(p, ep, self.net.cfg) for p in parts]  # '' where it fits
        good = next((p for p, w in zip(parts, why) if not w), None)
        for p, w in zip(parts, why):
            if p is not good:
                self.drops.drop("trajectory", f"agent {i} batch {b}: {w or 'a second candidate'}")
        if good is None:
            return False
        items[("took", b, i)] = good
        return True

    def _discard(self, b: int, why: str) -> None:
        """Drop every part of batch b (trajectories counted), and mark b over."""
        for key, late in self.box.take(lambda k: k[0] in PARTS and k[1] == b):
            for _ in late if key[0] == "traj" else [late] if key[0] == "took" else ():
                self.drops.drop("trajectory", f"agent {key[2]} batch {b}: {why}")
        self._floor = max(self._floor, b)
        self.ahead.drop(b)

    def _give_up(self, b: int, why: str = "") -> None:
        """Batch b cannot be applied: its parts go, the version stays, the status names b (the world
        then runs this slot again)."""
        if not why:
            missing = ["episodes"] if self.box.get(("ep", b)) is None else []
            missing += [f"agent {i}'s trajectory" for i in range(self.n)
                        if self.box.get(("took", b, i)) is None and self.box.get(("traj", b, i)) is None]
            why = f"{', '.join(missing)} never arrived"
        note = f"batch {b} given up ({why}): slot {self.version} must run again"
        log.warning("learner: %s", note)
        self._discard(b, "given up")
        self.last_batch = max(self.last_batch, b)
        self._broadcast(note)

    def _update(self, b: int, ep: dict, parts: list[dict], outcome: dict) -> None:
        # long because: join, check, replay, step, record and checkpoint one batch, in the order that keeps it exactly once
        for key, late in self.box.take(lambda k: k[0] in PARTS and k[1] <= b):  # older batches, late copies of b
            for _ in late if key[0] == "traj" else ():
                self.drops.drop("trajectory", f"agent {key[2]} batch {key[1]}: after the batch was applied")
        self._floor = max(self._floor, b)
        try:
            traj = replay.join(b, ep["image_ids"], ep["images"], outcome["labels"], ep["poses0"], parts,
                               [p["version"] for p in parts], ep["policy"])
            if int(traj.labels.min()) < 0 or int(traj.labels.max()) >= self.net.cfg.classes:
                raise ValueError(f"batch {b}: labels outside 0..{self.net.cfg.classes - 1}")
            if self.swarm.staleness == 0 and ep["policy"] != "uniform" and max(p["version"] for p in parts) != self.version:
                raise ValueError(f"batch {b} ran on version {max(p['version'] for p in parts)}, not {self.version} "
                                 "(on-policy: a batch runs on the version it names, its slot)")
        except (ValueError, RuntimeError) as exc:
            self.drops.drop("trajectory", str(exc))
            self._give_up(b, str(exc))
            return
        self.epoch = ep["epoch"]
        if ep["stage"] != self.stage:
            self.stage = ep["stage"]
            self.opt = make_optimizer(self.net, self.stage, self.cfg)
            log.info("learner: stage %d", self.stage)
        set_learning_rate(self.opt, self.cfg, ep["epoch"])
        wcfg = self._world_config(ep)
        self.net.train()
        early = self.ahead.take(b, self.version)
        rep = replay.replay(self.net, traj, self.mix, wcfg, self.cfg.reward, self.cfg.baseline, ep["communicate"], early)
        self.ahead.hits += early is not None and rep.out is early
        self.opt.zero_grad(set_to_none=True)
        rep.loss.backward()
        self.opt.step()
        g = replay.gaps(traj, rep)
        e, correct, seen = self.train_sums if self.train_sums[0] == ep["epoch"] else (ep["epoch"], 0.0, 0)
        B = len(traj.labels)  # the epoch's train accuracy, summed in the trainer's order and float64 (learner/train.py)
        self.train_sums = (e, correct + accuracy(rep.out.q_bar, traj.labels) * B, seen + B)
        staleness = self.version - traj.version
        self.check.add(staleness, g)
        self.version += 1
        self.updates += 1
        self.last_batch = b
        self._last = {"loss": float(rep.loss.detach()), "reward": float(rep.reward.detach().mean()),
                      "logprob_gap": g["logprob_gap"], "q_gap": g["q_gap"], "staleness": staleness}
        metrics.append(self.out / UPDATES, {"batch": b, "slot": ep["slot"], "version": self.version, **self._last})
        self.tb.scalars("learner", {"batch": b, **self._last}, self.version)
        note = ""
        if g["pose_mismatches"]:
            note = f"batch {b}: {g['pose_mismatches']} replayed poses differ from the recorded ones"
            log.warning("learner: %s", note)
        elif staleness:  # expected with --staleness > 0: in the status, not worth a note
            log.debug("learner: batch %d ran on version %d, %d behind (importance ratio %.3f)", b, traj.version, staleness,
                      g["importance_ratio"])
        if ep["epoch_end"] or self.version % max(1, self.swarm.checkpoint_every) == 0:
            self.save(epoch_file=ep["epoch_end"])  # on disk before anyone hears of the version
        self._broadcast(note)

    # --------------------------------------------------------------------------- checkpoints

    def payload(self) -> dict[str, Any]:
        """The core trainer's checkpoint (so `maic eval` reads it) plus the swarm's bookkeeping."""
        return checkpoint.payload(self.cfg, self.net, self.opt, self.epoch, dict(self._last), stage=self.stage,
                                  version=self.version, swarm={"batch": self.last_batch, "updates": self.updates,
                                                               "epoch_index": self.epoch, "train_sums": list(self.train_sums),
                                                               "checkpoint_every": max(1, self.swarm.checkpoint_every)})

    def save(self, epoch_file: bool = False, final: bool = False) -> Path:
        """last.pt (the previous one kept as last.prev.pt), and with `epoch_file` or `final` the epoch's
        file; fsynced, and the update log with them, before the version is published."""
        payload = self.payload()
        if epoch_file or final:
            checkpoint.save(self.out / f"epoch{self.epoch + 1:03d}.pt", payload)
        updates = self.out / UPDATES
        if updates.is_file():
            with open(updates, "rb+") as fh:
                os.fsync(fh.fileno())
        path = checkpoint.save(self.out / "last.pt", payload, keep_previous=True)
        self._saved = self.version
        return path

