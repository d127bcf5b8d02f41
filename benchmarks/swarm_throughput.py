"""Swarm throughput and latency next to the in-process evaluator and a raw Zenoh ping-pong, same run.

For every agent count and graph: `maic swarm --eval` episodes/s (64 episodes per message unless
--episodes says otherwise) and the vectorized evaluator's episodes/s on the same images, network,
graph and batch size; consensus rounds to 1e-6 (from the swarm, and from the vectorized ratio
consensus on the same graph); per-step latency of a 2-agent swarm with 1 episode per message next
to the round trip of a raw Zenoh ping-pong between two processes with a payload of one step
message. Prints a markdown table and writes JSON.

    MAIC_DATA_DIR=... python benchmarks/swarm_throughput.py                     # 2,4,8,16 agents
    MAIC_DATA_DIR=... python benchmarks/swarm_throughput.py --agents 2,4 --images 256

All processes use one torch thread, and the evaluator too.
"""
from __future__ import annotations

import argparse
import json
import os
import statistics
import subprocess
import sys
import tempfile
import time
from pathlib import Path

from swarm_eval import swarm_eval

ROOT = Path(__file__).resolve().parents[1]
sys.path[:0] = [str(ROOT)]


def make_checkpoint(path: Path, agents: int) -> Path:
    """A seeded, untrained network in the core's checkpoint format (speed does not depend on training)."""
    import torch

    from agents.net import AgentNet
    from learner import checkpoint
    from learner.config import TrainConfig

    cfg = TrainConfig(agents=agents)
    torch.manual_seed(0)
    net = AgentNet(cfg.model_config(1, 28, 28, 10))
    return checkpoint.save(path, {"config": cfg.to_dict(), "model_config": net.cfg.to_dict(), "model": net.state_dict(),
                                  "weights_version": 0})


def swarm_run(ckpt: Path, agents: int, graph: str, images: int, episodes: int) -> dict:
    return swarm_eval(ckpt, agents, graph, images, "--episodes", str(episodes), "--threads", "1")[0]


def vectorized(ckpt: Path, agents: int, graph: str, images: int, episodes: int, tol: float = 1e-6) -> dict:
    """The in-process evaluator's episodes/s, and the consensus rounds the swarm's agents must run:
    vectorized ratio consensus on the very q_i of the same episodes (same graph, window, tol)."""
    import torch

    from agents.consensus import smallest_window
    from agents.data import load_dataset
    from agents.graph import load_graph
    from agents.consensus_all import ratio_consensus
    from learner.checkpoint import load_model
    from learner.config import TrainConfig
    from learner.evaluate import eval_poses, evaluate
    from learner.rollout import rollout

    torch.set_num_threads(1)
    net, data = load_model(ckpt)
    cfg = TrainConfig.from_dict(data["config"])
    wcfg = cfg.world_config()
    test = load_dataset("mnist", False, download=False).subset(images)
    g = load_graph(graph, agents)
    mix = g.mix_matrix()
    evaluate(net, test.images[:episodes], test.labels[:episodes], mix, wcfg, agents, "greedy", batch=episodes)  # warm-up
    poses0 = eval_poses(wcfg, len(test), agents, 28, 28, 0)
    times = []
    t0 = time.perf_counter()
    for start in range(0, len(test), episodes):  # evaluate(..., batch=episodes), one batch at a time for the median
        t = time.perf_counter()
        evaluate(net, test.images[start:start + episodes], test.labels[start:start + episodes], mix, wcfg, agents,
                 "greedy", batch=episodes, poses0=poses0[start:start + episodes])
        times.append(time.perf_counter() - t)
    eps = len(test) / (time.perf_counter() - t0)
    median_eps = min(episodes, len(test)) / statistics.median(times)
    rounds = []
    with torch.no_grad():
        for start in range(0, len(test), episodes):
            out = rollout(net, test.images[start:start + episodes], poses0[start:start + episodes, None], mix, wcfg, "greedy")
            q = out.q[:, 0].permute(1, 0, 2).double()  # (N, B, M): what the N agents hold
            rounds.append(ratio_consensus(q, g, tol=tol, window=smallest_window(g)).rounds)
    return {"episodes_per_s": eps, "median_episodes_per_s": median_eps, "rounds": sum(rounds) / len(rounds)}


def consensus_rounds(agents: int, graph: str, tol: float = 1e-6) -> int:
    """Rounds from standard-normal q (64 × 10 per agent): the graph's own figure, whatever the network."""
    import torch

    from agents.consensus import smallest_window
    from agents.graph import load_graph
    from agents.consensus_all import ratio_consensus

    g = load_graph(graph, agents)
    q = torch.randn(agents, 64, 10, generator=torch.Generator().manual_seed(0), dtype=torch.float64)
    return ratio_consensus(q, g, tol=tol, window=smallest_window(g)).rounds


