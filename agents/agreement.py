"""An agent process's consensus on its class scores over the bus: the rounds, their waits, the end.

Plain (the default): every round waits for every in-neighbour's payload, up to `--step-timeout`,
so the nodes run in lockstep, stop at the same check round and hold the same max/min bit for bit.

Lossy links (`--robust` with `--msg-wait`): a round waits at most W (`--round-wait`, by default
`--msg-wait`) for what is missing, then
advances without it (the running sums bring a lost payload's mass with the next one that gets
through). A node stops at a check only when its window was complete (agents/consensus.py), so it
holds the exact global max/min of that window, as does any other node that stops there; a node
told to stop by a stopped in-neighbour's `done` payload takes that node's max/min, so every agent
ends with the same class. A stopped node then *lingers*: it republishes its final payload every W
until it has seen every out-neighbour's `done` (it listens to their consensus keys for that) or
LINGER times. An in-neighbour silent for `--step-timeout` is dead: the batch fails as before.
docs/CONSENSUS.md, "Over lossy links", has the argument and the measured rounds.
"""
from __future__ import annotations

import time
from dataclasses import dataclass
from typing import TYPE_CHECKING

import torch

from agents.consensus import RatioConsensusNode
from bus import keys

if TYPE_CHECKING:
    from agents.node import AgentNode

LINGER = 20  # republishes of a stopped node's final payload at most (each one a fresh draw on a lossy link)
FIELDS = ("round", "sigma_y", "sigma_z", "max", "min", "complete", "done", "converged", "spread")


class BatchError(Exception):
    """This agent cannot finish the batch: a timeout naming the missing agent, or a batch that does not fit."""


@dataclass
class Consensus:
    classes: torch.Tensor  # (G,) long, identical at every agent when converged
    value: torch.Tensor  # (G, M) this agent's ratio estimate of q̄
    rounds: int
    converged: bool
    spread: float


def lossy(agent: "AgentNode") -> bool:
    return agent.swarm.robust and agent.swarm.msg_wait > 0


def round_wait(agent: "AgentNode") -> float:
    return agent.swarm.round_wait or agent.swarm.msg_wait


def agree(agent: "AgentNode", b: int, q: torch.Tensor, tol: float, max_rounds: int,
          record: list[torch.Tensor] | None = None, rows: int = 0) -> Consensus:
    """Ratio consensus on q (G, M) with the in-neighbours (module docstring: the waits). `record`
    gets the ratio estimate y/z of the first `rows` episodes each round (the traced ones, for maic watch)."""
    node = RatioConsensusNode(agent.i, q.double(), agent.out_degree, agent.ins, tol=tol, window=agent.window,
                              max_rounds=max_rounds, robust=agent.swarm.robust, n=agent.n)
    shape = tuple(q.shape)
    agent.heard = {j: time.monotonic() for j in agent.ins}
    while not node.done:
        p = node.outgoing()
        if record is not None:
            record.append((p["sigma_y"][:rows] / p["sigma_z"]).float())
        _publish(agent, b, p)
        agent.round_at = (b, node.rounds)
        collect_round(agent, node, b, shape)
        node.advance()
    final = node.outgoing()
    if lossy(agent):
        linger(agent, b, final)
    agent.agreed = b
    mid = (final["max"] + final["min"]) / 2
    return Consensus(mid.argmax(dim=-1), node.value, node.rounds, node.converged, float(node.spread))


def _fields(p: dict) -> dict:
    """A consensus payload as the node takes it: its fields, tensors in float64."""
    return {f: p[f].double() if isinstance(p[f], torch.Tensor) else p[f] for f in FIELDS}


def _publish(agent: "AgentNode", b: int, p: dict) -> None:
    agent.publish("consensus", batch=b, **{f: p[f] for f in FIELDS})


def collect_round(agent: "AgentNode", node: RatioConsensusNode, b: int, shape: tuple[int, ...]) -> None:
    """Feed this round's payloads to the node: all of them (plain), or what came within --msg-wait (lossy)."""
    k = node.rounds

    def ready(items):
        for j in node.missing():
            taken = False
            for p in items.pop(("cons", b, j, k), ()):
                if taken or tuple(p["sigma_y"].shape) != shape:  # values and the other shapes were checked on arrival
                    agent.drops.drop("consensus", f"agent {j} batch {b} round {k}: " +
                                     ("a second payload" if taken else f"shapes do not fit {shape}"))
                    continue
                node.receive(j, _fields(p))
                taken = True
        for j in agent.ins:  # a stopped in-neighbour's final payload, whatever its round
            for p in items.pop(("done", b, j), ()):
                if tuple(p["sigma_y"].shape) == shape:
                    node.receive(j, _fields(p))
                    break
        return True if not node.missing() or node.told else None

    def missing() -> str:
        gone = node.missing()
        return (f"agent {agent.i}: batch {b} consensus round {k}: nothing from agent "
                f"{', '.join(map(str, gone))} within {agent.swarm.step_timeout:g} s "
                f"(key {keys.agent_consensus(agent.run, gone[0])})")

    if not lossy(agent):
        agent.wait(agent._in_batch(b, ready), agent.swarm.step_timeout, missing, BatchError)
        return
    if agent.wait(agent._in_batch(b, ready), round_wait(agent)) is None:
        agent.lost["consensus"] += len(node.missing())
        dead = agent.silent(node.missing())
        if dead:
            raise BatchError(f"agent {agent.i}: batch {b} consensus round {k}: nothing at all from agent "
                                   f"{', '.join(map(str, dead))} for {agent.swarm.step_timeout:g} s "
                                   f"(key {keys.agent_consensus(agent.run, dead[0])})")


def linger(agent: "AgentNode", b: int, final: dict) -> None:
    """Republish the final payload until every out-neighbour is seen done (or LINGER times)."""
    outs = agent.graph.out_neighbours(agent.i)

    def all_done(items):
        return True if all(("done", b, j) in items or ("seen-done", b, j) in items for j in outs) else None

    for _ in range(LINGER):
        _publish(agent, b, final)
        if agent.wait(agent._in_batch(b, all_done), round_wait(agent)):
            return
