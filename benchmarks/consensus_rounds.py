"""Rounds of ratio consensus to reach tol on complete / ring / directed-ring graphs (docs/CONSENSUS.md).

    python benchmarks/consensus_rounds.py [--tol 1e-6] [--seed 0]

One JSON line per (graph, n):
  stop_rounds       rounds ratio_consensus runs with the default window D = n (stopping rule)
  stop_rounds_diam  the same with the tightest window D = diameter
  exact_rounds      first round k at which every node is within tol of the true mean (an oracle
                    that no node can evaluate; the stopping rule certifies it later, at a check)
"""
from __future__ import annotations

import argparse
import json
import os
import sys

import torch

ROOT = os.path.join(os.path.dirname(os.path.abspath(__file__)), "..")
sys.path[:0] = [ROOT]

from agents.consensus_all import mixing_matrix, ratio_consensus  # noqa: E402
from agents.graph import Graph, builtin_graph  # noqa: E402

GRAPHS = (("complete", "complete"), ("ring", "ring"), ("directed_ring", "directed-ring"))  # (printed, built-in)


def exact_rounds(q: torch.Tensor, graph: Graph, tol: float, cap: int = 100_000) -> int:
    w = mixing_matrix(graph, q.dtype)
    mean = q.mean(0)
    y, z = q.reshape(graph.n, -1), torch.ones(graph.n, 1, dtype=q.dtype)
    for k in range(cap + 1):
        if float(((y / z) - mean.reshape(1, -1)).abs().max()) < tol:
            return k
        y, z = w @ y, w @ z
    return -1


def main() -> None:
    ap = argparse.ArgumentParser(description=__doc__.splitlines()[0])
    ap.add_argument("--tol", type=float, default=1e-6)
    ap.add_argument("--seed", type=int, default=0)
    ap.add_argument("--rows", type=int, default=8)
    ap.add_argument("--classes", type=int, default=10)
    args = ap.parse_args()
    torch.set_num_threads(1)
    g = torch.Generator().manual_seed(args.seed)
    for name, builtin in GRAPHS:
        for n in (2, 4, 8, 16):
            graph = builtin_graph(builtin, n)
            q = torch.softmax(3 * torch.randn(n, args.rows, args.classes, generator=g, dtype=torch.float64), -1)
            d = graph.diameter()
            res = ratio_consensus(q, graph, tol=args.tol)
            tight = ratio_consensus(q, graph, tol=args.tol, window=d)
            err = float((res.value - q.mean(0)).abs().max())
            print(json.dumps({
                "graph": name, "n": n, "diameter": d, "tol": args.tol,
                "stop_rounds": res.rounds, "stop_rounds_diam": tight.rounds,
                "exact_rounds": exact_rounds(q, graph, args.tol),
                "converged": res.converged and tight.converged, "max_error": err,
            }), flush=True)


if __name__ == "__main__":
    main()
