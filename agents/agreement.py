"""The consensus driver of an agent process: the rounds of one batch over the bus, their waits, the end.

`Agreement` is owned by the agent process (agents/node.py) and reaches the bus only through a narrow
port (`Port`): publish this agent's payload, file an arrived payload under a key of its own, wait
inside the running batch (an abort or a stop ends any wait), the lossy-wait rule, and liveness. It
holds the consensus state that arrivals are checked against (the round being run, the last batch
whose consensus ended here), so every mailbox key of consensus payloads is written and read in
this one module.

Plain (the default): every round waits for every in-neighbour's payload, up to `--step-timeout`,
so the nodes run in lockstep, stop at the same check round and hold the same max/min bit for bit.

Lossy links (`--robust` with `--msg-wait`): a round waits at most W (`--round-wait`, by default
`--msg-wait`) for what is missing, then advances without it (the running sums bring a lost payload's
mass with the next one that gets through). A node stops at a check only when its window was complete
(agents/consensus.py), so it holds the exact global max/min of that window, as does any other node
that stops there; a node told to stop by a stopped in-neighbour's `done` payload takes that node's
max/min, so every agent ends with the same class. A stopped node then *lingers*: it republishes its
final payload every W until it has seen every out-neighbour's `done` (it listens to their consensus
keys for that) or LINGER times. An in-neighbour silent for `--step-timeout` is dead: the batch fails.
docs/CONSENSUS.md, "Over lossy links", has the argument and the measured rounds.
"""
from __future__ import annotations

import threading
from dataclasses import dataclass
from typing import Any, Callable, Hashable, Protocol, Sequence

import torch

from agents.consensus import RatioConsensusNode
from agents.exact_consensus import FIELDS as EXACT_FIELDS
from agents.exact_consensus import ExactConsensusNode
from bus import keys, wire

LINGER = 20  # republishes of a stopped node's final payload at most (each one a fresh draw on a lossy link)
FIELDS = ("round", "sigma_y", "sigma_z", "max", "min", "complete", "done", "converged", "spread")
KINDS = ("cons", "done", "seen-done", "records")  # this module's mailbox keys: (kind, batch, sender[, round])
WIRE_KINDS = ("consensus", "records")  # a consensus key carries ratio consensus's payloads or exact consensus's


class BatchError(Exception):
    """This agent cannot finish the batch: a timeout naming the missing agent, or a batch that does not fit."""


@dataclass
class Consensus:
    classes: torch.Tensor  # (G,) long, identical at every agent when converged
    value: torch.Tensor  # (G, M) this agent's ratio estimate of q̄
    rounds: int
    converged: bool
    spread: float


Ready = Callable[[dict[Hashable, Any]], Any]


class Port(Protocol):
    """What the driver needs of its agent process (agents/node.py's AgentNode is one)."""

    i: int
    run: str
    drops: wire.Drops

    def publish(self, kind: str, **fields: Any) -> None: ...

    def file(self, key: Hashable, value: Any, candidates: bool = True) -> bool:
        """Put `value` under `key` in the process's mailbox (a candidate list when `candidates`); True when
        the oldest candidate had to go."""

    def take(self, predicate: Callable[[Hashable], bool]) -> list[tuple[Hashable, Any]]:
        """Remove and return the mailbox items whose key matches."""

    def check(self, batch: int, t: torch.Tensor, width: str, what: str) -> None:
        """WireError if `t` does not fit `batch` as far as the process can tell now (rows, `width` = classes)."""

    def mark_heard(self, j: int) -> None:
        """In-neighbour j is alive (something of the running batch came from it)."""

    def wait_in_batch(self, batch: int, ready: Ready, timeout: float, what: Callable[[], str] | None = None) -> Any:
        """`ready(items)` once not None, inside `batch` (aborts and stops raise); on timeout BatchError(what()),
        or None without `what`."""

    def wait_lossy(self, batch: int, ready: Ready, wait: float, missing: Callable[[], list[int]],
                   dead: Callable[[list[int]], str]) -> Any:
        """`ready` within `wait` s, else None; BatchError(dead(js)) first if some missing j are silent."""


