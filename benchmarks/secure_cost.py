"""The cost of secure mode: `maic swarm --eval` plain against `maic swarm --secure --eval`, same run.

Secure mode changes two things on the path of every message: mutual TLS on each link, and the
topology (every process a client of the router hub, which applies the access control, instead of
peers meshed directly). For each agent count: episodes/s with 64 episodes per message, and the
per-step latency with one episode per message (the message exchange on the critical path), plain
and secure runs interleaved so that load from elsewhere hits both alike. Medians over --repeat
runs; prints a markdown table and writes JSON.

    MAIC_DATA_DIR=... python benchmarks/secure_cost.py                      # 2 and 4 agents, ring
    MAIC_DATA_DIR=... python benchmarks/secure_cost.py --agents 2 --repeat 5

Every process uses one torch thread. The model is the shipped mnist-f4t7 (speed does not depend
on the weights).
"""
from __future__ import annotations

import argparse
import json
import statistics
import subprocess
import sys
import tempfile
import time
from pathlib import Path

ROOT = Path(__file__).resolve().parents[1]
FIELDS = ("episodes_per_s", "median_episodes_per_s", "step_ms", "median_step_ms", "exchange_ms", "median_exchange_ms",
          "consensus_ms")


def swarm_run(secure: bool, agents: int, graph: str, images: int, episodes: int, out: Path, k: int) -> dict:
    summary = out / f"{'secure' if secure else 'plain'}_{agents}_{episodes}_{k}.json"
    cmd = [sys.executable, "-m", "deploy.cli", "swarm", "--eval", "mnist-f4t7", "--agents", str(agents), "--graph", graph,
           "--test-subset", str(images), "--episodes", str(episodes), "--summary", str(summary), "--threads", "1"]
    cmd += ["--secure"] if secure else []
    t0 = time.perf_counter()
    proc = subprocess.run(cmd, cwd=ROOT, capture_output=True, text=True)
    if proc.returncode != 0:
        raise RuntimeError(f"{' '.join(cmd)} failed:\n{proc.stderr[-3000:]}")
    fig = json.loads(summary.read_text())
    fig["wall_s"] = time.perf_counter() - t0
    return fig


def measure(agents: int, graph: str, images: int, episodes: int, repeat: int, out: Path) -> dict:
    runs: dict[str, list[dict]] = {"plain": [], "secure": []}
    for k in range(repeat):
        for mode in ("plain", "secure"):  # interleaved
            runs[mode].append(swarm_run(mode == "secure", agents, graph, images, episodes, out, k))
    row = {"agents": agents, "graph": graph, "images": images, "episodes_per_msg": episodes, "repeat": repeat}
    for mode, figs in runs.items():
        for f in FIELDS + ("wall_s",):
            row[f"{mode}_{f}"] = statistics.median(x[f] for x in figs)
        assert all(x["failed_batches"] == 0 and x["disagreements"] == 0 for x in figs), figs
    return row


def table(rows: list[dict]) -> str:
    out = ["| agents | graph | episodes/msg | episodes/s plain | episodes/s secure | step ms plain | step ms secure | "
           "exchange ms plain | exchange ms secure |", "|---|---|---|---|---|---|---|---|---|"]
    for r in rows:
        out.append(f"| {r['agents']} | {r['graph']} | {r['episodes_per_msg']} | {r['plain_episodes_per_s']:.0f} | "
                   f"{r['secure_episodes_per_s']:.0f} | {r['plain_median_step_ms']:.2f} | {r['secure_median_step_ms']:.2f} | "
                   f"{r['plain_median_exchange_ms']:.2f} | {r['secure_median_exchange_ms']:.2f} |")
    return "\n".join(out)


def main() -> int:
    p = argparse.ArgumentParser(description=__doc__.split("\n\n")[0])
    p.add_argument("--agents", default="2,4", help="comma-separated agent counts (default: 2,4)")
    p.add_argument("--graph", default="ring", help="graph (default: ring)")
    p.add_argument("--images", type=int, default=512, help="test images for the throughput runs (default: 512)")
    p.add_argument("--latency-images", type=int, default=48, help="test images for the 1-episode-per-message runs (default: 48)")
    p.add_argument("--repeat", type=int, default=3, help="runs per mode and setting (default: 3)")
    p.add_argument("--out", default=str(ROOT / "benchmarks" / "results" / "secure_cost.json"), help="JSON output")
    args = p.parse_args()
    rows = []
    with tempfile.TemporaryDirectory() as tmp:
        for n in (int(a) for a in args.agents.split(",")):
            rows.append(measure(n, args.graph, args.images, 64, args.repeat, Path(tmp)))
            rows.append(measure(n, args.graph, args.latency_images, 1, args.repeat, Path(tmp)))
            print(table(rows[-2:]).splitlines()[-2:], file=sys.stderr, flush=True)
    Path(args.out).parent.mkdir(parents=True, exist_ok=True)
    Path(args.out).write_text(json.dumps({"command": " ".join(["python", "benchmarks/secure_cost.py"] + sys.argv[1:]),
                                          "rows": rows}, indent=1) + "\n")
    print(table(rows))
    return 0


if __name__ == "__main__":
    sys.exit(main())
