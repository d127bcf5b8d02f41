"""All-nodes drivers of exact consensus (agents/exact_consensus.py), for tests and benchmarks
(agents/consensus_all.py does the same for ratio consensus).

No agent holds the whole graph; these do. `make_exact_nodes` builds one ExactConsensusNode per node;
`run_exact` drives them all in ticks exactly as the class docstring's driver loop does (publish;
stop if finished; wait; advance), delivering through an optional seeded `Faults` injector that drops,
duplicates, replays (an older payload of the same sender, again) and delays payloads, and shuffles
each tick's deliveries. Plain nodes advance when missing() is empty (a reliable link: never drop);
cumulative nodes advance every tick (the round wait W is one tick).
"""
from __future__ import annotations

import random
from dataclasses import dataclass, field

import torch

from agents.exact_consensus import LAST_COPIES, LINGER, ExactConsensusNode, payload_bytes
from agents.graph import Graph


@dataclass
class Faults:
    """Per delivered copy: lost with p=drop, sent twice with p=duplicate, followed by a replay of a
    random earlier payload of the same sender with p=replay, each copy delayed 0..delay ticks."""

    drop: float = 0.0
    duplicate: float = 0.0
    replay: float = 0.0
    delay: int = 0
    seed: int = 0
    rng: random.Random = field(init=False, repr=False)

    def __post_init__(self) -> None:
        self.rng = random.Random(self.seed)

    def copies(self, payload: dict, history: list[dict]) -> list[tuple[int, dict]]:
        """(extra ticks, payload) for each copy of `payload` that reaches one out-neighbour."""
        r = self.rng
        out = [] if r.random() < self.drop else [payload]
        if out and r.random() < self.duplicate:
            out.append(payload)
        if history and r.random() < self.replay:
            out.append(r.choice(history))
        return [(r.randint(0, self.delay), p) for p in out]


@dataclass
class ExactRun:
    """What run_exact saw: ticks until every node stopped publishing, payloads and records sent,
    bytes (payload_bytes at the given rows/classes), and receive() ValueErrors (counted drops)."""

    ticks: int
    payloads: int
    records: int
    bytes: int
    rejected: int


def make_exact_nodes(values: torch.Tensor, graph: Graph, cumulative: bool = False, rounds_needed: int | None = None,
                     linger: int = LINGER, max_rounds: int = 10_000, outs: bool = True,
                     copies: int = LAST_COPIES) -> list[ExactConsensusNode]:
    """Node j starts from values[j] ((n, G, M)); rounds_needed defaults to the graph's diameter."""
    d = max(1, graph.diameter()) if rounds_needed is None else rounds_needed
    return [
        ExactConsensusNode(j, values[j], graph.in_neighbours(j), graph.n, d, cumulative,
                           out_neighbours=graph.out_neighbours(j) if outs else None, linger=linger,
                           max_rounds=max_rounds, copies=copies)
        for j in range(graph.n)
    ]


def run_exact(nodes: list[ExactConsensusNode], graph: Graph, faults: Faults | None = None, max_ticks: int = 100_000,
              rows: int = 64, classes: int = 10) -> ExactRun:
    """Drive every node (node j at index j) until all have published their last payload."""
    # long because: the publish, deliver and advance phases of a tick share the queue and the counters
    stopped = [False] * len(nodes)
    published = [-1] * len(nodes)  # the "round" of the last payload each node published
    history: list[list[dict]] = [[] for _ in nodes]
    queue: list[tuple[int, int, int, dict]] = []  # (tick due, src, dst, payload)
    sizes: dict[int, int] = {}
    payloads = records = nbytes = rejected = 0
    tick = 0
    while not all(stopped):
        if tick > max_ticks:
            raise RuntimeError(f"no end after {max_ticks} ticks: {[n.missing() for n in nodes][:4]}")
        for j, node in enumerate(nodes):
            if stopped[j]:
                continue
            p = node.outgoing()
            if p["round"] != published[j]:
                published[j] = p["round"]
                k = len(p["agents"])
                payloads, records = payloads + 1, records + k
                nbytes += sizes.setdefault(k, payload_bytes(k, rows, classes, graph.n))
                for dst in graph.out_neighbours(j):
                    copies = [(0, p)] if faults is None else faults.copies(p, history[j])
                    queue.extend((tick + extra, j, dst, c) for extra, c in copies)
                history[j].append(p)
            stopped[j] = node.finished
        due = [item for item in queue if item[0] <= tick]
        queue = [item for item in queue if item[0] > tick]
        if faults is not None:
            faults.rng.shuffle(due)
        for _, src, dst, p in due:
            try:
                nodes[dst].receive(src, p)
            except ValueError:
                rejected += 1
        for j, node in enumerate(nodes):
            if not stopped[j] and (node.cumulative or not node.missing()):
                node.advance()
        tick += 1
    return ExactRun(tick, payloads, records, nbytes, rejected)


def in_eccentricity(graph: Graph, j: int) -> int:
    """The longest shortest path to j: the rounds after which j can hold every record."""
    import networkx as nx

    lengths = nx.single_source_shortest_path_length(graph.to_networkx().reverse(copy=False), j)
    return max(lengths.values())
