"""The agent process: agent i of the swarm, running the core's step on a whole episode batch.

Per episode batch (docs/WIRE.md has the protocol and every payload):
  1. the world's `episodes` names the batch: images (pixels included), initial poses of every
     agent, the weights version, the policy; agent i takes its rows (B·R episodes, one per row);
  2. the T steps of agents/episode.py (learner/rollout.py's order), this process publishing the
     step-t message and collecting the in-neighbours' (timeout: an error naming the missing agent);
  3. ratio consensus on q_i over the directed graph (agents/consensus.py's RatioConsensusNode),
     with the tolerance and round cap the batch names: one payload per round carries the whole
     batch; every round waits for every in-neighbour;
     the class of each episode is argmax of (max + min)/2 of the max/min consensus, which every
     agent holds bit for bit when the stopping rule fires, so they all end with the same class;
  4. publish the classes to the world and, when training, the trajectory to the learner.
Weights change only between batches: the batch names the version, the agent switches before it.
A batch the world aborts is dropped; a timeout or a batch that does not fit is reported to the
world in the result's `error`. Nothing that arrives on the bus can crash the process.
"""
from __future__ import annotations

import logging
import time
from dataclasses import dataclass
from typing import Any

import torch

from agents.config import ModelConfig
from agents.consensus import RatioConsensusNode, smallest_window
from agents.episode import run_episodes
from agents.graph import Graph
from agents.net import AgentNet
from agents.swarm_config import SwarmConfig
from agents.trace import tracer
from bus import keys, wire
from bus.node import BusNode, Pub, Stop, Sub

log = logging.getLogger("maic.agent")

MAX_STEPS = 10_000  # messages claiming a later step than this are dropped (they would only pile up)


class Aborted(Exception):
    """The world aborted the batch (an agent died, another agent timed out, ...)."""


class BatchError(Exception):
    """This agent cannot finish the batch: a timeout naming the missing agent, or a batch that does not fit."""


@dataclass
class Consensus:
    classes: torch.Tensor  # (G,) long, identical at every agent when converged
    value: torch.Tensor  # (G, M) this agent's ratio estimate of q̄
    rounds: int
    converged: bool
    spread: float


