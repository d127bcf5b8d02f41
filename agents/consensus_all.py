"""Every node at once: the graph's consensus simulated in one process, for tests, benchmarks and users testing a graph.

An agent process runs agents/consensus.py's RatioConsensusNode and never sees the whole graph
(docs/CONSENSUS.md). Checking a graph needs what no agent can have: every node at once.
`ratio_consensus` runs all n nodes as tensors with a leading node dimension, through the very
update functions a node calls (so the floats can be compared bit for bit, tests/test_consensus.py);
`make_nodes` and `run_lockstep` drive n real nodes in lockstep, with an optional loss model;
`nodes_result` gathers them; `mixing_matrix` is the round as a matrix, for checks and for the
benchmarks' oracle; `agree_over_bus` runs every agent's own consensus driver (AgentNode.agreement,
agents/agreement.py) in threads over one real Zenoh hub. No agent process imports this module.
"""
from __future__ import annotations

from dataclasses import dataclass
from typing import Callable, Sequence

import torch

from agents.consensus import RatioConsensusNode, check_params, check_value, shares, spread_of, stop_rule, update
from agents.graph import Graph


@dataclass
class ConsensusResult:
    """Outcome of :func:`ratio_consensus`.

    value: (n, *shape), each node's final ratio estimate r_j.
    rounds: rounds run (0 for n == 1).
    spread: when converged, the spread every node saw at the last check (< tol); otherwise the actual
        max over nodes and entries of r_j − min over nodes of r_j at the final round.
    converged: the stopping rule fired (False: stopped by max_rounds).
    """

    value: torch.Tensor
    rounds: int
    spread: float
    converged: bool


def mixing_matrix(graph: Graph, dtype: torch.dtype = torch.float64) -> torch.Tensor:
    """The column-stochastic W of one round: y(k+1) = W y(k), W[dst, src] = 1/(1 + D⁺_src)."""
    w = torch.zeros(graph.n, graph.n, dtype=dtype)
    for j in range(graph.n):
        w[j, j] = 1.0 / (1 + graph.out_degree(j))
    for src, dst in graph.edges:
        w[dst, src] = 1.0 / (1 + graph.out_degree(src))
    return w


def ratio_consensus(
    values: torch.Tensor,
    graph: Graph,
    tol: float = 1e-6,
    max_rounds: int = 10_000,
    window: int | None = None,
) -> ConsensusResult:
    """Run ratio consensus with the max/min stopping rule for all n nodes at once.

    values: (n, *shape), float32 or float64; node j starts from values[j]. Computed in that dtype on
    its device; y(k+1) = W y(k) evaluated as an ordered sum of gathered shares, so that each node's
    floats equal those of RatioConsensusNode (a loop over rounds only, none over nodes). The graph
    must be strongly connected (GraphError otherwise). window: D, the check period, must be >= the
    diameter (ValueError otherwise); default n.
    """
    # long because: the set-up, the round loop and the result share a dozen tensors; split, they would pass them all around
    n = graph.n
    check_value(values)
    if values.dim() < 1 or values.shape[0] != n:
        raise ValueError(f"values must have shape (n={n}, ...), got {tuple(values.shape)}")
    window = n if window is None else int(window)
    check_params(tol, max_rounds, window)
    diam = graph.diameter()  # raises when not strongly connected
    if window < diam:
        raise ValueError(f"window={window} is smaller than the diameter {diam}; nodes could not agree")
    if n == 1:
        return ConsensusResult(values.clone(), 0, 0.0, True)

    dev, dt = values.device, values.dtype
    ins = [graph.in_neighbours(j) for j in range(n)]
    slots = max(len(v) for v in ins)
    # Slot s of node j: its s-th in-neighbour (ascending); padding gathers a zero row (index n) for the
    # sums and the node itself for max/min, both of which leave the result unchanged.
    sum_idx = torch.tensor([v + [n] * (slots - len(v)) for v in ins], dtype=torch.long, device=dev)
    ext_idx = torch.tensor([v + [j] * (slots - len(v)) for j, v in enumerate(ins)], dtype=torch.long, device=dev)
    bshape = (n,) + (1,) * (values.dim() - 1)
    denom = torch.tensor([1.0 + graph.out_degree(j) for j in range(n)], dtype=dt, device=dev).reshape(bshape)

    y = values.clone()
    z = torch.ones(bshape, dtype=dt, device=dev)
    r = y / z
    M, m = r, r
    k, converged, spread = 0, False, None
    done = max_rounds == 0
    while not done:
        ys, zs = shares(y, z, denom)
        ys_pad = torch.cat([ys, ys.new_zeros((1,) + ys.shape[1:])])
        zs_pad = torch.cat([zs, zs.new_zeros((1,) + zs.shape[1:])])
        gy, gz = ys_pad[sum_idx], zs_pad[sum_idx]  # (n, slots, ...)
        gM, gm = M[ext_idx], m[ext_idx]
        y, z, r, M, m = update(
            ys, zs,
            [gy[:, s] for s in range(slots)], [gz[:, s] for s in range(slots)],
            M, m,
            [gM[:, s] for s in range(slots)], [gm[:, s] for s in range(slots)],
        )
        k += 1
        M, m, done, converged, spread = stop_rule(k, window, max_rounds, tol, r, M, m, n)

    if converged:
        final_spread = float(spread.max())
    else:  # the actual spread of the ratios across nodes (r == values when no round ran)
        final_spread = float(spread_of(r.amax(dim=0, keepdim=True), r.amin(dim=0, keepdim=True), 1).max())
    return ConsensusResult(r, k, final_spread, converged)


