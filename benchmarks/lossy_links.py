"""Lossy links: test accuracy, agreement and consensus rounds of the swarm against the drop rate.

For each graph (directed ring and complete graph of 4 agents) and drop rate (0, 5, 10, 20, 30 %):
  - `maic swarm --eval MODEL --robust --msg-wait W --round-wait W' --faults drop=P,seed=S` on the first --images
    test images: accuracy, episodes on which the agents disagree, failed batches, consensus rounds
    per batch, step messages and consensus payloads given up on (the agents' log lines);
  - consensus alone (agents/agreement.py's agree, every AgentNode in a thread over one hub) on
    random (64, 10) scores: rounds to stop, max |r_i - exact mean|, one class at every agent.
Plus `maic eval`'s accuracy on the same images (learner.evaluate) and the plain swarm without
faults, for reference. Writes benchmarks/results/lossy_links.json and docs/lossy_links.png.

    MAIC_DATA_DIR=... python benchmarks/lossy_links.py [--images 1000] [--msg-wait 0.1] [--round-wait 0.02]
"""
from __future__ import annotations

import argparse
import json
import os
import re
import sys
import time
from pathlib import Path

from swarm_eval import swarm_eval

import torch

ROOT = Path(__file__).resolve().parents[1]
sys.path[:0] = [str(ROOT)]
DROPS = (0.0, 0.05, 0.1, 0.2, 0.3)
GRAPHS = ("directed-ring", "complete")


def swarm_row(model: str, graph: str, images: int, extra: list[str]) -> dict:
    fig, log = swarm_eval(model, 4, graph, images, *extra)
    lost = [tuple(map(int, m)) for m in re.findall(r"(\d+) step messages \(replaced by \w+\), (\d+) consensus payloads", log)]
    dropped = [int(m) for m in re.findall(r"faults \S+: dropped (\d+)", log)]
    return {"graph": graph, "args": " ".join(extra), "accuracy": fig["accuracy"], "disagreements": fig["disagreements"],
            "agreement": 1 - fig["disagreements"] / fig["episodes"], "failed_batches": fig["failed_batches"],
            "consensus_rounds": fig["consensus_rounds"], "episodes_per_s": fig["episodes_per_s"],
            "lost_step_messages": sum(a for a, _ in lost), "lost_consensus_payloads": sum(b for _, b in lost),
            "injected_drops": sum(dropped), "seconds": fig["wall_s"]}


def consensus_row(graph_name: str, drop: float, msg_wait: float, seed: int) -> dict:
    from agents.consensus_all import agree_over_bus
    from agents.graph import load_graph
    from agents.swarm_config import SwarmConfig
    from bus.session import free_port

    graph = load_graph(graph_name, 4)
    q = torch.softmax(3 * torch.randn(4, 64, 10, generator=torch.Generator().manual_seed(seed)), -1)
    swarm = SwarmConfig(run="bench", hub=f"tcp/127.0.0.1:{free_port()}", robust=True, msg_wait=msg_wait,
                        faults=f"drop={drop},seed={seed}").validate()
    t0 = time.monotonic()
    out, _ = agree_over_bus(graph, q, swarm, 120)
    seconds = time.monotonic() - t0
    failed = [r for r in out.values() if isinstance(r, Exception)]
    if failed or len(out) < 4:
        raise RuntimeError(f"consensus on {graph_name} at drop {drop}: {failed or 'an agent did not finish'}")
    mean = q.double().mean(0)
    return {"graph": graph_name, "drop": drop, "seed": seed, "rounds": [out[i].rounds for i in range(4)],
            "max_error": max(float((out[i].value - mean).abs().max()) for i in range(4)),
            "one_class": all(torch.equal(out[i].classes, out[0].classes) for i in range(4)),
            "exact_class": torch.equal(out[0].classes, mean.argmax(-1)), "converged": all(out[i].converged for i in range(4)),
            "seconds": seconds}


