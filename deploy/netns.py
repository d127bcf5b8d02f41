"""Several hosts on one machine: a swarm across Linux network namespaces (docs/SWARM.md, "Across hosts").

    sudo python -m deploy.netns --eval mnist-f4t7 --agents 2 --graph complete --test-subset 200 \
        --predictions pred.csv [--secure]

makes one namespace per "host": host 0 runs the world (which hosts the hub) and the learner, hosts
1..N run one agent each; each host has an `eth0` at 192.0.2.<k+1>/24 (TEST-NET-1), joined by a veth
pair to a bridge that lives in a namespace of its own, so no address or route is ever added outside
the namespaces made here (and nothing leaves them). Every process is started with its own Zenoh
config: plain, the world's is a router hub listening on tcp/192.0.2.1:7447 and the others are
peers dialling it (deploy/zenoh/router-hub.json5 and peer.json5 with the address filled in);
secure, `maic keys --hosts 192.0.2.1` and every process a client of the world's secure hub at
tls/192.0.2.1:7447 (`--tls`). The namespaces are deleted on the way out, whatever happened.
Needs root (or CAP_NET_ADMIN) and iproute2; `reason_unavailable()` says why not.
"""
from __future__ import annotations

import argparse
import os
import shutil
import signal
import subprocess
import sys
import tempfile
import time
from pathlib import Path

ZENOH_DIR = Path(__file__).resolve().parent / "zenoh"
SUBNET = "192.0.2"  # TEST-NET-1 (RFC 5737): never routed, only inside the namespaces made here
PORT = 7447


def _ip(*args: str) -> None:
    out = subprocess.run(["ip", *args], capture_output=True, text=True)
    if out.returncode != 0:
        raise OSError(f"ip {' '.join(args)}: {out.stderr.strip() or out.returncode}")


def leftovers(prefix: str) -> list[str]:
    """The namespaces whose names start with `prefix`-."""
    out = subprocess.run(["ip", "netns", "list"], capture_output=True, text=True).stdout
    return [line.split()[0] for line in out.splitlines() if line.split() and line.split()[0].startswith(prefix + "-")]


def reason_unavailable() -> str:
    """'' where network namespaces can be made here, else why not (no ip, not root, a sandbox that refuses)."""
    if shutil.which("ip") is None:
        return "no `ip` command (iproute2)"
    probe = f"maicprobe{os.getpid()}"
    try:
        _ip("netns", "add", probe)
    except OSError as exc:
        return f"cannot make a network namespace: {exc}"
    try:
        _ip("netns", "del", probe)
    except OSError:
        pass
    return ""


class Hosts:
    """`count` namespaces on one bridge; host k is 192.0.2.<k+1>. A context manager: deleted on exit."""

    def __init__(self, count: int, prefix: str = ""):
        if not 1 <= count <= 200:
            raise ValueError(f"{count} hosts: 1..200")
        self.count = count
        self.prefix = prefix or f"maic{os.getpid() % 100000}"
        self.names = [f"{self.prefix}-h{k}" for k in range(count)]
        self.bridge = f"{self.prefix}-br"
        self._made: list[str] = []

    def addr(self, k: int) -> str:
        return f"{SUBNET}.{k + 1}"

    def __enter__(self) -> "Hosts":
        try:
            self.create()
        except BaseException:
            self.destroy()
            raise
        return self

    def __exit__(self, *exc) -> None:
        self.destroy()

    def create(self) -> None:
        _ip("netns", "add", self.bridge)
        self._made.append(self.bridge)
        _ip("-n", self.bridge, "link", "add", "br0", "type", "bridge")
        _ip("-n", self.bridge, "link", "set", "br0", "up")
        for k, ns in enumerate(self.names):
            _ip("netns", "add", ns)
            self._made.append(ns)
            # the pair is made inside the bridge's namespace, its other end moved straight into the host's
            _ip("-n", self.bridge, "link", "add", f"v{k}", "type", "veth", "peer", "name", "eth0", "netns", ns)
            _ip("-n", self.bridge, "link", "set", f"v{k}", "master", "br0", "up")
            _ip("-n", ns, "addr", "add", f"{self.addr(k)}/24", "dev", "eth0")
            _ip("-n", ns, "link", "set", "eth0", "up")
            _ip("-n", ns, "link", "set", "lo", "up")

    def destroy(self) -> None:
        for ns in reversed(self._made):
            try:
                _ip("netns", "del", ns)
            except OSError as exc:
                print(f"netns: could not delete {ns}: {exc}", file=sys.stderr)
        self._made.clear()

    def argv(self, k: int, argv: list[str]) -> list[str]:
        return ["ip", "netns", "exec", self.names[k], *argv]


def zenoh_files(folder: Path, hub_addr: str) -> tuple[Path, Path]:
    """The router hub's and the peers' configs: the shipped templates with the hub's address filled in."""
    router = (ZENOH_DIR / "router-hub.json5").read_text().replace("tcp/0.0.0.0:7447", f"tcp/{hub_addr}:{PORT}")
    peer = (ZENOH_DIR / "peer.json5").read_text().replace("HUB_HOST", hub_addr)
    paths = folder / "router-hub.json5", folder / "peer.json5"
    paths[0].write_text(router)
    paths[1].write_text(peer)
    return paths


