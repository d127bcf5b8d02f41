"""What `maic watch` and the per-step trace cost a running swarm, same run, conditions alternated.

A 2-agent `maic swarm --eval` on the shipped model, repeated in three conditions, in turn:
  plain     --trace 0, nobody watching                       (the swarm without the watcher)
  traced    --trace N (default 4), nobody watching            (what the trace costs on the step loop)
  watched   --trace N, `maic watch` attached on the same hub, with a page's WebSocket reading events
For each: the world's episodes/s (median over repeats) and its ms per step. Also the payload
sizes that decided where the watcher takes the pixels from (a trace at step 0 carries the
traced images; the `episodes` payload carries the whole batch). Prints a table, writes JSON.

    MAIC_DATA_DIR=... python benchmarks/watch_overhead.py [--repeats 3] [--images 3000] [--trace 4]
"""
from __future__ import annotations

import argparse
import asyncio
import json
import os
import resource
import statistics
import subprocess
import sys
import threading
import time
from pathlib import Path

from swarm_eval import swarm_eval

ROOT = Path(__file__).resolve().parents[1]
sys.path[:0] = [str(ROOT)]


def payload_sizes(trace: int) -> dict[str, int]:
    """Bytes of an `episodes` payload of 64 MNIST images and of trace payloads (2 agents, T=7)."""
    import torch

    from bus import wire

    B, N, M = 64, 2, 10
    images = torch.rand(B, 1, 28, 28)
    ep = wire.encode("episodes", "r", 0, batch=0, slot=0, epoch_end=False, epoch=0, stage=0, mode="eval", policy="greedy", version=0, seed=0,
                     communicate=True, window=4, stride=0, horizon=7, tol=1e-6, max_rounds=100,
                     image_ids=torch.arange(B), images=images, poses0=torch.zeros(B, 1, N, 2, dtype=torch.long))
    k = trace

    def tr(step: int) -> bytes:
        return wire.encode("trace", "r", 0, batch=0, step=step, horizon=7, window=4, rows=torch.arange(k), image=torch.arange(k),
                           image_ids=torch.arange(k), pose=torch.zeros(k, 2, dtype=torch.long), action=torch.zeros(k, dtype=torch.long),
                           scores=torch.zeros(k, M), ins=torch.zeros(1, dtype=torch.long),
                           pixels=torch.zeros(k if step == 0 else 0, 1, 28, 28, dtype=torch.uint8))

    return {"episodes": len(ep), "trace_step0": len(tr(0)), "trace_step": len(tr(1)),
            "trace_batch_per_agent": len(tr(0)) + 6 * len(tr(1))}


def step_loop_cost(trace: int, batches: int = 200) -> dict[str, float]:
    """ms per batch of one agent's run_episodes (64 episodes, T=7, shipped model, fixed in-neighbour
    messages) without and with the trace callback publishing on a real Zenoh publisher, alternated."""
    import torch

    from agents.episode import run_episodes
    from agents.trace import tracer
    from bus import keys, wire
    from bus.session import BusConfig, close_session, free_port, open_session
    from learner.checkpoint import load_model
    from learner.models import resolve_model

    torch.set_num_threads(1)
    net, _ = load_model(resolve_model("mnist-f4t7"))
    g = torch.Generator().manual_seed(0)
    ep = {"batch": 0, "slot": 0, "mode": "eval", "policy": "greedy", "seed": 0, "communicate": True, "window": 4, "stride": 0,
          "horizon": 7, "image_ids": torch.arange(64), "images": torch.rand(64, 1, 28, 28, generator=g),
          "poses0": torch.randint(0, 24, (64, 1, 2, 2), generator=g)}
    inbox = torch.zeros(64, 1, net.cfg.message)
    session = open_session(BusConfig(hub=f"tcp/127.0.0.1:{free_port()}", serve_hub=True))
    import zenoh

    pub = session.declare_publisher(keys.agent_trace("bench", 0), congestion_control=zenoh.CongestionControl.DROP)
    publish = lambda kind, **f: pub.put(wire.encode(kind, "bench", 0, **f))  # noqa: E731
    times: dict[str, list[float]] = {"off": [], "on": []}
    cpu: dict[str, list[float]] = {"off": [], "on": []}  # process CPU time: robust to other jobs on the machine
    try:
        for b in range(batches):
            for mode in ("off", "on"):
                t0, c0 = time.perf_counter(), time.process_time()
                run_episodes(net, ep, 0, torch.ones(1, 1), 1, lambda t, m: None, lambda t: inbox, False,
                             tracer(net, ep, [1], trace, publish) if mode == "on" else None)
                times[mode].append(time.perf_counter() - t0)
                cpu[mode].append(time.process_time() - c0)
    finally:
        close_session(session)
    off, on = (1000 * statistics.median(times[m][5:]) for m in ("off", "on"))
    coff, con = (1000 * statistics.median(cpu[m][5:]) for m in ("off", "on"))
    return {"batch_ms_off": off, "batch_ms_on": on, "trace_ms_per_batch": on - off, "trace_fraction": (on - off) / off,
            "cpu_ms_off": coff, "cpu_ms_on": con, "cpu_fraction": (con - coff) / coff}


