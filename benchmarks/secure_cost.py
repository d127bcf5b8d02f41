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

To tell the two apart, the same run also measures a raw ping-pong between two processes (one
step message's size, 1 KB) over four paths: peers meshed by gossip (plain mode), clients through
a router over tcp, clients through a router over mutual TLS without access control, and with the
swarm's access control (secure mode).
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

from swarm_eval import swarm_eval

ROOT = Path(__file__).resolve().parents[1]
FIELDS = ("episodes_per_s", "median_episodes_per_s", "step_ms", "median_step_ms", "exchange_ms", "median_exchange_ms",
          "consensus_ms")


def swarm_run(secure: bool, agents: int, graph: str, images: int, episodes: int) -> dict:
    return swarm_eval("mnist-f4t7", agents, graph, images, "--episodes", str(episodes), "--threads", "1",
                      *(["--secure"] if secure else []))[0]


def measure(agents: int, graph: str, images: int, episodes: int, repeat: int) -> dict:
    runs: dict[str, list[dict]] = {"plain": [], "secure": []}
    for k in range(repeat):
        for mode in ("plain", "secure"):  # interleaved
            runs[mode].append(swarm_run(mode == "secure", agents, graph, images, episodes))
    row = {"agents": agents, "graph": graph, "images": images, "episodes_per_msg": episodes, "repeat": repeat}
    for mode, figs in runs.items():
        for f in FIELDS + ("wall_s",):
            row[f"{mode}_{f}"] = statistics.median(x[f] for x in figs)
        assert all(x["failed_batches"] == 0 and x["disagreements"] == 0 for x in figs), figs
    return row


PATHS = ("peer", "router-tcp", "router-tls", "router-tls-acl")
PING, PONG = "maic/bench/agent/0/msg", "maic/bench/agent/1/msg"  # agent 0 -> 1 -> 0 on a 2-agent ring


def _session(path: str, endpoint: str, keys: str, who: int, hub: bool = False):
    """The bus config of one side of a ping-pong (hub=True: the hub itself)."""
    import zenoh

    from bus.acl import access_control
    from bus.session import BusConfig, hub_config, open_session

    if path == "peer":
        return open_session(BusConfig(hub=endpoint, serve_hub=hub))
    if path == "router-tcp":
        conf = zenoh.Config()
        conf.insert_json5("mode", json.dumps("router" if hub else "client"))
        conf.insert_json5("scouting/multicast/enabled", "false")
        conf.insert_json5("listen/endpoints" if hub else "connect/endpoints", json.dumps([endpoint]))
        return zenoh.open(conf)
    cfg = BusConfig(hub=endpoint, tls=keys, identity=f"agent-{who}")
    if hub:
        acl = access_control("bench", [[1], [0]]) if path == "router-tls-acl" else {"enabled": False}
        return zenoh.open(hub_config(cfg, acl))
    return open_session(cfg)


def echo(path: str, endpoint: str, keys: str) -> None:
    """The child of a ping-pong: agent 1, answering every ping with a pong until stdin closes."""
    import zenoh

    s = _session(path, endpoint, keys, 1)
    pub = s.declare_publisher(PONG, congestion_control=zenoh.CongestionControl.BLOCK, express=True)
    sub = s.declare_subscriber(PING, lambda sample: pub.put(sample.payload.to_bytes()))
    print("ready", flush=True)
    sys.stdin.read()
    del sub
    s.close()


def pingpong(path: str, keys: str, count: int = 2000, size: int = 1024) -> dict:
    """Median and p90 round trip (ms) of `count` pings of `size` bytes over `path`."""
    import threading

    import zenoh

    from bus.session import free_port

    endpoint = f"{'tcp' if path in ('peer', 'router-tcp') else 'tls'}/127.0.0.1:{free_port()}"
    hub = _session(path, endpoint, keys, 0, hub=True)
    child = subprocess.Popen([sys.executable, __file__, "--echo", path, endpoint, keys], cwd=ROOT, stdin=subprocess.PIPE,
                             stdout=subprocess.PIPE, text=True)
    try:
        assert child.stdout.readline().strip() == "ready"
        s = _session(path, endpoint, keys, 0)
        got = threading.Event()
        sub = s.declare_subscriber(PONG, lambda sample: got.set())
        pub = s.declare_publisher(PING, congestion_control=zenoh.CongestionControl.BLOCK, express=True)
        payload, times = bytes(size), []
        deadline = time.monotonic() + 10
        while not got.is_set() and time.monotonic() < deadline:  # until the path is up
            pub.put(payload)
            got.wait(0.05)
        if not got.is_set():
            raise RuntimeError(f"{path}: no pong")
        for _ in range(count):
            got.clear()
            t0 = time.perf_counter()
            pub.put(payload)
            got.wait(5)
            times.append(1e3 * (time.perf_counter() - t0))
        del sub
        s.close()
    finally:
        child.stdin.close()
        child.wait(10)
        hub.close()
    times.sort()
    return {"path": path, "median_ms": statistics.median(times), "p90_ms": times[int(0.9 * len(times))]}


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
    p.add_argument("--agents", default="2,4", help="comma-separated agent counts (default: 2,4; \"\": the ping-pong only)")
    p.add_argument("--graph", default="ring", help="graph (default: ring)")
    p.add_argument("--images", type=int, default=512, help="test images for the throughput runs (default: 512)")
    p.add_argument("--latency-images", type=int, default=48, help="test images for the 1-episode-per-message runs (default: 48)")
    p.add_argument("--repeat", type=int, default=3, help="runs per mode and setting (default: 3)")
    p.add_argument("--out", default=str(ROOT / "benchmarks" / "results" / "secure_cost.json"), help="JSON output")
    p.add_argument("--echo", nargs=3, help=argparse.SUPPRESS)
    args = p.parse_args()
    sys.path.insert(0, str(ROOT))
    if args.echo:
        echo(*args.echo)
        return 0
    rows, pings = [], []
    with tempfile.TemporaryDirectory() as tmp:
        from deploy.keys import make_keys

        make_keys(Path(tmp) / "keys", 2)
        for _ in range(args.repeat):  # interleaved, like the swarms
            pings += [pingpong(path, str(Path(tmp) / "keys")) for path in PATHS]
        ping = {path: statistics.median(r["median_ms"] for r in pings if r["path"] == path) for path in PATHS}
        print(f"ping-pong medians (ms): {ping}", file=sys.stderr, flush=True)
        for n in (int(a) for a in args.agents.split(",") if a):
            rows.append(measure(n, args.graph, args.images, 64, args.repeat))
            rows.append(measure(n, args.graph, args.latency_images, 1, args.repeat))
            print(table(rows[-2:]).splitlines()[-2:], file=sys.stderr, flush=True)
    Path(args.out).parent.mkdir(parents=True, exist_ok=True)
    Path(args.out).write_text(json.dumps({"command": " ".join(["python", "benchmarks/secure_cost.py"] + sys.argv[1:]),
                                          "rows": rows, "pingpong": pings, "pingpong_median_ms": ping}, indent=1) + "\n")
    print(table(rows))
    print("\n| path | round trip ms (median of medians) |\n|---|---|")
    print("\n".join(f"| {path} | {ms:.3f} |" for path, ms in ping.items()))
    return 0


if __name__ == "__main__":
    sys.exit(main())