class AgentNode(BusNode):
    def __init__(self, index: int, graph: Graph, swarm: SwarmConfig, threads: int = 1):
        if not 0 <= index < graph.n:
            raise ValueError(f"agent id {index} is outside 0..{graph.n - 1} of graph {graph.source}")
        super().__init__(swarm.run, swarm.bus(), "agent", index, owner=f"agent {index}")
        self.i = index
        self.graph = graph
        self.n = graph.n
        self.swarm = swarm
        self.threads = max(1, threads)
        self.ins = graph.in_neighbours(index)
        self.out_degree = graph.out_degree(index)
        self.mix = graph.local_mix(index)
        self.window = smallest_window(graph)
        self.net: AgentNet | None = None
        self.version: int | None = None
        self.batches = 0
        self._expect: tuple[int, int] | None = None  # (batch, rows) of the batch being run
        self._max_rounds = swarm.max_rounds  # the running batch's round cap (its `episodes` payload says)

    # ------------------------------------------------------------------------------- the bus

    def declare(self, session: Any = None) -> None:
        run, i = self.run, self.i
        subs = [Sub(keys.episodes(run), "episodes", self._on_episodes), Sub(keys.control(run), "control", self._on_control),
                Sub(keys.weights(run), "weights", self._on_weights)]
        for j in self.ins:
            subs += [Sub(keys.agent_msg(run, j), "msg", self._on_msg, j),
                     Sub(keys.agent_consensus(run, j), "consensus", self._on_consensus, j)]
        self.open({"msg": Pub(keys.agent_msg(run, i), express=True), "consensus": Pub(keys.agent_consensus(run, i), express=True),
                   "result": Pub(keys.agent_result(run, i)), "trajectory": Pub(keys.trajectory(run, i)),
                   "trace": Pub(keys.agent_trace(run, i), drop=True)}, subs, session=session)

    def _on_episodes(self, msg: dict) -> None:
        if self._expect is not None and msg["batch"] < self._expect[0]:
            self._expect = None  # batch ids went back: the world restarted
        self.box.put(("episodes",), msg)

    def _on_control(self, msg: dict) -> None:
        if msg["command"] == "stop":
            self.box.put(("stop",), msg["reason"])
        else:
            self.box.put(("abort", msg["batch"]), msg["reason"] or "aborted by the world")

    def _on_weights(self, msg: dict) -> None:
        v = msg["version"]
        self.box.put(("weights", v), msg)
        old = sorted(k[1] for k in self.box.keys() if k[0] == "weights")[:-3]  # keep the 3 newest
        self.box.discard(lambda k: k[0] == "weights" and k[1] in old)

    def _fits(self, batch: int, t: torch.Tensor, width: int | None, what: str) -> bool:
        """Check a per-batch tensor as far as this agent can tell now; False: a stale batch, ignore it.

        Its width is the network's (message size or classes) once weights are loaded; its rows are
        known for the batch being run. Payloads of later batches are kept until that batch starts,
        when `_run_batch` filters them again; payloads of earlier batches (an aborted one) are ignored.
        """
        expect = self._expect
        if expect is not None and batch < expect[0]:
            return False
        if width is not None and t.shape[1] != width:
            raise wire.WireError(f"{what}: {t.shape[1]} columns, the network's is {width}")
        if expect is not None and batch == expect[0] and t.shape[0] != expect[1]:
            raise wire.WireError(f"{what}: {t.shape[0]} rows for a batch of {expect[1]} episodes")
        if not bool(torch.isfinite(t).all()):
            raise wire.WireError(f"{what}: non-finite values")
        return True

    def _on_msg(self, msg: dict) -> None:
        if not 0 <= msg["step"] < MAX_STEPS:
            raise wire.WireError(f"step {msg['step']} out of range")
        width = self.net.cfg.message if self.net is not None else None
        if self._fits(msg["batch"], msg["message"], width, f"message of agent {msg['sender']}"):
            self.box.append(("msg", msg["batch"], msg["step"], msg["sender"]), msg["message"])

    def _on_consensus(self, msg: dict) -> None:
        if not 0 <= msg["round"] <= self._max_rounds + 1:
            raise wire.WireError(f"round {msg['round']} out of range")
        width = self.net.cfg.classes if self.net is not None else None
        what = f"consensus payload of agent {msg['sender']}"
        if not all(tuple(msg[f].shape) == tuple(msg["sigma_y"].shape) for f in ("max", "min")):
            raise wire.WireError(f"{what}: sigma_y, max and min differ in shape")
        if all(self._fits(msg["batch"], msg[f], width, what) for f in ("sigma_y", "max", "min")):
            if not bool(torch.isfinite(msg["sigma_z"]).all()):
                raise wire.WireError(f"{what}: non-finite sigma_z")
            self.box.append(("cons", msg["batch"], msg["sender"], msg["round"]), msg)

    def _query_weights(self) -> None:
        self.ask(keys.weights(self.run), "weights", self._on_weights, self.swarm.weights_timeout)

    # ------------------------------------------------------------------------------ the loop

    def serve(self) -> int:
        """Run batches until the world says stop; 0 on a clean stop."""
        torch.set_num_threads(self.threads)
        try:
            self.declare()
            log.info("agent %d of %d up: in-neighbours %s, out-degree %d, consensus window %d",
                     self.i, self.n, self.ins, self.out_degree, self.window)
            self._query_weights()
            while True:
                ep = self.wait(lambda items: items.pop(("episodes",), None), 3600.0)
                if ep is not None:
                    self._run_batch(ep)
        except Stop as stop:
            log.info("agent %d: stop (%s) after %d batches", self.i, stop, self.batches)
            return 0
        finally:
            self.close()

    def _interrupt(self, items: dict, batch: int) -> None:
        """Inside a batch's waits: the world aborted it or moved on to another batch."""
        reason = items.get(("abort", batch))
        if reason is not None:
            raise Aborted(reason)
        newer = items.get(("episodes",))
        if newer is not None and newer["batch"] != batch:
            raise Aborted(f"the world moved on to batch {newer['batch']}")

    def _in_batch(self, batch: int, ready):
        """`ready` for a wait inside batch `batch`: aborts first."""

        def check(items):
            self._interrupt(items, batch)
            return ready(items)

        return check

    def _run_batch(self, ep: dict) -> None:
        b = ep["batch"]
        self.box.discard(lambda k: k[0] in ("msg", "cons", "abort") and k[1] != b)
        try:
            self._switch_weights(ep["version"], b)
            self._check_episodes(ep)
            self._wait_receivers(ep)
            rows = ep["poses0"].shape[0] * ep["poses0"].shape[1]
            self._expect, self._max_rounds = (b, rows), ep["max_rounds"]
            t0 = time.perf_counter()
            traj = run_episodes(self.net, ep, self.i, self.mix, len(self.ins),
                                lambda t, m: self.publish("msg", batch=b, step=t, message=m),
                                lambda t: self._inbox(b, t, rows, self.net.cfg.message), ep["mode"] == "train",
                                tracer(self.net, ep, self.ins, self.swarm.trace, self.publish) if self._watched(b) else None)
            t1 = time.perf_counter()
            cons = self.agree(b, traj.q, ep["tol"], ep["max_rounds"])
            t2 = time.perf_counter()
        except Aborted as exc:
            log.info("agent %d: batch %d aborted: %s", self.i, b, exc)
            return
        except (BatchError, wire.WireError) as exc:
            log.error("agent %d: batch %d failed: %s", self.i, b, exc)
            self.publish("result", batch=b, version=self.version if self.version is not None else -1, error=str(exc),
                         classes=torch.zeros(0, dtype=torch.long), rounds=0, converged=False, spread=float("inf"),
                         steps_seconds=0.0, exchange_seconds=0.0, consensus_seconds=0.0)
            return
        self.publish("result", batch=b, version=self.version, error="", classes=cons.classes, rounds=cons.rounds,
                     converged=cons.converged, spread=cons.spread, steps_seconds=t1 - t0,
                     exchange_seconds=traj.exchange_seconds, consensus_seconds=t2 - t1)
        if ep["mode"] == "train":
            self.publish("trajectory", batch=b, version=self.version, policy=ep["policy"], poses=traj.poses,
                         actions=traj.actions, log_prob=traj.log_prob, q=traj.q)
        self.batches += 1

    def _watched(self, batch: int) -> bool:
        """Trace batch `batch`: tracing is on, it is one in `trace_every` (by id: every agent traces the
        same batches), and someone (maic watch, any subscriber) listens on this agent's trace key."""
        if self.swarm.trace <= 0 or batch % self.swarm.trace_every:
            return False
        try:
            return bool(self.pubs["trace"].matching_status.matching)
        except Exception:  # a Zenoh without matching status: trace anyway (DROP keeps it harmless)
            return True

    def _wait_receivers(self, ep: dict) -> None:
        """Wait until every process this batch sends to is visible (its token came after its subscribers)."""
        need = [("agent", j) for j in self.graph.out_neighbours(self.i)] + [("world", 0)]
        if ep["mode"] == "train":
            need.append(("learner", 0))

        def gone() -> str:
            names = [f"{r} {j}" for r, j in need if not self.is_alive((r, j))]
            return (f"agent {self.i}: batch {ep['batch']}: {', '.join(names)} not alive "
                    f"(no liveliness token under {keys.alive_all(self.run)[:-3]})")

        self.wait(self._in_batch(ep["batch"], lambda items: True if all(("alive",) + w in items for w in need) else None),
                  self.swarm.step_timeout, gone, BatchError)

    # --------------------------------------------------------------------------- the weights

    def _switch_weights(self, version: int, batch: int) -> None:
        """Load weights `version` (or a newer one if that was superseded) before the batch starts."""
        if self.version == version and self.net is not None:
            return

        def ready(items):
            have = [k[1] for k in items if k[0] == "weights" and k[1] >= version]
            return items[("weights", version if version in have else max(have))] if have else None

        def seen() -> str:
            got = sorted(k[1] for k in self.box.keys() if k[0] == "weights")
            return (f"no weights version {version} from the learner within {self.swarm.weights_timeout:g} s "
                    f"(key {keys.weights(self.run)}; versions seen: {got or 'none'})")

        msg = self.wait(self._in_batch(batch, ready), 0.0)
        if msg is None:
            self._query_weights()
            msg = self.wait(self._in_batch(batch, ready), self.swarm.weights_timeout, seen, BatchError)
        try:
            cfg = ModelConfig.from_dict(msg["model_config"])
            net = self.net if self.net is not None and self.net.cfg == cfg else AgentNet(cfg)
            net.load_state_dict(msg["tensors"])
        except Exception as exc:
            self.box.pop(("weights", msg["version"]))
            self.drops.drop("weights", f"version {msg['version']} does not load: {exc}")
            raise BatchError(f"weights version {msg['version']} do not fit the network: {exc}") from None
        net.eval()
        first = self.version is None
        self.net, self.version = net, msg["version"]
        (log.info if first else log.debug)("agent %d: weights version %d", self.i, self.version)

    def _check_episodes(self, ep: dict) -> None:
        cfg = self.net.cfg
        images, poses0, ids = ep["images"], ep["poses0"], ep["image_ids"]
        B = images.shape[0]
        if tuple(images.shape[1:]) != (cfg.channels, cfg.image_height, cfg.image_width):
            raise BatchError(f"images of shape {tuple(images.shape[1:])}, the network takes "
                             f"{(cfg.channels, cfg.image_height, cfg.image_width)}")
        if poses0.shape[0] != B or poses0.shape[2] != self.n or poses0.shape[3] != 2 or tuple(ids.shape) != (B,):
            raise BatchError(f"poses0 {tuple(poses0.shape)} / image_ids {tuple(ids.shape)} do not fit {B} images of {self.n} agents")
        if ep["window"] != cfg.window or ep["horizon"] < 1:
            raise BatchError(f"window {ep['window']} (the network's is {cfg.window}), horizon {ep['horizon']}")
        H, W, f = cfg.image_height, cfg.image_width, cfg.window
        if bool((poses0 < 0).any()) or bool((poses0[..., 0] > H - f).any()) or bool((poses0[..., 1] > W - f).any()):
            raise BatchError("initial poses outside the image")

    def _inbox(self, b: int, t: int, rows: int, n_m: int) -> torch.Tensor:
        """The in-neighbours' step-t messages stacked in in_neighbours order: (G, K, n_m)."""
        want = [("msg", b, t, j) for j in self.ins]

        def fits(m: torch.Tensor) -> bool:  # values were checked on arrival; rows only if it came before the batch
            return tuple(m.shape) == (rows, n_m)

        def ready(items):
            for k in want:
                if k in items and not isinstance(items[k], torch.Tensor):  # candidates: keep the first that fits
                    good = next((m for m in items[k] if fits(m)), None)
                    for m in items[k]:
                        if m is not good:
                            self.drops.drop("msg", f"agent {k[3]} batch {b} step {t}: shape {tuple(m.shape)}, "
                                                   f"expected {(rows, n_m)}")
                    if good is None:
                        del items[k]
                    else:
                        items[k] = good
            if all(k in items for k in want):
                return [items.pop(k) for k in want]
            return None

        def missing() -> str:
            gone = [k[3] for k in want if self.box.get(k) is None]
            return (f"agent {self.i}: batch {b} step {t}: no message from agent {', '.join(map(str, gone))} "
                    f"within {self.swarm.step_timeout:g} s (key {keys.agent_msg(self.run, gone[0])})")

        return torch.stack(self.wait(self._in_batch(b, ready), self.swarm.step_timeout, missing, BatchError), dim=1)

    # ------------------------------------------------------------------------- consensus

    def agree(self, b: int, q: torch.Tensor, tol: float, max_rounds: int) -> Consensus:
        """Ratio consensus on q (G, M) with the in-neighbours; every round waits for all of them."""
        node = RatioConsensusNode(self.i, q.double(), self.out_degree, self.ins, tol=tol, window=self.window,
                                  max_rounds=max_rounds, robust=self.swarm.robust, n=self.n)
        shape = tuple(q.shape)
        while not node.done:
            p = node.outgoing()
            self.publish("consensus", batch=b, round=p["round"], sigma_y=p["sigma_y"], sigma_z=p["sigma_z"],
                         max=p["max"], min=p["min"], complete=p["complete"], done=p["done"],
                         converged=p["converged"], spread=p["spread"])
            self._collect_round(node, b, shape)
            node.advance()
        final = node.outgoing()
        mid = (final["max"] + final["min"]) / 2
        return Consensus(mid.argmax(dim=-1), node.value, node.rounds, node.converged, float(node.spread))

    def _collect_round(self, node: RatioConsensusNode, b: int, shape: tuple[int, ...]) -> None:
        k = node.rounds

        def ready(items):
            for j in node.missing():
                for p in items.pop(("cons", b, j, k), ()):
                    if tuple(p["sigma_y"].shape) != shape:  # values and the other shapes were checked on arrival
                        self.drops.drop("consensus", f"agent {j} batch {b} round {k}: shapes or values do not fit {shape}")
                        continue
                    node.receive(j, {f: p[f].double() if isinstance(p[f], torch.Tensor) else p[f] for f in
                                     ("round", "sigma_y", "sigma_z", "max", "min", "complete", "done", "converged", "spread")})
                    break
            return True if not node.missing() else None

        def missing() -> str:
            gone = node.missing()
            return (f"agent {self.i}: batch {b} consensus round {k}: nothing from agent "
                    f"{', '.join(map(str, gone))} within {self.swarm.step_timeout:g} s "
                    f"(key {keys.agent_consensus(self.run, gone[0])})")

        self.wait(self._in_batch(b, ready), self.swarm.step_timeout, missing, BatchError)