def step_compute_ms(rows: int, steps: int = 50) -> float:
    """One agent's step loop body without the bus (observe, perceive, step, log_softmax, argmax, move)."""
    import torch

    from agents import step as agent_step
    from agents import world
    from agents.config import ModelConfig
    from agents.net import AgentNet

    torch.set_num_threads(1)
    torch.manual_seed(0)
    net = AgentNet(ModelConfig()).eval()
    images, idx = torch.rand(rows, 1, 28, 28), torch.arange(rows)
    pose = torch.full((rows, 2), 12, dtype=torch.long)
    mix = torch.ones(1, 1)
    with torch.inference_mode():
        state, inbox = agent_step.initial_state(rows, 64), agent_step.zero_inbox(rows, 1, 12)
        t0 = 0.0
        for t in range(steps + 5):
            if t == 5:
                t0 = time.perf_counter()
            obs = world.observe(images, idx, pose, 4)
            out = agent_step.step(net, state, agent_step.perceive(net, obs, world.normalise_pose(pose, 28, 28, 4)), inbox, mix)
            state, inbox = out.state, out.message.view(rows, 1, 12)
            a = torch.log_softmax(out.logits, 1).argmax(1)
            pose = world.move(pose, a, 4, 28, 28, 4)
    return 1e3 * (time.perf_counter() - t0) / steps


# --------------------------------------------------------------------------- raw ping-pong


