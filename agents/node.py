"""The agent process: agent i of the swarm, running the core's step on a whole episode batch.

Per episode batch (docs/WIRE.md has the protocol and every payload):
  1. the world's `episodes` names the batch: images (pixels included), initial poses of every
     agent, the weights version, the policy; agent i takes its rows (B·R episodes, one per row);
  2. the T steps of agents/episode.py (learner/rollout.py's order), this process publishing the
     step-t message and collecting the in-neighbours' (timeout: an error naming the missing agent);
  3. ratio consensus on q_i over the directed graph (agents/consensus.py's RatioConsensusNode),
     with the tolerance and round cap the batch names: one payload per round carries the whole
     batch; every round waits for every in-neighbour (over lossy links, at most --msg-wait): the
     consensus driver of agents/agreement.py, which this node owns and serves as its port; the class of each episode is argmax of (max + min)/2 of the max/min
     consensus, which every agent holds bit for bit when the stopping rule fires;
  4. publish the classes to the world and, when training, the trajectory to the learner.
Weights change only between batches: the batch names the version, the agent switches before it
(exactly that version at --staleness 0; the weights of a learner that died are forgotten, since a
restarted learner goes back to its checkpoint's version and makes those versions again).
A batch the world aborts is dropped; a timeout or a batch that does not fit is reported to the
world in the result's `error`. Nothing that arrives on the bus can crash the process, and a
payload is checked whole on arrival (agents/payloads.py), so a malformed one, or one of an older
batch, step or round than the one running, is dropped and counted before it can displace anything.
"""
from __future__ import annotations

import logging
import threading
import time
from typing import Any

import torch

from agents.agreement import WIRE_KINDS, Agreement, BatchError, Consensus
from agents.config import ModelConfig
from agents.consensus import smallest_window
from agents.episode import run_episodes
from agents.graph import Graph
from agents.net import AgentNet
from agents.payloads import MAX_HORIZON, WeightsCheck, check_episodes, fits_network
from agents.swarm_config import SwarmConfig
from agents.trace import traced_rows, tracer
from bus import keys, wire
from bus.node import BusNode, Pub, Stop, Sub

log = logging.getLogger("maic.agent")

class Aborted(Exception):
    """The world aborted the batch (an agent died, another agent timed out, ...)."""


__all__ = ["AgentNode", "Aborted", "BatchError", "Consensus"]