class Agreement:
    """One agent's consensus on its class scores q (G, M) per batch, with its in-neighbours `ins`.

    `on_payload` is the subscriber handler of the in-neighbours' (and, on lossy links, the out-neighbours')
    consensus keys; `agree` runs one batch's rounds; `reset` forgets the batch marks when the world restarts.
    """

    def __init__(self, port: Port, ins: Sequence[int], outs: Sequence[int], out_degree: int, n: int, window: int,
                 robust: bool, step_timeout: float, msg_wait: float, round_wait: float, max_rounds: int):
        self.port = port
        self.ins, self.outs, self.out_degree, self.n, self.window = list(ins), list(outs), out_degree, n, window
        self.robust, self.step_timeout = robust, step_timeout
        self.lossy = robust and msg_wait > 0  # ratio consensus over lossy links: the running sums, lingering
        self.lossy_links = msg_wait > 0  # exact consensus over lossy links: every payload carries all records held
        self.wait_s = round_wait or msg_wait
        self.max_rounds = max_rounds  # the running batch's round cap (its `episodes` payload says)
        self.round_at: tuple[int, int] | None = None  # (batch, round) of the round being run
        self.agreed = -1  # the last batch whose consensus ended here
        self.lost = 0  # in-neighbours' payloads given up on after the round wait
        self._lock = threading.Lock()

    def listens_to(self) -> list[int]:
        """The agents whose consensus keys this node subscribes to: its in-neighbours, and on lossy links
        its out-neighbours too (a stopped node lingers until it sees them stopped)."""
        return self.ins + ([j for j in self.outs if j not in self.ins] if self.lossy else [])

    def reset(self) -> None:
        with self._lock:
            self.agreed, self.round_at = -1, None

    def forget(self, batch: int) -> None:
        """Drop (and count) this module's items of every batch but `batch`: payloads of a batch this agent
        will not run (aborted, or never sent)."""
        for key, value in self.port.take(lambda k: k[0] in KINDS and k[1] != batch):
            for _ in value if key[0] == "cons" else ():
                self.port.drops.drop("consensus", f"batch {key[1]}: not run here")

    # ------------------------------------------------------------------------------ arrivals

    def on_payload(self, msg: dict) -> None:
        """Check a consensus payload whole and file it; WireError (dropped and counted) if it does not fit."""
        if msg["kind"] == "records":
            return self._on_records(msg)
        if not 0 <= msg["round"] <= self.max_rounds + 1:
            raise wire.WireError(f"round {msg['round']} out of range")
        what = f"consensus payload of agent {msg['sender']}"
        if not all(tuple(msg[f].shape) == tuple(msg["sigma_y"].shape) for f in ("max", "min")):
            raise wire.WireError(f"{what}: sigma_y, max and min differ in shape")
        for f in ("sigma_y", "max", "min"):
            self.port.check(msg["batch"], msg[f], "classes", what)
        if not bool(torch.isfinite(msg["sigma_z"]).all()):
            raise wire.WireError(f"{what}: non-finite sigma_z")
        b, j, at = msg["batch"], msg["sender"], self.round_at
        if b <= self.agreed:
            raise wire.WireError(f"{what}: batch {b}, whose consensus has ended here")
        if j in self.ins and not msg["done"]:  # alive: a neighbour that lags is not dead, though its old round is dropped
            self.port.mark_heard(j)
        if at is not None and b == at[0] and msg["round"] < at[1] and not msg["done"]:
            raise wire.WireError(f"{what}: round {msg['round']}, older than round {at[1]} being run")
        if msg["done"]:  # a stopped node's final payload, republished while its out-neighbours may run
            self.port.file(("seen-done", b, j), True, candidates=False)
            if j in self.ins:
                self.port.file(("done", b, j), msg)
        elif j in self.ins:  # (an out-neighbour's running rounds are not for this node: only its `done` is)
            if self.port.file(("cons", b, j, msg["round"]), msg):
                raise wire.WireError(f"{what}: more than 16 candidates for batch {b} round {msg['round']}")

    def _on_records(self, msg: dict) -> None:
        """An exact-consensus payload (agents/exact_consensus.py checks its records against what is held)."""
        b, j, k, q = msg["batch"], msg["sender"], msg["round"], msg["q"]
        what = f"records payload of agent {j}"
        if not 0 <= k <= self.max_rounds + LINGER + 1:
            raise wire.WireError(f"{what}: round {k} out of range")
        if q.shape[0] != msg["agents"].shape[0] or not bool(torch.isfinite(q).all()):
            raise wire.WireError(f"{what}: {q.shape[0]} records for {msg['agents'].shape[0]} ids, or non-finite scores")
        if q.shape[0]:
            self.port.check(b, q[0], "classes", what)
        if b == self.agreed:  # an in-neighbour still relaying the batch this node has averaged (it ends at its own
            return            # in-eccentricity): expected, not bad input, so neither dropped nor logged
        if b < self.agreed:
            raise wire.WireError(f"{what}: batch {b}, whose consensus has ended here")
        if j not in self.ins:
            return  # an out-neighbour's (heard on lossy links for ratio consensus's lingering): not for exact
        self.port.mark_heard(j)
        if self.port.file(("records", b, j, k), msg):
            raise wire.WireError(f"{what}: more than 16 candidates for batch {b} round {k}")

    # ------------------------------------------------------------------------------ a batch

    def agree(self, b: int, q: torch.Tensor, tol: float, max_rounds: int,
              record: list[torch.Tensor] | None = None, rows: int = 0, method: str = "ratio") -> Consensus:
        """Consensus on q (G, M) with the in-neighbours by `method` (exact or ratio; module docstring: the
        waits). `record` gets the estimate of q̄ of the first `rows` episodes each round (the traced ones,
        for maic watch)."""
        if method == "exact":
            return self._agree_exact(b, q, max_rounds, record, rows)
        node = RatioConsensusNode(self.port.i, q.double(), self.out_degree, self.ins, tol=tol, window=self.window,
                                  max_rounds=max_rounds, robust=self.robust, n=self.n)
        shape = tuple(q.shape)
        for j in self.ins:  # the silence that makes an in-neighbour dead counts from here
            self.port.mark_heard(j)
        while not node.done:
            p = node.outgoing()
            if record is not None:
                record.append((p["sigma_y"][:rows] / p["sigma_z"]).float())
            self._publish(b, p)
            self.round_at = (b, node.rounds)
            self._collect_round(node, b, shape)
            node.advance()
        final = node.outgoing()
        if self.lossy:
            self._linger(b, final)
        self.agreed = b
        mid = (final["max"] + final["min"]) / 2
        return Consensus(mid.argmax(dim=-1), node.value, node.rounds, node.converged, float(node.spread))

    def _agree_exact(self, b: int, q: torch.Tensor, max_rounds: int, record: list[torch.Tensor] | None,
                     rows: int) -> Consensus:
        """Exact consensus: relay the records newly heard (lossy links: all held, lingering on the done
        mask) until every agent's q is held, then average them as the evaluator does."""
        port = self.port
        node = ExactConsensusNode(port.i, q.float(), self.ins, self.n, rounds_needed=self.window, cumulative=self.lossy_links,
                                  out_neighbours=self.outs, max_rounds=max_rounds)
        for j in self.ins:
            port.mark_heard(j)

        def ready(items):
            for key in [k for k in items if k[0] == "records" and k[1] == b]:
                for p in items.pop(key):
                    try:
                        node.receive(key[2], {f: p[f] for f in EXACT_FIELDS})
                    except ValueError as exc:  # conflicting bits, ids or shapes: a counted drop
                        port.drops.drop("consensus", f"agent {key[2]} batch {b}: {exc}")
            return True if not node.missing() else None

        def key(j: int) -> str:
            return keys.agent_consensus(port.run, j)

        while True:
            p = node.outgoing()
            if record is not None:
                record.append(node.value[:rows].float())
            port.publish("records", batch=b, **{f: p[f] for f in EXACT_FIELDS})
            if node.finished:
                break
            self.round_at = (b, node.rounds)
            if not self.lossy_links:
                port.wait_in_batch(b, ready, self.step_timeout, lambda: (
                    f"agent {port.i}: batch {b} consensus round {node.rounds}: nothing from agent "
                    f"{', '.join(map(str, node.missing()))} within {self.step_timeout:g} s (key {key(node.missing()[0])})"))
            elif port.wait_lossy(b, ready, self.wait_s, node.missing, lambda dead: (
                    f"agent {port.i}: batch {b} consensus round {node.rounds}: nothing at all from agent "
                    f"{', '.join(map(str, dead))} for {self.step_timeout:g} s (key {key(dead[0])})")) is None:
                self.lost += len(node.missing())
            node.advance()
        self.agreed = b
        return Consensus(node.classes, node.value, node.rounds, node.converged, node.spread)

    def _publish(self, b: int, p: dict) -> None:
        self.port.publish("consensus", batch=b, **{f: p[f] for f in FIELDS})

    def _collect_round(self, node: RatioConsensusNode, b: int, shape: tuple[int, ...]) -> None:
        """Feed this round's payloads to the node: all of them (plain), or what came within the round wait (lossy)."""
        k, port = node.rounds, self.port

        def ready(items):
            for j in node.missing():
                taken = False
                for p in items.pop(("cons", b, j, k), ()):
                    if taken or tuple(p["sigma_y"].shape) != shape:  # values and the other shapes were checked on arrival
                        port.drops.drop("consensus", f"agent {j} batch {b} round {k}: " +
                                        ("a second payload" if taken else f"shapes do not fit {shape}"))
                        continue
                    node.receive(j, _fields(p))
                    taken = True
            for j in self.ins:  # a stopped in-neighbour's final payload, whatever its round
                for p in items.pop(("done", b, j), ()):
                    if tuple(p["sigma_y"].shape) == shape:
                        node.receive(j, _fields(p))
                        break
            return True if not node.missing() or node.told else None

        def key(j: int) -> str:
            return keys.agent_consensus(port.run, j)

        if not self.lossy:
            port.wait_in_batch(b, ready, self.step_timeout, lambda: (
                f"agent {port.i}: batch {b} consensus round {k}: nothing from agent {', '.join(map(str, node.missing()))} "
                f"within {self.step_timeout:g} s (key {key(node.missing()[0])})"))
            return
        if port.wait_lossy(b, ready, self.wait_s, node.missing, lambda dead: (
                f"agent {port.i}: batch {b} consensus round {k}: nothing at all from agent {', '.join(map(str, dead))} "
                f"for {self.step_timeout:g} s (key {key(dead[0])})")) is None:
            self.lost += len(node.missing())

    def _linger(self, b: int, final: dict) -> None:
        """Republish the final payload until every out-neighbour is seen done (or LINGER times)."""

        def all_done(items):
            return True if all(("done", b, j) in items or ("seen-done", b, j) in items for j in self.outs) else None

        for _ in range(LINGER):
            self._publish(b, final)
            if self.port.wait_in_batch(b, all_done, self.wait_s):
                return


def _fields(p: dict) -> dict:
    """A consensus payload as the node takes it: its fields, tensors in float64."""
    return {f: p[f].double() if isinstance(p[f], torch.Tensor) else p[f] for f in FIELDS}
