"""The swarm at scale: start-up, memory, throughput and consensus of `maic swarm --eval` from 2 to 256 agents.

For every agent count N, graph (a directed ring, and a random strongly connected digraph of in-degree
≈ 3: a Hamiltonian cycle plus each other edge with p = 2/(N−2)) and consensus (ratio, exact), one
`maic swarm --eval MODEL` run, measured from outside while it runs:
  ready_s        seconds from `maic swarm` until the last agent logged "agent i of N up" (its session
                 is open and its subscribers declared);
  peak_pss_mb    the peak of the summed PSS of the swarm's process tree (supervisor, fork server,
                 world, learner, agents), read from /proc/PID/smaps_rollup every 0.5 s (PSS splits
                 shared pages among the processes that share them, so the sum is the memory used);
  sockets        the most sockets the tree held at once (a mesh of peers holds ~N² of them, a star ~N);
  hub_cpu_s      CPU seconds of the supervisor, which hosts the hub (routing, in client mode);
  cpu_s          CPU seconds of the whole tree (sampled: a process's last 0.5 s may be missed), so that
                 cpu_s / (2 cores × wall_s) tells whether a run was bound by the cores or by waiting;
and from the world's summary: episodes/s, ms per step (waiting included), consensus rounds and ms
per batch. Beside each swarm row, the in-process evaluator (learner/evaluate.py) on the same model,
images, N and graph, timed in this process at one thread: episodes/s and the ratio.

    MAIC_DATA_DIR=... python benchmarks/swarm_scale.py --agents 2,8,16,32,64 --images 256
    MAIC_DATA_DIR=... python benchmarks/swarm_scale.py --agents 128,256 --graphs random --consensus exact \
        --images 128 --json benchmarks/results/swarm_scale.jsonl --plot docs/swarm_scale.png

Rows are appended to --json as JSON lines (one run each, with the command's options), a markdown
table goes to stdout, --plot draws episodes/s and peak PSS against N from every row in --json.
"""
from __future__ import annotations

import argparse
import json
import os
import re
import subprocess
import sys
import tempfile
import threading
import time
from pathlib import Path

ROOT = Path(__file__).resolve().parents[1]


def graph_spec(kind: str, n: int) -> str:
    if kind == "directed-ring" or n < 4:
        return "directed-ring"
    return f"random:p={2 / (n - 2):.4f},seed=1"


# ------------------------------------------------------------------------------ the process tree


def _parents() -> dict[int, int]:
    out = {}
    for d in os.listdir("/proc"):
        if d.isdigit():
            try:
                out[int(d)] = int(Path(f"/proc/{d}/stat").read_text().rsplit(")", 1)[1].split()[1])
            except (OSError, IndexError, ValueError):
                pass
    return out


def tree(root: int) -> set[int]:
    """`root` and every process below it."""
    parents, found, grew = _parents(), {root}, True
    while grew:
        grew = False
        for pid, ppid in parents.items():
            if ppid in found and pid not in found:
                found.add(pid)
                grew = True
    return found


def pss_mb(pid: int) -> float:
    from deploy.capacity import smaps_mb

    return smaps_mb(pid).get("Pss", 0.0)


def sockets(pid: int) -> int:
    try:
        return sum(1 for fd in os.listdir(f"/proc/{pid}/fd") if os.readlink(f"/proc/{pid}/fd/{fd}").startswith("socket:"))
    except OSError:
        return 0


def cpu_s(pid: int) -> float:
    try:
        fields = Path(f"/proc/{pid}/stat").read_text().rsplit(")", 1)[1].split()
        return (int(fields[11]) + int(fields[12])) / os.sysconf("SC_CLK_TCK")
    except (OSError, IndexError, ValueError):
        return 0.0


# ------------------------------------------------------------------------------------ one swarm