class AgentNode(BusNode):
    def __init__(self, index: int, graph: Graph, swarm: SwarmConfig, threads: int = 1):
        if not 0 <= index < graph.n:
            raise ValueError(f"agent id {index} is outside 0..{graph.n - 1} of graph {graph.source}")
        super().__init__(swarm.run, swarm.bus(graph.n), "agent", index, owner=f"agent {index}", faults=swarm.fault_spec())
        self.i = index
        self.graph = graph
        self.n = graph.n
        self.swarm = swarm
        self.threads = max(1, threads)
        self.ins = graph.in_neighbours(index)
        self.out_degree = graph.out_degree(index)
        self.mix = graph.local_mix(index)
        self.window = smallest_window(graph)
        self.agreement = Agreement(self, self.ins, graph.out_neighbours(index), self.out_degree, self.n, self.window,
                                   swarm.robust, swarm.step_timeout, swarm.msg_wait, swarm.round_wait, swarm.max_rounds)
        self.net: AgentNet | None = None
        self.version: int | None = None
        self.batches = 0
        self._expect: tuple[int, int] | None = None  # (batch, rows) of the batch being run
        self._lock = threading.Lock()
        self._high = -1  # the highest batch id taken into the mailbox: anything not above it is old (or replayed)
        self._newest_weights = -1
        self._weights_gone = False  # the learner died: the weights loaded are of versions it will make again
        self._check_weights = WeightsCheck()
        self.consumed = -1  # the last step of the running batch whose messages were taken
        self.heard: dict[int, float] = {}  # when each in-neighbour was last heard from in this batch
        self.lost_msgs = 0  # in-neighbours' step messages given up on after --msg-wait
        self._last_msg: dict[int, torch.Tensor] = {}

    # ------------------------------------------------------------------------------- the bus

    def declare(self, session: Any = None) -> None:
        run, i = self.run, self.i
        subs = [Sub(keys.episodes(run), "episodes", self._on_episodes), Sub(keys.control(run), "control", self._on_control),
                Sub(keys.weights(run), "weights", self._on_weights)]
        subs += [Sub(keys.agent_msg(run, j), "msg", self._on_msg, j) for j in self.ins]
        subs += [Sub(keys.agent_consensus(run, j), WIRE_KINDS, self.agreement.on_payload, j) for j in self.agreement.listens_to()]
        self.open({"msg": Pub(keys.agent_msg(run, i), express=True), "consensus": Pub(keys.agent_consensus(run, i), express=True),
                   "records": Pub(keys.agent_consensus(run, i), express=True),
                   "result": Pub(keys.agent_result(run, i)), "trajectory": Pub(keys.trajectory(run, i)),
                   "trace": Pub(keys.agent_trace(run, i), drop=True, express=True),
                   "rounds": Pub(keys.agent_rounds(run, i), drop=True, express=True)}, subs, session=session)

    def _on_episodes(self, msg: dict) -> None:
        check_episodes(msg, self.n, self.net.cfg if self.net is not None else None)
        with self._lock:
            if msg["batch"] <= self._high:
                raise wire.WireError(f"batch {msg['batch']} is not newer than batch {self._high} (a replay?)")
            self._high = msg["batch"]
            self.box.put(("episodes",), msg)

    def on_alive(self, who: tuple[str, int], alive: bool) -> None:
        if who == ("world", 0) and not alive:  # a restarted world counts its batches from 0 again
            with self._lock:
                self._high, self._expect = -1, None
            self.agreement.reset()
        if who == ("learner", 0) and not alive:  # its versions beyond its checkpoint died with it
            with self._lock:
                self._newest_weights, self._weights_gone = -1, True
            self.box.discard(lambda k: k[0] == "weights")
        super().on_alive(who, alive)

    def _on_control(self, msg: dict) -> None:
        if msg["command"] == "stop":
            self.box.put(("stop",), msg["reason"])
        else:
            self.box.put(("abort", msg["batch"]), msg["reason"] or "aborted by the world")

    def _on_weights(self, msg: dict) -> None:
        v = msg["version"]
        self._check_weights(msg)
        with self._lock:
            if v < self._newest_weights - 2:
                raise wire.WireError(f"weights version {v}: older than the 3 newest (up to {self._newest_weights})")
            self._newest_weights = max(self._newest_weights, v)
        self.box.put(("weights", v), msg)
        old = sorted(k[1] for k in self.box.keys() if k[0] == "weights")[:-3]  # keep the 3 newest
        self.box.discard(lambda k: k[0] == "weights" and k[1] in old)

    def check(self, batch: int, t: torch.Tensor, width: str, what: str) -> None:
        """Check a per-batch tensor as far as this agent can tell now (WireError if it does not fit).

        Its width is the network's `width` ("message" size or "classes") once weights are loaded; its rows
        are known for the batch being run. Payloads of later batches are kept until that batch starts,
        when `_run_batch` filters them again; payloads of earlier batches (an aborted one) are dropped.
        """
        expect = self._expect
        if expect is not None and batch < expect[0]:
            raise wire.WireError(f"{what}: batch {batch}, older than batch {expect[0]} being run")
        width = getattr(self.net.cfg, width) if self.net is not None else None
        if width is not None and t.shape[1] != width:
            raise wire.WireError(f"{what}: {t.shape[1]} columns, the network's is {width}")
        if expect is not None and batch == expect[0] and t.shape[0] != expect[1]:
            raise wire.WireError(f"{what}: {t.shape[0]} rows for a batch of {expect[1]} episodes")
        if not bool(torch.isfinite(t).all()):
            raise wire.WireError(f"{what}: non-finite values")

    def _on_msg(self, msg: dict) -> None:
        if not 0 <= msg["step"] < MAX_HORIZON:  # a later step could only pile up
            raise wire.WireError(f"step {msg['step']} out of range")
        b, t, j = msg["batch"], msg["step"], msg["sender"]
        self.check(b, msg["message"], "message", f"message of agent {j}")
        if self._expect is not None and b == self._expect[0]:
            self.heard[j] = time.monotonic()  # alive, even if this copy is refused below as late or a duplicate
            if t <= self.consumed:
                raise wire.WireError(f"message of agent {j}: batch {b} step {t} was already taken (a duplicate?)")
        if self.box.append(("msg", b, t, j), msg["message"]):
            raise wire.WireError(f"message of agent {j}: more than 16 candidates for batch {b} step {t}")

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
            if self.swarm.msg_wait > 0:
                log.info("agent %d: lost after --msg-wait %g s: %d step messages (replaced by %s), %d consensus payloads",
                         self.i, self.swarm.msg_wait, self.lost_msgs, self.swarm.msg_substitute, self.agreement.lost)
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

    # ----------------------------------------------------- the port of agents/agreement.py's driver

    def file(self, key, value, candidates: bool = True) -> bool:
        if not candidates:
            self.box.put(key, value)
            return False
        return self.box.append(key, value)

    def take(self, predicate):
        return self.box.take(predicate)

    def mark_heard(self, j: int) -> None:
        self.heard[j] = time.monotonic()

    def silent(self, among: list[int]) -> list[int]:
        """The in-neighbours among `among` not heard from for --step-timeout: dead, under lossy links."""
        now = time.monotonic()
        return [j for j in among if now - self.heard.get(j, 0.0) > self.swarm.step_timeout]

    def wait_in_batch(self, batch: int, ready, timeout: float, what=None):
        return self.wait(self._in_batch(batch, ready), timeout, what, BatchError)

    def wait_lossy(self, batch: int, ready, wait: float, missing, dead):
        """The lossy-wait rule of step messages and consensus rounds alike: what came within `wait` s, else
        None (the caller counts the loss); BatchError(dead(js)) when a missing in-neighbour j has sent
        nothing at all for --step-timeout (it is dead, not lossy)."""
        got = self.wait(self._in_batch(batch, ready), wait)
        if got is None:
            silent = self.silent(missing())
            if silent:
                raise BatchError(dead(silent))
        return got

    def _run_batch(self, ep: dict) -> None:
        b = ep["batch"]
        for key, value in self.box.take(lambda k: k[0] in ("msg", "abort") and k[1] != b):
            for _ in value if key[0] == "msg" else ():  # candidates of a batch this agent will not run (aborted, or never sent)
                self.drops.drop("msg", f"batch {key[1]}: not run here")
        self.agreement.forget(b)
        self.consumed, self._last_msg = -1, {}
        self.heard = {j: time.monotonic() for j in self.ins}
        try:
            self._switch_weights(ep["version"], b)
            fits_network(ep, self.net.cfg)  # the rest was checked on arrival (_on_episodes)
            self._wait_receivers(ep)
            rows = ep["poses0"].shape[0] * ep["poses0"].shape[1]
            self._expect, self.agreement.max_rounds = (b, rows), ep["max_rounds"]
            watched = self._watched(b)
            t0 = time.perf_counter()
            traj = run_episodes(self.net, ep, self.i, self.mix, len(self.ins),
                                lambda t, m: self.publish("msg", batch=b, step=t, message=m),
                                lambda t: self._inbox(b, t, rows, self.net.cfg.message), ep["mode"] == "train",
                                tracer(self.net, ep, self.ins, self.swarm.trace, self.publish) if watched else None)
            t1 = time.perf_counter()
            traced = traced_rows(rows, self.swarm.trace if watched else 0)
            ratios: list[torch.Tensor] | None = [] if len(traced) else None
            cons = self.agreement.agree(b, traj.q, ep["tol"], ep["max_rounds"], ratios, len(traced), ep["consensus"])
            t2 = time.perf_counter()
            if len(traced):  # maic watch draws the consensus of the traced episodes from this
                self.publish("rounds", batch=b, rows=traced, ratio=torch.stack(ratios) if ratios else
                             torch.zeros(0, len(traced), traj.q.shape[1]))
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
        """Load weights `version` before the batch starts: exactly that one at --staleness 0 (on-policy), else
        a newer one if that was superseded."""
        if self.version == version and self.net is not None and not self._weights_gone:
            return
        newer = self.swarm.staleness > 0

        def ready(items):
            have = [k[1] for k in items if k[0] == "weights" and (k[1] >= version if newer else k[1] == version)]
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
        self.net, self.version, self._weights_gone = net, msg["version"], False
        (log.info if first else log.debug)("agent %d: weights version %d", self.i, self.version)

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
                            self.drops.drop("msg", f"agent {k[3]} batch {b} step {t}: shape {tuple(m.shape)} "
                                                   f"(expected {(rows, n_m)}) or a second candidate")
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

        if self.swarm.msg_wait > 0:
            got = self._lossy_inbox(b, t, want, ready, (rows, n_m))
        else:
            got = self.wait_in_batch(b, ready, self.swarm.step_timeout, missing)
        self.consumed = t
        return torch.stack(got, dim=1)

    def _lossy_inbox(self, b: int, t: int, want: list, ready, shape: tuple[int, int]) -> list[torch.Tensor]:
        """--msg-wait: what came within it; a message still missing is lost and replaced (--msg-substitute);
        an in-neighbour not heard from at all for --step-timeout is dead (BatchError)."""
        got = self.wait_lossy(b, ready, self.swarm.msg_wait, lambda: [k[3] for k in want if self.box.get(k) is None],
                              lambda dead: f"agent {self.i}: batch {b} step {t}: nothing from agent {', '.join(map(str, dead))} "
                                           f"for {self.swarm.step_timeout:g} s (key {keys.agent_msg(self.run, dead[0])})")
        if got is None:
            have = {k: self.box.pop(k) for k in want}  # under the wait's checks: only messages that fit are left
            got = []
            for k, m in have.items():
                if isinstance(m, list):  # candidates that arrived after the wait's last look
                    m = next((x for x in m if tuple(x.shape) == shape), None)
                if m is None:
                    self.lost_msgs += 1
                    last = self._last_msg.get(k[3]) if self.swarm.msg_substitute == "last" else None
                    m = last if last is not None else torch.zeros(shape)
                got.append(m)
        for k, m in zip(want, got):
            self._last_msg[k[3]] = m
        return got