def page(port: int, stop: threading.Event, counts: dict) -> None:
    """A page's WebSocket: read every event the watcher pushes until `stop`."""
    import aiohttp

    async def run() -> None:
        async with aiohttp.ClientSession() as s:
            for _ in range(100):
                try:
                    ws = await s.ws_connect(f"http://127.0.0.1:{port}/ws")
                    break
                except aiohttp.ClientError:
                    await asyncio.sleep(0.1)
            else:
                return
            while not stop.is_set():
                try:
                    msg = await ws.receive(timeout=0.2)
                except asyncio.TimeoutError:
                    continue
                if msg.type == aiohttp.WSMsgType.TEXT:
                    counts["events"] += len(json.loads(msg.data))
                elif msg.type in (aiohttp.WSMsgType.CLOSED, aiohttp.WSMsgType.ERROR):
                    return
            await ws.close()

    asyncio.run(run())


def one(condition: str, args) -> dict:
    from bus.session import free_port

    env = {**os.environ, "PYTHONPATH": str(ROOT)}
    hub, port = f"tcp/127.0.0.1:{free_port()}", free_port()
    watch, reader, stop, counts = None, None, threading.Event(), {"events": 0}
    sub_session = None
    if condition == "subscribed":  # tracing on (a bare subscriber to the traces), no watcher: the agents' side only
        from bus import keys
        from bus.session import BusConfig, open_session

        sub_session = open_session(BusConfig(hub=hub))
        sub_session.declare_subscriber(keys.agent_all("maic", "trace"), lambda sample: None)
    if condition == "watched":
        watch = subprocess.Popen([sys.executable, "-m", "deploy.cli", "watch", "--hub", hub, "--port", str(port)], env=env,
                                 stdout=subprocess.PIPE, stderr=subprocess.DEVNULL, text=True)
        watch.stdout.readline()  # the URL: the server is up
        reader = threading.Thread(target=page, args=(port, stop, counts), daemon=True)
        reader.start()
    trace = 0 if condition == "plain" else args.trace
    r0 = resource.getrusage(resource.RUSAGE_CHILDREN)
    r1 = r0
    try:
        s, _ = swarm_eval(args.model, 2, "complete", args.images, "--hub", hub, "--trace", str(trace), env=env, timeout=600)
        r1 = resource.getrusage(resource.RUSAGE_CHILDREN)  # the swarm's processes (the supervisor waited for them)
    finally:
        stop.set()
        if reader is not None:
            reader.join(5)
        if watch is not None:
            watch.terminate()
            watch.wait(20)
        if sub_session is not None:
            from bus.session import close_session

            close_session(sub_session)
    r2 = resource.getrusage(resource.RUSAGE_CHILDREN)
    cpu = lambda a, b: (b.ru_utime + b.ru_stime) - (a.ru_utime + a.ru_stime)  # noqa: E731
    return {"condition": condition, "episodes_per_s": s["episodes_per_s"], "step_ms": s["step_ms"],
            "median_step_ms": s["median_step_ms"], "page_events": counts["events"],
            "swarm_cpu_s": cpu(r0, r1), "watch_cpu_s": cpu(r1, r2)}