def run_swarm(model: str, n: int, graph: str, images: int, consensus: str, extra: list[str], timeout: float) -> dict:
    """One measured `maic swarm --eval` (see the module docstring)."""
    # long because: start, sample while it runs, read the log and the summary: one run's measurement, kept whole
    with tempfile.TemporaryDirectory(prefix="maic-scale-") as tmp:
        summary = Path(tmp) / "summary.json"
        cmd = [sys.executable, "-m", "deploy.cli", "swarm", "--eval", model, "--agents", str(n), "--graph", graph,
               "--test-subset", str(images), "--threads", "1", "--consensus", consensus, "--summary", str(summary), *extra]
        t0 = time.monotonic()
        proc = subprocess.Popen(cmd, cwd=ROOT, stdout=subprocess.DEVNULL, stderr=subprocess.PIPE, text=True)
        lines: list[tuple[float, str]] = []

        def read() -> None:
            for line in proc.stderr:
                lines.append((time.monotonic() - t0, line.rstrip()))

        reader = threading.Thread(target=read, daemon=True)
        reader.start()
        peak, peak_sockets, hub_cpu = 0.0, 0, 0.0
        cpu: dict[int, float] = {}  # the last CPU seconds seen of every process of the tree
        while proc.poll() is None:
            if time.monotonic() - t0 > timeout:
                proc.terminate()
                proc.wait(30)
                break
            pids = tree(proc.pid)
            peak = max(peak, sum(pss_mb(p) for p in pids))
            peak_sockets = max(peak_sockets, sum(sockets(p) for p in pids))
            hub_cpu = max(hub_cpu, cpu_s(proc.pid))
            cpu.update({p: max(cpu.get(p, 0.0), cpu_s(p)) for p in pids})
            time.sleep(0.5)
        reader.join(5)
        wall = time.monotonic() - t0
        ups = [t for t, line in lines if re.search(r"agent \d+ of \d+ up", line)]
        row = {"agents": n, "graph": graph, "consensus": consensus, "images": images, "rc": proc.returncode,
               "wall_s": wall, "ready_s": max(ups) if len(ups) == n else None, "agents_up": len(ups),
               "peak_pss_mb": peak, "sockets": peak_sockets, "hub_cpu_s": hub_cpu, "cpu_s": sum(cpu.values()),
               "extra": extra}
        if proc.returncode == 0 and summary.is_file():
            fig = json.loads(summary.read_text())
            row.update({k: fig.get(k) for k in ("accuracy", "episodes_per_s", "median_episodes_per_s", "step_ms",
                                                "exchange_ms", "consensus_rounds", "consensus_ms", "failed_batches",
                                                "disagreements")})
        else:
            row["error"] = "\n".join(line for _, line in lines[-8:])
        return row


def in_process(model: str, n: int, graph: str, images: int, episodes: int = 64) -> float:
    """The vectorized evaluator's episodes/s on the same images, N and graph, one thread, batches of `episodes`."""
    import torch

    from agents.data import load_dataset
    from agents.graph import load_graph
    from learner.checkpoint import load_model
    from learner.config import TrainConfig
    from learner.evaluate import evaluate
    from learner.models import resolve_model

    torch.set_num_threads(1)
    net, data = load_model(resolve_model(model))
    cfg = TrainConfig.from_dict(data["config"])
    test = load_dataset("mnist", False, download=False).subset(images)
    mix = load_graph(graph, n).mix_matrix()
    evaluate(net, test.images[:episodes], test.labels[:episodes], mix, cfg.world_config(), n, "greedy", batch=episodes)
    t0 = time.perf_counter()
    evaluate(net, test.images, test.labels, mix, cfg.world_config(), n, "greedy", batch=episodes)
    return len(test) / (time.perf_counter() - t0)


# ------------------------------------------------------------------------------------ reporting