def commands(args: argparse.Namespace, hosts: Hosts, work: Path) -> list[tuple[str, int, list[str]]]:
    """(name, host, argv) of the world, the learner and every agent, each with its own bus options."""
    common = ["--agents", str(args.agents), "--graph", args.graph, "--run", args.run, "--parent-pid", str(os.getpid())]
    hub = hosts.addr(0)
    if args.secure:
        from deploy.keys import make_keys

        make_keys(work / "keys", args.agents, [hub])
        bus = {r: ["--tls", str(work / "keys"), "--hub", f"tls/{hub}:{PORT}"] for r in ("world", "other")}
    else:
        router, peer = zenoh_files(work, hub)
        bus = {"world": ["--zenoh-config", str(router)], "other": ["--zenoh-config", str(peer)]}
    py = [sys.executable, "-m", "deploy.cli"]
    world = py + ["world", "--eval", args.eval, "--test-subset", str(args.test_subset), "--predictions", args.predictions]
    out = [("world", 0, world + common + bus["world"]),
           ("learner", 0, py + ["learner", "--eval", args.eval] + common + bus["other"])]
    out += [(f"agent {i}", 1 + i, py + ["agent", "--id", str(i)] + common + bus["other"]) for i in range(args.agents)]
    return out


def _stop(procs: dict[str, subprocess.Popen]) -> None:
    for p in procs.values():
        if p.poll() is None:
            p.send_signal(signal.SIGTERM)
    deadline = time.monotonic() + 5
    for p in procs.values():
        try:
            p.wait(max(0.0, deadline - time.monotonic()))
        except subprocess.TimeoutExpired:
            p.kill()
            p.wait()


def _wait_for_hub(log: Path, world: subprocess.Popen, timeout: float) -> None:
    """The world logs 'waiting for ...' once its session (and with it the hub) is open."""
    deadline = time.monotonic() + timeout
    while time.monotonic() < deadline and world.poll() is None:
        if "waiting for" in log.read_text(errors="replace"):
            return
        time.sleep(0.1)
    raise RuntimeError(f"the world did not open the hub within {timeout:g} s:\n{log.read_text(errors='replace')}")


def run(args: argparse.Namespace) -> int:
    """The swarm across hosts; the world's exit code. Logs: <work>/<name>.log."""
    work = Path(tempfile.mkdtemp(prefix="maic-netns-"))
    procs: dict[str, subprocess.Popen] = {}
    host_of: dict[str, int] = {}
    try:
        with Hosts(1 + args.agents, args.prefix) as hosts:
            print(f"netns: hosts {', '.join(f'{n}={hosts.addr(k)}' for k, n in enumerate(hosts.names))}, "
                  f"{'secure' if args.secure else 'plain'}, logs in {work}", file=sys.stderr)
            for name, k, argv in commands(args, hosts, work):
                host_of[name] = k
                log = work / f"{name.replace(' ', '-')}.log"
                with open(log, "w") as fh:
                    procs[name] = subprocess.Popen(hosts.argv(k, argv), stdout=fh, stderr=subprocess.STDOUT)
                if name == "world":
                    _wait_for_hub(log, procs["world"], args.timeout)
            try:
                rc = procs["world"].wait(args.timeout)
            except subprocess.TimeoutExpired:
                rc = 124
            _stop(procs)
            for name in procs:
                text = (work / f"{name.replace(' ', '-')}.log").read_text(errors="replace")
                if rc != 0 or args.verbose:
                    print(f"--- {name} on {hosts.names[host_of[name]]}\n"
                          f"{text}", file=sys.stderr)
            return rc
    finally:
        _stop(procs)
        if not args.keep_logs:
            shutil.rmtree(work, ignore_errors=True)


def main(argv: list[str] | None = None) -> int:
    p = argparse.ArgumentParser(prog="python -m deploy.netns", description=__doc__.split("\n\n")[0])
    p.add_argument("--eval", default="mnist-f4t7", help="checkpoint or shipped model's name (default: mnist-f4t7)")
    p.add_argument("--agents", type=int, default=2, help="agents, one host each (default: 2)")
    p.add_argument("--graph", default="complete", help="communication graph (default: complete)")
    p.add_argument("--test-subset", type=int, default=200, help="first K test images (default: 200)")
    p.add_argument("--predictions", default="netns-predictions.csv", help="the world's index,label,predicted CSV")
    p.add_argument("--run", default="maic", help="run name (default: maic)")
    p.add_argument("--secure", action="store_true", help="secure mode: maic keys, every process a client of the world's TLS hub")
    p.add_argument("--timeout", type=float, default=120.0, help="seconds the world may take (default: 120)")
    p.add_argument("--verbose", action="store_true", help="print every process's log")
    p.add_argument("--keep-logs", action="store_true", help="keep the logs folder")
    p.add_argument("--prefix", default="", help="namespace names' prefix (default: maic<pid>)")
    args = p.parse_args(argv)
    if args.agents < 1 or args.test_subset < 0 or args.timeout <= 0:
        p.error("--agents >= 1, --test-subset >= 0, --timeout > 0")
    why = reason_unavailable()
    if why:
        print(f"netns: {why}; run as root where `ip netns add` works", file=sys.stderr)
        return 2
    args.predictions = str(Path(args.predictions).resolve())
    return run(args)


if __name__ == "__main__":
    sys.exit(main())
