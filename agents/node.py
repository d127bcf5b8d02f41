"""The agent process: agent i of the swarm, running the core's step on a whole episode batch.

Per episode batch (docs/WIRE.md has the protocol and every payload):
  1. the world's `episodes` names the batch: images (pixels included), initial poses of every
     agent, the weights version, the policy; agent i takes its rows (B·R episodes, one per row);
  2. for t = 0..T−1, exactly learner/rollout.py's order: observe the window at its pose → perceive
     → step (inbox = its in-neighbours' step t−1 messages, zeros at t = 0) → publish its step-t
     message → choose the action with log_softmax(logits) (greedy: argmax) → move; it waits for
     the in-neighbours' step-t messages (timeout: an error naming the missing agent) after the
     next observe and perceive, which need only the pose, so compute hides the latency;
  3. ratio consensus on q_i over the directed graph (agents/consensus.py's RatioConsensusNode):
     one payload per round carries the whole batch; every round waits for every in-neighbour;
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

from agents import step as agent_step
from agents import world
from agents.config import ModelConfig
from agents.consensus import RatioConsensusNode, diameter
from agents.graph import Graph
from agents.lifecycle import Stop
from agents.net import AgentNet
from agents.swarm_config import SwarmConfig
from bus import keys, wire
from bus.mailbox import Mailbox
from bus.session import close_session, open_session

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


def sample_seed(seed: int, batch: int, agent: int) -> int:
    return (seed * 1_000_003 + batch * 7919 + agent) % (2**63)


class AgentNode:
    def __init__(self, index: int, graph: Graph, swarm: SwarmConfig, threads: int = 1):
        if not 0 <= index < graph.n:
            raise ValueError(f"agent id {index} is outside 0..{graph.n - 1} of graph {graph.source}")
        self.i = index
        self.graph = graph
        self.n = graph.n
        self.swarm = swarm
        self.run = keys.check_run(swarm.run)
        self.threads = max(1, threads)
        self.ins = graph.in_neighbours(index)
        self.out_degree = graph.out_degree(index)
        self.mix = graph.local_mix(index)
        self.window = diameter(graph.n, graph.edges) if graph.n > 1 else 1
        self.box = Mailbox()
        self.drops = wire.Drops(f"agent {index}")
        self.net: AgentNet | None = None
        self.version: int | None = None
        self.session = None
        self._pubs: dict[str, Any] = {}
        self._subs: list[Any] = []
        self.batches = 0
        self._expect: tuple[int, int] | None = None  # (batch, rows) of the batch being run

    # ------------------------------------------------------------------------------- the bus

    def _declare(self, session) -> None:
        import zenoh

        run, i = self.run, self.i
        block = zenoh.CongestionControl.BLOCK
        self._pubs = {
            "msg": session.declare_publisher(keys.agent_msg(run, i), congestion_control=block, express=True),
            "consensus": session.declare_publisher(keys.agent_consensus(run, i), congestion_control=block, express=True),
            "result": session.declare_publisher(keys.agent_result(run, i), congestion_control=block),
            "trajectory": session.declare_publisher(keys.trajectory(run, i), congestion_control=block),
        }
        subs = [
            (keys.episodes(run), wire.listener("episodes", run, self.drops, self._on_episodes)),
            (keys.control(run), wire.listener("control", run, self.drops, self._on_control)),
            (keys.weights(run), wire.listener("weights", run, self.drops, self._on_weights)),
        ]
        for j in self.ins:
            subs.append((keys.agent_msg(run, j), wire.listener("msg", run, self.drops, self._on_msg, sender=j)))
            subs.append((keys.agent_consensus(run, j), wire.listener("consensus", run, self.drops, self._on_consensus, sender=j)))
        self._subs = [session.declare_subscriber(k, cb) for k, cb in subs]
        self._subs.append(session.liveliness().declare_subscriber(keys.alive_all(run), self._on_alive, history=True))
        # the token comes last: whoever sees it also sees the subscribers declared before it
        self._token = session.liveliness().declare_token(keys.alive(run, "agent", i))

    def _on_alive(self, sample) -> None:
        import zenoh

        who = keys.parse_alive(str(sample.key_expr))
        if who is None:
            return
        if sample.kind == zenoh.SampleKind.PUT:
            self.box.put(("alive",) + who, True)
        else:
            self.box.pop(("alive",) + who)
            self.box.notify()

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
        when `_start` filters them again; payloads of earlier batches (an aborted one) are ignored.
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
        if not 0 <= msg["round"] <= self.swarm.max_rounds + 1:
            raise wire.WireError(f"round {msg['round']} out of range")
        width = self.net.cfg.classes if self.net is not None else None
        what = f"consensus payload of agent {msg['sender']}"
        if not all(tuple(msg[f].shape) == tuple(msg["sigma_y"].shape) for f in ("max", "min")):
            raise wire.WireError(f"{what}: sigma_y, max and min differ in shape")
        if all(self._fits(msg["batch"], msg[f], width, what) for f in ("sigma_y", "max", "min")):
            if not bool(torch.isfinite(msg["sigma_z"]).all()):
                raise wire.WireError(f"{what}: non-finite sigma_z")
            self.box.append(("cons", msg["batch"], msg["sender"], msg["round"]), msg)

    def _publish(self, kind: str, **fields: Any) -> None:
        self._pubs[kind].put(wire.encode(kind, self.run, self.i, **fields))

    def _query_weights(self) -> None:
        cb = wire.listener("weights", self.run, self.drops, self._on_weights)
        self.session.get(keys.weights(self.run), lambda reply: cb(reply.ok) if reply.ok is not None else None,
                         timeout=self.swarm.weights_timeout)

    # ------------------------------------------------------------------------------ the loop

    def serve(self) -> int:
        """Run batches until the world says stop; 0 on a clean stop."""
        torch.set_num_threads(self.threads)
        self.session = open_session(self.swarm.bus())
        try:
            self._declare(self.session)
            log.info("agent %d of %d up: in-neighbours %s, out-degree %d, consensus window %d",
                     self.i, self.n, self.ins, self.out_degree, self.window)
            self._query_weights()
            while True:
                ep = self._next_episodes()
                self._run_batch(ep)
        except Stop as stop:
            log.info("agent %d: stop (%s) after %d batches", self.i, stop, self.batches)
            return 0
        finally:
            if self.drops.total:
                log.warning("agent %d: %s", self.i, self.drops.summary())
            close_session(self.session)

    def _next_episodes(self) -> dict:
        def ready(items):
            if ("stop",) in items:
                raise Stop(items[("stop",)])
            return items.pop(("episodes",), None)

        while True:
            ep = self.box.wait_for(ready, 3600.0)
            if ep is not None:
                return ep

    def _interrupt(self, items: dict, batch: int) -> None:
        if ("stop",) in items:
            raise Stop(items[("stop",)])
        reason = items.get(("abort", batch))
        if reason is not None:
            raise Aborted(reason)
        newer = items.get(("episodes",))
        if newer is not None and newer["batch"] != batch:
            raise Aborted(f"the world moved on to batch {newer['batch']}")

    def _run_batch(self, ep: dict) -> None:
        b = ep["batch"]
        self.box.discard(lambda k: k[0] in ("msg", "cons", "abort") and k[1] != b)
        version = ep["version"]
        try:
            self._switch_weights(version, b)
            self._check_episodes(ep)
            self._wait_receivers(ep)
            self._expect = (b, ep["poses0"].shape[0] * ep["poses0"].shape[1])
            t0 = time.perf_counter()
            traj = self.episodes(ep)
            t1 = time.perf_counter()
            cons = self.agree(b, traj["q"])
            t2 = time.perf_counter()
        except Aborted as exc:
            log.info("agent %d: batch %d aborted: %s", self.i, b, exc)
            return
        except (BatchError, wire.WireError) as exc:
            log.error("agent %d: batch %d failed: %s", self.i, b, exc)
            self._publish("result", batch=b, version=self.version if self.version is not None else -1, error=str(exc),
                          classes=torch.zeros(0, dtype=torch.long), rounds=0, converged=False, spread=float("inf"),
                          steps_seconds=0.0, exchange_seconds=0.0, consensus_seconds=0.0)
            return
        self._publish("result", batch=b, version=self.version, error="", classes=cons.classes, rounds=cons.rounds,
                      converged=cons.converged, spread=cons.spread, steps_seconds=t1 - t0,
                      exchange_seconds=traj["exchange_seconds"], consensus_seconds=t2 - t1)
        if ep["mode"] == "train":
            self._publish("trajectory", batch=b, version=self.version, policy=ep["policy"], poses=traj["poses"],
                          actions=traj["actions"], log_prob=traj["log_prob"], q=traj["q"])
        self.batches += 1

    def _wait_receivers(self, ep: dict) -> None:
        """Wait until every process this batch sends to is visible (its token came after its subscribers)."""
        need = [("agent", j) for j in self.graph.out_neighbours(self.i)] + [("world", 0)]
        if ep["mode"] == "train":
            need.append(("learner", 0))

        def ready(items):
            self._interrupt(items, ep["batch"])
            return True if all(("alive",) + w in items for w in need) else None

        if self.box.wait_for(ready, self.swarm.step_timeout) is None:
            gone = [f"{r} {j}" for r, j in need if self.box.get(("alive", r, j)) is None]
            raise BatchError(f"agent {self.i}: batch {ep['batch']}: {', '.join(gone)} not alive "
                             f"(no liveliness token under {keys.alive_all(self.run)[:-3]})")

    # --------------------------------------------------------------------------- the weights

    def _switch_weights(self, version: int, batch: int) -> None:
        """Load weights `version` (or a newer one if that was superseded) before the batch starts."""
        if self.version == version and self.net is not None:
            return

        def ready(items):
            self._interrupt(items, batch)
            have = [k[1] for k in items if k[0] == "weights" and k[1] >= version]
            return items[("weights", version if version in have else max(have))] if have else None

        msg = self.box.wait_for(ready, 0.0)
        if msg is None:
            self._query_weights()
            msg = self.box.wait_for(ready, self.swarm.weights_timeout)
        if msg is None:
            seen = sorted(k[1] for k in self.box.keys() if k[0] == "weights")
            raise BatchError(f"no weights version {version} from the learner within {self.swarm.weights_timeout:g} s "
                             f"(key {keys.weights(self.run)}; versions seen: {seen or 'none'})")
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

    # ------------------------------------------------------------------------- the episodes

    @torch.inference_mode()
    def episodes(self, ep: dict) -> dict[str, Any]:
        """Agent i's side of B·R episodes: the operations of learner/rollout.py in the same order.

        Per step: observe → perceive → step → publish the message → log_softmax → action → move; the
        wait for the in-neighbours' messages comes after the next observe and perceive (which need
        only the pose), right before the step that reads them, so that compute hides the latency.
        """
        net, b = self.net, ep["batch"]
        images, poses0 = ep["images"], ep["poses0"]
        B, R = poses0.shape[0], poses0.shape[1]
        G, K = B * R, len(self.ins)
        _, _, H, W = images.shape
        T, f = ep["horizon"], ep["window"]
        stride = ep["stride"] or f
        policy = ep["policy"]
        decide = policy != "uniform"
        communicate = ep["communicate"]
        record = ep["mode"] == "train"  # log p only matters to the learner
        gen = torch.Generator().manual_seed(sample_seed(ep["seed"], b, self.i))
        image_index = torch.arange(B).repeat_interleave(R)
        pose = poses0[:, :, self.i].reshape(G, 2)
        uniform = torch.randint(0, net.cfg.actions, (max(T - 1, 0), G), generator=gen) if not decide else None

        state = agent_step.initial_state(G, net.cfg.hidden)
        inbox = agent_step.zero_inbox(G, K, net.cfg.message)
        log_prob = torch.zeros(G)
        poses, taken = [pose], []
        waited = 0.0
        obs = world.observe(images, image_index, pose, f)
        percept = agent_step.perceive(net, obs, world.normalise_pose(pose, H, W, f), decide)
        for t in range(T):
            if t > 0 and communicate and K:  # the in-neighbours' step t−1 messages, the only input still missing
                w0 = time.perf_counter()
                inbox = self._inbox(b, t - 1, G, net.cfg.message)
                waited += time.perf_counter() - w0
            last = t == T - 1  # as in learner/rollout.py: no decision and no message after the last observation
            out = agent_step.step(net, state, percept, inbox, self.mix, decide=decide and not last,
                                  send=communicate and K > 0 and not last)
            state = out.state
            if last:
                break
            if communicate and K:
                self._publish("msg", batch=b, step=t, message=out.message)
            if decide:
                logp_all = torch.log_softmax(out.logits, dim=1)
                if policy == "sample":
                    a = torch.multinomial(logp_all.exp(), 1, generator=gen).squeeze(1)
                else:
                    a = logp_all.argmax(dim=1)
                if record:
                    log_prob = log_prob + logp_all.gather(1, a[:, None]).squeeze(1)
            else:
                a = uniform[t]
            taken.append(a)
            pose = world.move(pose, a, stride, H, W, f)
            poses.append(pose)
            # the next observation depends only on the pose: perceive it while the messages travel
            obs = world.observe(images, image_index, pose, f)
            percept = agent_step.perceive(net, obs, world.normalise_pose(pose, H, W, f), decide)
        q = agent_step.predict(net, state)
        actions = torch.stack(taken) if taken else torch.zeros(0, G, dtype=torch.long)
        return {"q": q, "poses": torch.stack(poses), "actions": actions, "log_prob": log_prob, "exchange_seconds": waited}

    def _inbox(self, b: int, t: int, rows: int, n_m: int) -> torch.Tensor:
        """The in-neighbours' step-t messages stacked in in_neighbours order: (G, K, n_m)."""
        want = [("msg", b, t, j) for j in self.ins]

        def fits(m: torch.Tensor) -> bool:  # values were checked on arrival; rows only if it came before the batch
            return tuple(m.shape) == (rows, n_m)

        def ready(items):
            self._interrupt(items, b)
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

        got = self.box.wait_for(ready, self.swarm.step_timeout)
        if got is None:
            missing = [k[3] for k in want if self.box.get(k) is None]
            raise BatchError(f"agent {self.i}: batch {b} step {t}: no message from agent {', '.join(map(str, missing))} "
                             f"within {self.swarm.step_timeout:g} s (key {keys.agent_msg(self.run, missing[0])})")
        return torch.stack(got, dim=1)

    # ------------------------------------------------------------------------- consensus

    def agree(self, b: int, q: torch.Tensor) -> Consensus:
        """Ratio consensus on q (G, M) with the in-neighbours; every round waits for all of them."""
        node = RatioConsensusNode(self.i, q.double(), self.out_degree, self.ins, tol=self.swarm.tol, window=self.window,
                                  max_rounds=self.swarm.max_rounds, robust=self.swarm.robust, n=self.n)
        shape = tuple(q.shape)
        while not node.done:
            p = node.outgoing()
            self._publish("consensus", batch=b, round=p["round"], sigma_y=p["sigma_y"], sigma_z=p["sigma_z"],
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
            self._interrupt(items, b)
            for j in node.missing():
                for p in items.pop(("cons", b, j, k), ()):
                    if tuple(p["sigma_y"].shape) != shape:  # values and the other shapes were checked on arrival
                        self.drops.drop("consensus", f"agent {j} batch {b} round {k}: shapes or values do not fit {shape}")
                        continue
                    node.receive(j, {f: p[f].double() if isinstance(p[f], torch.Tensor) else p[f] for f in
                                     ("round", "sigma_y", "sigma_z", "max", "min", "complete", "done", "converged", "spread")})
                    break
            return True if not node.missing() else None

        if self.box.wait_for(ready, self.swarm.step_timeout) is None:
            missing = node.missing()
            raise BatchError(f"agent {self.i}: batch {b} consensus round {k}: nothing from agent "
                             f"{', '.join(map(str, missing))} within {self.swarm.step_timeout:g} s "
                             f"(key {keys.agent_consensus(self.run, missing[0])})")
