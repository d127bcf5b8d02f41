"""A swarm training across namespaced hosts whose processes are SIGKILLed one at a time and restarted
by hand (docs/SWARM.md, "Across hosts": what an operator runs, and what is guaranteed).

    sudo python -m deploy.netns_chaos --out runs/hosts --kill world,learner,agent-1 -- \\
        --agents 2 --graph complete --window 8 --train-subset 1536 --epochs-walk 1 --epochs-policy 1 ...

makes the hosts of deploy/netns.py (host 0: 192.0.2.1; host k: 192.0.2.<k+1>), runs `maic world
--train`, `maic learner --train` and one `maic agent` per host, each with its own Zenoh config, and
once training has begun kills the --kill victims in turn (SIGKILL; before each, the training has
moved on since the last restart and --gap s have passed), restarting each after --restart-delay s
with the command an operator's restart policy runs: the same command, `--resume` added for the
world and the learner. The world hosts the hub here; a killed
world takes it down and the others dial it again when it is back (every process's config names it).
It exits with the world's exit code; the run folder is --out (the world and the learner share it).
"""
from __future__ import annotations

import argparse
import os
import shutil
import subprocess
import sys
import tempfile
import time
from pathlib import Path

from deploy.netns import PORT, Hosts, _stop, _wait_for_hub, reason_unavailable, zenoh_files

TRAINING = "] epoch 0 (stage"  # the world's first metrics row: every process is up and training
PROGRESS = ("] train epoch ", "] epoch ")  # a line of the world's that says the training moves


def commands(hosts: Hosts, work: Path, agents: int, graph: str, train: list[str], out: Path, run: str,
             secure: bool) -> dict[str, tuple[int, list[str], list[str]]]:
    """name -> (host, first command, restart command) of the world, the learner and every agent."""
    common = ["--agents", str(agents), "--graph", graph, "--run", run, "--parent-pid", str(os.getpid())]
    hub = hosts.addr(0)
    if secure:
        from deploy.keys import make_keys

        make_keys(work / "keys", agents, [hub])
        bus = {r: ["--tls", str(work / "keys"), "--hub", f"tls/{hub}:{PORT}"] for r in ("world", "other")}
    else:
        router, peer = zenoh_files(work, hub)
        bus = {"world": ["--zenoh-config", str(router)], "other": ["--zenoh-config", str(peer)]}
    py = [sys.executable, "-m", "deploy.cli"]
    world = py + ["world", "--train", *train, "--out", str(out)] + common + bus["world"]
    learner = py + ["learner", "--train", *train, "--out", str(out)] + common + bus["other"]
    out_ = {"world": (0, world, world + ["--resume"]), "learner": (0, learner, learner + ["--resume"])}
    for i in range(agents):
        agent = py + ["agent", "--id", str(i)] + common + bus["other"]
        out_[f"agent {i}"] = (1 + i, agent, agent)
    return out_


class Processes:
    """The run's processes on their hosts, each (re)started with its log appended to <work>/<name>.log."""

    def __init__(self, hosts: Hosts, work: Path, cmds: dict[str, tuple[int, list[str], list[str]]]):
        self.hosts, self.work, self.cmds = hosts, work, cmds
        self.procs: dict[str, subprocess.Popen] = {}

    def log(self, name: str) -> Path:
        return self.work / f"{name.replace(' ', '-')}.log"

    def start(self, name: str, restart: bool = False) -> None:
        k, first, again = self.cmds[name]
        with open(self.log(name), "a") as fh:
            self.procs[name] = subprocess.Popen(self.hosts.argv(k, again if restart else first), stdout=fh,
                                                stderr=subprocess.STDOUT)

    def world_says(self, *texts: str, since: int = 0, until: float = 0.0) -> bool:
        """Wait until the world's log holds one of `texts` after byte `since`; False if it ends or time is up."""
        while time.monotonic() < until and self.procs["world"].poll() is None:
            tail = self.log("world").read_text(errors="replace")[since:]
            if any(t in tail for t in texts):
                return True
            time.sleep(0.2)
        return False