def main() -> None:
    p = argparse.ArgumentParser(description=__doc__.split("\n")[0])
    p.add_argument("--repeats", type=int, default=3)
    p.add_argument("--images", type=int, default=3000)
    p.add_argument("--trace", type=int, default=4)
    p.add_argument("--model", default="mnist-f4t7")
    p.add_argument("--conditions", default="plain,traced,watched",
                   help="comma-separated, alternated: plain, traced, subscribed (a bare trace subscriber), watched")
    p.add_argument("--loop-only", action="store_true", help="only the in-process step-loop cost and the payload sizes")
    p.add_argument("--out", default=str(ROOT / "benchmarks" / "results" / "watch_overhead.json"))
    args = p.parse_args()
    rows = []
    if args.loop_only:
        print(json.dumps({"payload_bytes": payload_sizes(args.trace), "step_loop": step_loop_cost(args.trace)}, indent=1))
        return
    for r in range(args.repeats):
        order = tuple(args.conditions.split(","))
        for condition in order[r % len(order):] + order[: r % len(order)]:  # rotated: no condition always runs first
            row = one(condition, args)
            rows.append(row)
            print(f"repeat {r}: {condition:8s} {row['episodes_per_s']:7.1f} episodes/s, {row['step_ms']:.3f} ms/step, "
                  f"swarm CPU {row['swarm_cpu_s']:.1f} s, watcher CPU {row['watch_cpu_s']:.1f} s, "
                  f"{row['page_events']} events to the page, load {os.getloadavg()[0]:.1f}", file=sys.stderr, flush=True)
    med = {c: {k: statistics.median(x[k] for x in rows if x["condition"] == c)
               for k in ("episodes_per_s", "step_ms", "swarm_cpu_s", "watch_cpu_s")} for c in args.conditions.split(",")}
    sizes = payload_sizes(args.trace)
    loop = step_loop_cost(args.trace)
    base = med["plain"]["episodes_per_s"]
    cbase = med["plain"]["swarm_cpu_s"]
    print("| condition | episodes/s (median) | vs plain | ms per step | swarm CPU s | vs plain | watcher CPU s |")
    print("|---|---|---|---|---|---|---|")
    for c, m in med.items():
        print(f"| {c} | {m['episodes_per_s']:.0f} | {100 * m['episodes_per_s'] / base:.1f}% | {m['step_ms']:.3f} | "
              f"{m['swarm_cpu_s']:.1f} | {100 * m['swarm_cpu_s'] / cbase:.1f}% | {m['watch_cpu_s']:.1f} |")
    print(f"\npayload bytes: {sizes}")
    print(f"step loop, one agent, 64 episodes x 7 steps: {loop['batch_ms_off']:.2f} ms per batch without the trace, "
          f"{loop['batch_ms_on']:.2f} ms with it (+{100 * loop['trace_fraction']:.1f}%); CPU {loop['cpu_ms_off']:.2f} → "
          f"{loop['cpu_ms_on']:.2f} ms (+{100 * loop['cpu_fraction']:.1f}%)")
    out = {"command": " ".join(sys.argv), "images": args.images, "trace": args.trace, "repeats": args.repeats,
           "runs": rows, "median": med, "payload_bytes": sizes, "step_loop": loop, "cpus": os.cpu_count(),
           "load_average": os.getloadavg(), "when": time.strftime("%Y-%m-%dT%H:%M:%SZ", time.gmtime())}
    Path(args.out).parent.mkdir(parents=True, exist_ok=True)
    Path(args.out).write_text(json.dumps(out, indent=1) + "\n")


if __name__ == "__main__":
    main()