def figure(rows: list[dict], cons: list[dict], reference: dict, path: Path) -> None:
    import matplotlib

    matplotlib.use("Agg")
    import matplotlib.pyplot as plt

    fig, ax = plt.subplots(1, 3, figsize=(13, 3.8))
    for g, marker in zip(reference, "os"):
        sw = [r for r in rows if r["graph"] == g and "drop" in r]
        x = [100 * r["drop"] for r in sw]
        ax[0].plot(x, [100 * r["accuracy"] for r in sw], marker=marker, label=f"swarm, {g}")
        ax[0].axhline(100 * reference[g], ls=":", color="C0" if marker == "o" else "C1", label=f"maic eval, {g}")
        ax[1].plot(x, [100 * r["agreement"] for r in sw], marker=marker, label=g)
        ax[2].plot(x, [r["consensus_rounds"] for r in sw], marker=marker, label=f"swarm, {g}")
        c = [r for r in cons if r["graph"] == g]
        ax[2].plot([100 * r["drop"] for r in c], [max(r["rounds"]) for r in c], marker=marker, ls="--", label=f"consensus alone, {g}")
    ax[0].set(xlabel="drop rate (%)", ylabel="test accuracy (%)", title="accuracy")
    ax[1].set(xlabel="drop rate (%)", ylabel="episodes with one class (%)", title="agreement", ylim=(90, 100.5))
    ax[2].set(xlabel="drop rate (%)", ylabel="rounds per batch", title="consensus rounds", yscale="log")
    for a in ax:
        a.grid(alpha=0.3)
        a.legend(fontsize=7)
    fig.tight_layout()
    fig.savefig(path, dpi=110)


def main() -> None:
    ap = argparse.ArgumentParser(description=__doc__.splitlines()[0])
    ap.add_argument("--images", type=int, default=1000)
    ap.add_argument("--model", default=str(ROOT / "models" / "mnist-f4t7.pt"))
    ap.add_argument("--msg-wait", type=float, default=0.1)
    ap.add_argument("--round-wait", type=float, default=0.02)
    ap.add_argument("--seed", type=int, default=3)
    ap.add_argument("--substitute", default="zeros", choices=("zeros", "last"), help="--msg-substitute of the sweep")
    ap.add_argument("--drops", default=",".join(map(str, DROPS)), help="drop rates, comma-separated")
    ap.add_argument("--graphs", default=",".join(GRAPHS))
    ap.add_argument("--out", default=str(ROOT / "benchmarks" / "results" / "lossy_links.json"))
    ap.add_argument("--figure", default=str(ROOT / "docs" / "lossy_links.png"), help="'' for none")
    args = ap.parse_args()
    drops, graphs = [float(x) for x in args.drops.split(",")], args.graphs.split(",")
    os.environ.setdefault("PYTHONPATH", str(ROOT))
    from agents.data import load_dataset
    from agents.graph import load_graph
    from learner.checkpoint import load_model
    from learner.config import TrainConfig
    from learner.evaluate import evaluate

    net, data = load_model(args.model)
    cfg = TrainConfig.from_dict(data["config"])
    test = load_dataset("mnist", False, os.environ.get("MAIC_DATA_DIR", cfg.data_dir), download=False)
    images, labels = test.images[: args.images], test.labels[: args.images]
    reference = {g: evaluate(net, images, labels, load_graph(g, 4).mix_matrix(), cfg.world_config(), 4, "greedy", seed=0,
                             communicate=cfg.communicate).accuracy for g in graphs}
    rows, cons = [], []
    for g in graphs:
        rows.append({**swarm_row(args.model, g, args.images, []), "drop": None, "mode": "plain, no faults"})
        print(json.dumps(rows[-1]), flush=True)
        for p in drops:
            extra = ["--robust", "--msg-wait", str(args.msg_wait), "--round-wait", str(args.round_wait), "--faults", f"drop={p},seed={args.seed}",
                     "--msg-substitute", args.substitute]
            rows.append({**swarm_row(args.model, g, args.images, extra), "drop": p, "mode": "robust"})
            print(json.dumps(rows[-1]), flush=True)
            cons.append(consensus_row(g, p, args.round_wait, args.seed))
            print(json.dumps(cons[-1]), flush=True)
    g = graphs[0]
    extra = ["--robust", "--msg-wait", str(args.msg_wait), "--round-wait", str(args.round_wait), "--faults", f"drop=0.3,seed={args.seed}",
             "--msg-substitute", "last" if args.substitute == "zeros" else "zeros"]
    rows.append({**swarm_row(args.model, g, args.images, extra), "drop": 0.3, "mode": "robust, the other substitute"})
    print(json.dumps(rows[-1]), flush=True)
    plain_rows = [r for r in rows if r["drop"] is None]
    sweep = [r for r in rows if r["drop"] is not None and r["mode"] == "robust"]
    if args.figure:
        figure(sweep, cons, reference, Path(args.figure))
    Path(args.out).write_text(json.dumps({"images": args.images, "model": Path(args.model).name, "msg_wait": args.msg_wait, "round_wait": args.round_wait,
                                          "seed": args.seed, "substitute": args.substitute, "maic_eval_accuracy": reference, "swarm": rows,
                                          "plain": plain_rows, "consensus_alone": cons}, indent=1) + "\n")
    print(f"wrote {args.out} {args.figure}")


if __name__ == "__main__":
    main()