def run(args: argparse.Namespace) -> tuple[int, list[dict]]:
    """The run; (the last world's exit code, the kills made). Logs: <work>/<name>.log, appended across restarts."""
    work = Path(tempfile.mkdtemp(prefix="maic-netns-chaos-"))
    ps: Processes | None = None
    kills: list[dict] = []
    t0 = time.monotonic()
    deadline = t0 + args.timeout
    try:
        with Hosts(1 + args.agents, args.prefix) as hosts:
            ps = Processes(hosts, work, commands(hosts, work, args.agents, args.graph, args.train, Path(args.out).resolve(),
                                                 args.run, args.secure))
            for name in ps.cmds:
                ps.start(name)
                if name == "world":
                    _wait_for_hub(ps.log("world"), ps.procs["world"], args.timeout)
            if not ps.world_says(TRAINING, until=deadline):
                raise RuntimeError("training never began:\n" + ps.log("world").read_text(errors="replace")[-3000:])
            for victim in args.kill:  # each once the training has moved on since the last restart
                ps.world_says(*PROGRESS, since=ps.log("world").stat().st_size, until=deadline)
                time.sleep(args.gap)
                p = ps.procs[victim]
                if p.poll() is not None:
                    break
                p.kill()  # SIGKILL (`ip netns exec` execs the command: this is the maic process itself)
                p.wait()
                kills.append({"victim": victim, "pid": p.pid, "at": round(time.monotonic() - t0, 2)})
                time.sleep(args.restart_delay)
                ps.start(victim, restart=True)
            try:
                rc = ps.procs["world"].wait(max(1.0, deadline - time.monotonic()))
            except subprocess.TimeoutExpired:
                rc = 124
            _stop(ps.procs)
            if rc != 0 or args.verbose:
                for name, (k, _, _) in ps.cmds.items():
                    print(f"--- {name} on {hosts.names[k]}\n{ps.log(name).read_text(errors='replace')}", file=sys.stderr)
            return rc, kills
    finally:
        if ps is not None:
            _stop(ps.procs)
        if args.keep_logs:
            print(f"netns: logs in {work}", file=sys.stderr)
        else:
            shutil.rmtree(work, ignore_errors=True)


def main(argv: list[str] | None = None) -> int:
    p = argparse.ArgumentParser(prog="python -m deploy.netns_chaos", description=__doc__.split("\n\n")[0])
    p.add_argument("--out", required=True, help="the run folder (the world's and the learner's --out)")
    p.add_argument("--agents", type=int, default=2, help="agents, one host each (default: 2)")
    p.add_argument("--graph", default="complete", help="communication graph (default: complete)")
    p.add_argument("--kill", default="world,learner,agent-0",
                   help="victims in order, comma-separated: world, learner, agent-I (default: world,learner,agent-0)")
    p.add_argument("--gap", type=float, default=2.0, help="seconds before each kill (default: 2)")
    p.add_argument("--restart-delay", type=float, default=0.5, help="seconds from a kill to its restart (default: 0.5)")
    p.add_argument("--run", default="maic", help="run name (default: maic)")
    p.add_argument("--secure", action="store_true", help="secure mode: maic keys, every process a client of the world's TLS hub")
    p.add_argument("--timeout", type=float, default=300.0, help="seconds the run may take (default: 300)")
    p.add_argument("--verbose", action="store_true", help="print every process's log")
    p.add_argument("--keep-logs", action="store_true", help="keep the logs folder")
    p.add_argument("--prefix", default="", help="namespace names' prefix (default: maic<pid>)")
    p.add_argument("train", nargs=argparse.REMAINDER, help="-- then the training flags (maic train's)")
    args = p.parse_args(argv)
    args.train = [a for a in args.train if a != "--"]
    args.kill = [v.strip().replace("-", " ") for v in args.kill.split(",") if v.strip()]
    bad = [v for v in args.kill if v not in ("world", "learner") and not (v.startswith("agent ") and v[6:].isdigit()
                                                                          and int(v[6:]) < args.agents)]
    if bad or args.agents < 1:
        p.error(f"--kill {', '.join(bad)}: world, learner or agent-I with I < --agents")
    why = reason_unavailable()
    if why:
        print(f"netns: {why}; run as root where `ip netns add` works", file=sys.stderr)
        return 2
    rc, kills = run(args)
    print(f"netns_chaos: world exit {rc}; killed and restarted: {', '.join(k['victim'] for k in kills) or 'nothing'}",
          file=sys.stderr)
    return rc


if __name__ == "__main__":
    sys.exit(main())
