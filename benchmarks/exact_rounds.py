"""Rounds and bytes of exact consensus (agents/exact_consensus.py) beside ratio consensus.

    nice python benchmarks/exact_rounds.py [--out benchmarks/results/exact_rounds.json]

Graphs: directed rings and random digraphs of in-degree ≈ 3 (the built-in "random": a Hamiltonian
cycle plus each other edge with p = 2/(N−1); seeds 0, 1, 2), N in 2 … 256. Per graph:

  diameter              D
  exact_rounds          plain exact consensus, the rounds until every node holds all N (max over nodes)
  exact_mean_rounds     its mean over nodes (each node stops at its own in-eccentricity)
  fixed_rule_rounds     the alternative rule, every node runs D rounds (= D)
  exact_bytes_per_node  what one node publishes in all, at G = 64, M = 10 (float32), the final payload included
  ratio_rounds          ratio consensus, stopping rule with window D, tol 1e-6, float64 (8, 10) scores
  ratio_bytes_per_node  ratio_rounds × one ratio payload (bus/wire.py `consensus`, G = 64, M = 10)

and, under loss (cumulative exact consensus, a drop rate per delivered copy, 5 fault seeds): the
rounds until every node is done (max and mean over nodes, worst and mean over seeds), the ticks until
every node has stopped lingering, the republishes, and the bytes a node publishes. JSON to --out
and one line per row to stdout.
"""
from __future__ import annotations

import argparse
import json
import os
import statistics
import sys
import time

import torch

ROOT = os.path.join(os.path.dirname(os.path.abspath(__file__)), "..")
sys.path[:0] = [ROOT]

from agents.graph import Graph, builtin_graph  # noqa: E402
from bus.wire import encode  # noqa: E402
from consensus_reference import ratio_consensus  # noqa: E402
from agents.exact_all import Faults, make_exact_nodes, run_exact  # noqa: E402

SIZES = (2, 8, 16, 32, 64, 128, 256)
ROWS, CLASSES = 64, 10  # what the bytes are for: G episodes of a batch × M classes


def graphs(n: int) -> list[tuple[str, int, Graph]]:
    out = [("directed_ring", 0, builtin_graph("directed-ring", n))]
    p = min(1.0, 2 / max(1, n - 1))
    out += [("random_indeg3", s, builtin_graph("random", n, seed=s, p=round(p, 6))) for s in (0, 1, 2)]
    return out


def ratio_payload_bytes() -> int:
    t = torch.zeros(ROWS, CLASSES, dtype=torch.float64)
    return len(encode("consensus", "run", 0, batch=0, round=0, sigma_y=t, sigma_z=torch.zeros((), dtype=torch.float64),
                      max=t, min=t, complete=True, done=False, converged=False, spread=0.0))


def scores(n: int, seed: int, rows: int = 8, dtype: torch.dtype = torch.float64) -> torch.Tensor:
    g = torch.Generator().manual_seed(seed)
    return torch.softmax(3 * torch.randn(n, rows, CLASSES, generator=g, dtype=torch.float64), -1).to(dtype)


def rounds_row(name: str, seed: int, graph: Graph, ratio_bytes: int) -> dict:
    n, d = graph.n, graph.diameter()
    nodes = make_exact_nodes(scores(n, seed, rows=2, dtype=torch.float32), graph)
    run = run_exact(nodes, graph, rows=ROWS, classes=CLASSES)
    assert all(node.converged for node in nodes) and run.rejected == 0
    t0 = time.perf_counter()
    ratio = ratio_consensus(scores(n, seed), graph, tol=1e-6, window=max(1, d), max_rounds=2_000_000)
    return {
        "graph": name, "seed": seed, "n": n, "edges": len(graph.edges), "diameter": d,
        "exact_rounds": max(node.rounds for node in nodes),
        "exact_mean_rounds": round(statistics.mean(node.rounds for node in nodes), 2),
        "fixed_rule_rounds": d,
        "exact_bytes_per_node": run.bytes // n,
        "ratio_rounds": ratio.rounds, "ratio_converged": ratio.converged,
        "ratio_bytes_per_node": ratio.rounds * ratio_bytes,
        "ratio_seconds": round(time.perf_counter() - t0, 2),
    }


def lossy_row(name: str, graph: Graph, drop: float, seeds: int = 5) -> dict:
    n = graph.n
    values = scores(n, 0, rows=2, dtype=torch.float32)
    done_max, done_mean, ticks, lingered, nbytes = [], [], [], [], []
    for s in range(seeds):
        nodes = make_exact_nodes(values, graph, cumulative=True, max_rounds=10_000)
        run = run_exact(nodes, graph, Faults(drop=drop, seed=s), rows=ROWS, classes=CLASSES)
        assert all(node.converged for node in nodes) and run.rejected == 0
        assert len({node.value.numpy().tobytes() for node in nodes}) == 1
        done_max.append(max(node.rounds for node in nodes))
        done_mean.append(statistics.mean(node.rounds for node in nodes))
        ticks.append(run.ticks)
        lingered.append(statistics.mean(node.lingered for node in nodes))
        nbytes.append(run.bytes / n)
    return {
        "graph": name, "n": n, "diameter": graph.diameter(), "drop": drop, "seeds": seeds,
        "done_rounds_max": max(done_max), "done_rounds_mean": round(statistics.mean(done_max), 2),
        "node_rounds_mean": round(statistics.mean(done_mean), 2),
        "ticks_until_all_quiet_mean": round(statistics.mean(ticks), 2),
        "republishes_mean": round(statistics.mean(lingered), 2),
        "bytes_per_node_mean": int(statistics.mean(nbytes)),
    }


def main() -> None:
    ap = argparse.ArgumentParser(description=__doc__.splitlines()[0])
    ap.add_argument("--out", default=os.path.join(ROOT, "benchmarks", "results", "exact_rounds.json"))
    args = ap.parse_args()
    torch.set_num_threads(1)
    ratio_bytes = ratio_payload_bytes()
    rows = []
    for n in SIZES:
        for name, seed, graph in graphs(n):
            rows.append(rounds_row(name, seed, graph, ratio_bytes))
            print(json.dumps(rows[-1]), flush=True)
    lossy = []
    for name, graph in (("directed_ring", builtin_graph("directed-ring", 16)),
                        ("directed_ring", builtin_graph("directed-ring", 64)),
                        ("random_indeg3", builtin_graph("random", 64, seed=0, p=round(2 / 63, 6)))):
        for drop in (0.0, 0.1, 0.3, 0.5):
            lossy.append(lossy_row(name, graph, drop))
            print(json.dumps(lossy[-1]), flush=True)
    with open(args.out, "w") as f:
        json.dump({"rows": ROWS, "classes": CLASSES, "ratio_payload_bytes": ratio_bytes,
                   "rounds": rows, "lossy_cumulative": lossy}, f, indent=1)
        f.write("\n")


if __name__ == "__main__":
    main()