def pingpong_child(role: str, hub: str, size: int, count: int) -> None:
    """One side of the ping-pong: the same session config, publisher options and msgpack as the swarm."""
    import queue

    import torch
    import zenoh

    from bus import wire
    from bus.session import BusConfig, close_session, open_session

    s = open_session(BusConfig(hub=hub))
    inbox: queue.Queue = queue.Queue()
    me, other = ("a", "b") if role == "a" else ("b", "a")
    try:
        sub = s.declare_subscriber(f"pp/{me}", lambda smp: inbox.put(smp.payload.to_bytes()))
        pub = s.declare_publisher(f"pp/{other}", congestion_control=zenoh.CongestionControl.BLOCK, express=True)
        token = s.liveliness().declare_token(f"pp/alive/{me}")  # kept: a dropped token is undeclared
        seen = []
        watch = s.liveliness().declare_subscriber(f"pp/alive/{other}", lambda smp: seen.append(1), history=True)
        deadline = time.monotonic() + 30
        while not seen:
            if time.monotonic() > deadline:
                raise RuntimeError(f"ping-pong {role}: the other side never showed up")
            time.sleep(0.01)
        time.sleep(0.2)
        payload = wire.encode("msg", "pp", 0, batch=0, step=0, message=torch.zeros(size, 12))
        if role == "a":
            rtts = []
            for _ in range(count):
                t = time.perf_counter()
                pub.put(payload)
                wire.decode("msg", inbox.get(timeout=10))
                rtts.append(time.perf_counter() - t)
            pub.put(b"stop")
            rtts.sort()
            print(json.dumps({"median_ms": 1e3 * rtts[len(rtts) // 2], "p90_ms": 1e3 * rtts[int(0.9 * len(rtts))]}))
        else:
            while True:
                raw = inbox.get(timeout=60)
                if raw == b"stop":
                    break
                wire.decode("msg", raw)
                pub.put(raw)
        del sub, token, watch
    finally:
        close_session(s)
        sys.stdout.flush()
        os._exit(0)


def pingpong(size: int, count: int = 2000) -> dict:
    from bus.session import BusConfig, close_session, free_port, open_session

    hub = f"tcp/127.0.0.1:{free_port()}"
    session = open_session(BusConfig(hub=hub, serve_hub=True, listen=""))
    try:
        me = [sys.executable, __file__, "--pingpong-child"]
        b = subprocess.Popen(me + ["b", hub, str(size), str(count)], cwd=ROOT)
        try:
            a = subprocess.run(me + ["a", hub, str(size), str(count)], cwd=ROOT, capture_output=True, text=True, timeout=120)
            b.wait(60)
        finally:
            if b.poll() is None:
                b.kill()
                b.wait()
        return json.loads(a.stdout.strip().splitlines()[-1])
    finally:
        close_session(session)


# ------------------------------------------------------------------------------------ main


def main() -> None:
    if len(sys.argv) > 1 and sys.argv[1] == "--pingpong-child":
        role, hub, size, count = sys.argv[2:6]
        pingpong_child(role, hub, int(size), int(count))
        return
    p = argparse.ArgumentParser(description=__doc__, formatter_class=argparse.RawDescriptionHelpFormatter)
    p.add_argument("--agents", default="2,4,8,16", help="agent counts")
    p.add_argument("--graphs", default="ring,complete", help="graphs (built-in names)")
    p.add_argument("--images", type=int, default=1024, help="test images per swarm run")
    p.add_argument("--episodes", type=int, default=64, help="episodes per message (per batch)")
    p.add_argument("--out", default="benchmarks/results/swarm_throughput.json", help="JSON output")
    args = p.parse_args()
    out = ROOT / args.out
    out.parent.mkdir(parents=True, exist_ok=True)
    tmp = Path(tempfile.mkdtemp(prefix="maic-bench-"))
    rows = []
    ckpt = make_checkpoint(tmp / "bench.pt", 2)
    started = time.perf_counter()
    for graph in args.graphs.split(","):
        for n in (int(a) for a in args.agents.split(",")):
            fig = swarm_run(ckpt, n, graph, args.images, args.episodes)
            vec = vectorized(ckpt, n, graph, args.images, args.episodes)
            row = {"graph": graph, "agents": n, "episodes_per_msg": args.episodes, "swarm_eps": fig["episodes_per_s"],
                   "vectorized_eps": vec["episodes_per_s"], "ratio": vec["episodes_per_s"] / fig["episodes_per_s"],
                   "swarm_eps_median": fig["median_episodes_per_s"], "vectorized_eps_median": vec["median_episodes_per_s"],
                   "ratio_median": vec["median_episodes_per_s"] / fig["median_episodes_per_s"],
                   "step_ms": fig["step_ms"], "exchange_ms": fig["exchange_ms"], "consensus_ms": fig["consensus_ms"],
                   "swarm_rounds": fig["consensus_rounds"], "vectorized_rounds": vec["rounds"],
                   "random_q_rounds": consensus_rounds(n, graph), "wall_s": fig["wall_s"]}
            rows.append(row)
            print(json.dumps(row), flush=True)
    latency = swarm_run(ckpt, 2, "complete", 256, 1)
    ping1 = pingpong(1)
    ping64 = pingpong(args.episodes)
    compute = {"1": step_compute_ms(1), str(args.episodes): step_compute_ms(args.episodes)}
    result = {"rows": rows, "latency_1_episode": {k: latency[k] for k in ("step_ms", "exchange_ms", "median_step_ms",
                                                                           "median_exchange_ms", "batch_ms", "episodes_per_s")},
              "pingpong_1_row_ms": ping1, "pingpong_64_rows_ms": ping64, "step_compute_ms": compute,
              "load_average": os.getloadavg(), "seconds": time.perf_counter() - started,
              "command": " ".join(["python", "benchmarks/swarm_throughput.py", *sys.argv[1:]])}
    out.write_text(json.dumps(result, indent=1) + "\n")

    print("\n| graph | N | swarm episodes/s | vectorized episodes/s | vectorized / swarm | same, medians over batches | "
          "step ms | waiting ms/step | consensus rounds to 1e-6: swarm / vectorized (same q) / random q | consensus ms/batch |")
    print("|---|---|---|---|---|---|---|---|---|---|")
    for r in rows:
        print(f"| {r['graph']} | {r['agents']} | {r['swarm_eps']:.0f} | {r['vectorized_eps']:.0f} | {r['ratio']:.2f}× | "
              f"{r['swarm_eps_median']:.0f} / {r['vectorized_eps_median']:.0f} = {r['ratio_median']:.2f}× | "
              f"{r['step_ms']:.2f} | {r['exchange_ms']:.2f} | {r['swarm_rounds']:.1f} / {r['vectorized_rounds']:.1f} / "
              f"{r['random_q_rounds']} | {r['consensus_ms']:.1f} |")
    lat = result["latency_1_episode"]
    print(f"\nper-step latency, 2 agents, 1 episode per message: {lat['step_ms']:.3f} ms per step "
          f"({lat['exchange_ms']:.3f} ms of it waiting for the other agent's message); medians over batches: "
          f"{lat['median_step_ms']:.3f} ms ({lat['median_exchange_ms']:.3f} ms waiting)")
    print(f"the step loop's compute alone (no bus, in-process): {compute['1']:.3f} ms per step for 1 row, "
          f"{compute[str(args.episodes)]:.3f} ms for {args.episodes} rows")
    print(f"raw Zenoh ping-pong round trip, 1-row message: median {ping1['median_ms']:.3f} ms (p90 {ping1['p90_ms']:.3f}); "
          f"{args.episodes}-row message: median {ping64['median_ms']:.3f} ms")
    print(f"\n{out} ({result['seconds']:.0f} s; load average {', '.join(f'{x:.1f}' for x in result['load_average'])})")


if __name__ == "__main__":
    main()