def table(rows: list[dict]) -> str:
    head = ("| N | graph | consensus | ready s | peak PSS MB | sockets | episodes/s | in-process | ratio | ms/step "
            "| rounds | consensus ms | hub CPU s |")
    out = [head, "|" + "---|" * (head.count("|") - 1)]
    for r in rows:
        def f(k, fmt="{:.1f}"):
            return fmt.format(r[k]) if r.get(k) is not None else "–"
        ratio = (f"{r['episodes_per_s'] / r['in_process_episodes_per_s']:.2f}"
                 if r.get("episodes_per_s") and r.get("in_process_episodes_per_s") else "–")
        out.append(f"| {r['agents']} | {r['graph']} | {r['consensus']} | {f('ready_s')} | {f('peak_pss_mb', '{:.0f}')} | "
                   f"{r['sockets']} | {f('episodes_per_s')} | {f('in_process_episodes_per_s', '{:.0f}')} | {ratio} | "
                   f"{f('step_ms')} | {f('consensus_rounds')} | {f('consensus_ms', '{:.0f}')} | {f('hub_cpu_s')} |"
                   + ("" if r["rc"] == 0 else f" failed: {r.get('error', '')[-120:]!r}"))
    return "\n".join(out)


def plot(path: Path, rows: list[dict]) -> None:
    import matplotlib

    matplotlib.use("Agg")
    import matplotlib.pyplot as plt

    fig, (a, b) = plt.subplots(1, 2, figsize=(11, 4))
    for key in sorted({(r["graph"].split(":")[0], r["consensus"]) for r in rows}):
        pts = sorted((r["agents"], r) for r in rows if (r["graph"].split(":")[0], r["consensus"]) == key and r["rc"] == 0)
        if not pts:
            continue
        a.plot([n for n, _ in pts], [r["episodes_per_s"] for _, r in pts], "o-", label=f"{key[0]}, {key[1]}")
        b.plot([n for n, _ in pts], [r["peak_pss_mb"] / 1024 for _, r in pts], "o-", label=f"{key[0]}, {key[1]}")
    for ax, title in ((a, "episodes/s (maic swarm --eval)"), (b, "peak summed PSS (GB)")):
        ax.set_xscale("log", base=2)
        ax.set_xlabel("agents (OS processes)")
        ax.set_title(title)
        ax.grid(alpha=0.3)
        ax.legend(fontsize=8)
    a.set_yscale("log")
    fig.tight_layout()
    fig.savefig(path, dpi=110)


def main() -> int:
    p = argparse.ArgumentParser(description=__doc__, formatter_class=argparse.RawDescriptionHelpFormatter)
    p.add_argument("--model", default="mnist-f4t7", help="a checkpoint or a shipped model's name")
    p.add_argument("--agents", default="2,8,16,32,64,128,256")
    p.add_argument("--graphs", default="directed-ring,random")
    p.add_argument("--consensus", default="ratio,exact")
    p.add_argument("--images", type=int, default=256, help="test images per run (batches of 64 episodes)")
    p.add_argument("--timeout", type=float, default=900, help="seconds a run may take")
    p.add_argument("--extra", default="", help="more `maic swarm` flags, space-separated (e.g. '--zenoh-mode client')")
    p.add_argument("--json", default="", help="append the rows here")
    p.add_argument("--plot", default="", help="draw every row of --json into this PNG")
    args = p.parse_args()
    rows = []
    for n in map(int, args.agents.split(",")):
        for kind in args.graphs.split(","):
            graph = graph_spec(kind, n)
            if any(r["agents"] == n and r["graph"] == graph for r in rows) and kind != "directed-ring":
                continue  # N < 4: the random graph is the ring
            evaluator = in_process(args.model, n, graph, args.images)
            for consensus in args.consensus.split(","):
                row = run_swarm(args.model, n, graph, args.images, consensus, args.extra.split(), args.timeout)
                row["in_process_episodes_per_s"] = evaluator
                row["when"] = time.strftime("%Y-%m-%d %H:%M")
                row["load"] = os.getloadavg()[0]
                rows.append(row)
                print(json.dumps(row), file=sys.stderr, flush=True)
                if args.json:
                    with open(args.json, "a") as fh:
                        fh.write(json.dumps(row) + "\n")
    print(table(rows))
    if args.plot:
        every = [json.loads(line) for line in Path(args.json).read_text().splitlines()] if args.json else rows
        plot(Path(args.plot), every)
    return 0


if __name__ == "__main__":
    sys.exit(main())