def make_nodes(
    values: torch.Tensor,
    graph: Graph,
    tol: float = 1e-6,
    max_rounds: int = 10_000,
    window: int | None = None,
    robust: bool = True,
) -> list[RatioConsensusNode]:
    """One RatioConsensusNode per node of the graph (node j starts from values[j]); no connectivity
    check, so the tests can show what happens without it."""
    return [
        RatioConsensusNode(j, values[j], graph.out_degree(j), graph.in_neighbours(j), tol=tol, window=window,
                           max_rounds=max_rounds, robust=robust, n=graph.n)
        for j in range(graph.n)
    ]


def run_lockstep(
    nodes: Sequence[RatioConsensusNode],
    drop: Callable[[int, int, int], bool] | None = None,
) -> None:
    """Exchange payloads among ``nodes`` (node j at index j) round by round until all are done.

    drop(src, dst, round) -> True loses that payload (round: the payload's "round"). Nodes that have
    stopped keep sending their final payload while any node runs.
    """
    while not all(node.done for node in nodes):
        sent = {node.node: node.outgoing() for node in nodes}
        for dst in nodes:
            if dst.done:
                continue
            for src in dst.in_neighbours:
                payload = sent.get(src)
                if payload is None or (drop is not None and drop(src, dst.node, payload["round"])):
                    continue
                dst.receive(src, payload)
        for node in list(nodes):
            if not node.done:
                node.advance()


def nodes_result(nodes: Sequence[RatioConsensusNode]) -> ConsensusResult:
    """Gather nodes into a ConsensusResult (rounds: the most any node ran; spread: the largest seen)."""
    return ConsensusResult(
        torch.stack([node.value for node in nodes]),
        max(node.rounds for node in nodes),
        max(node.spread for node in nodes),
        all(node.converged for node in nodes),
    )


def agree_over_bus(graph, q: torch.Tensor, swarm, timeout: float, method: str = "ratio") -> tuple[dict[int, object], list]:
    """Every agent's own consensus (AgentNode.agreement, agents/agreement.py) by `method` (ratio or exact) on
    q[i] (n, G, M), each in its own thread, over one Zenoh hub opened here at swarm.hub: ({agent: Consensus,
    or the exception it raised}, the nodes, for their counters). Threads still running after `timeout` s are
    left behind."""
    import threading

    from agents.node import AgentNode
    from bus.session import BusConfig, close_session, open_session

    session = open_session(BusConfig(hub=swarm.hub, serve_hub=True, listen=""))
    results: dict[int, object] = {}
    try:
        nodes = [AgentNode(i, graph, swarm) for i in range(graph.n)]
        for node in nodes:
            node.session = session
            node.declare(session)

        def run(node):
            try:
                results[node.i] = node.agreement.agree(0, q[node.i], swarm.tol, swarm.max_rounds, method=method)
            except Exception as exc:  # the caller's to report
                results[node.i] = exc

        threads = [threading.Thread(target=run, args=(node,)) for node in nodes]
        for th in threads:
            th.start()
        for th in threads:
            th.join(timeout)
    finally:
        close_session(session)
    return results, nodes
