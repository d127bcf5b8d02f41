"""`maic swarm`: the world, N agents and the learner as OS processes on one machine, supervised.

The supervisor hosts the Zenoh hub (a session listening on a free loopback port, so several swarms
never meet) and starts every process with exec (`python -m deploy.cli agent|world|learner ...`),
never a bare fork (a child forked after a session was opened hangs). Children run in their own
session, so Ctrl-C reaches only the supervisor, which then shuts them down; each child also
watches its parent and exits if the supervisor disappears, so nothing is orphaned.

It ends when the world does: exit 0 after the others stopped too. Any other process that dies is
restarted up to `restarts` times (the learner with --resume, from its checkpoint); otherwise, or
when the world fails, everything is shut down (SIGTERM, then SIGKILL after a grace period) and the
exit code is 1 with the reason; Ctrl-C gives 130.
"""
from __future__ import annotations

import logging
import os
import signal
import subprocess
import sys
import time
from dataclasses import MISSING, dataclass, fields
from typing import Any

from agents.lifecycle import Shutdown, install
from agents.swarm_config import SwarmConfig
from bus import keys
from bus.session import close_session, free_port, open_session

log = logging.getLogger("maic.swarm")

GRACE = 5.0  # seconds between SIGTERM and SIGKILL
FINISH = 20.0  # seconds the others get to stop after the world is done


def config_argv(obj: Any, skip: tuple[str, ...] = ()) -> list[str]:
    """A dataclass as the flags deploy/cli.add_config_flags parses back (only non-default values)."""
    argv: list[str] = []
    for f in fields(obj):
        if f.name in skip:
            continue
        value = getattr(obj, f.name)
        default = f.default if f.default is not MISSING else None
        if value == default:
            continue
        flag = "--" + f.name.replace("_", "-")
        if isinstance(value, bool):
            argv.append(flag if value else "--no-" + f.name.replace("_", "-"))
        else:
            argv += [flag, str(value)]
    return argv


def describe_exit(rc: int) -> str:
    if rc < 0:
        try:
            return f"killed by {signal.Signals(-rc).name}"
        except ValueError:
            return f"killed by signal {-rc}"
    return f"exit code {rc}"


@dataclass
class Child:
    name: str  # "world", "learner", "agent 3"
    argv: list[str]
    proc: subprocess.Popen | None = None
    restarts: int = 0
    restart_argv: list[str] | None = None  # argv for a restart (the learner adds --resume)

    def start(self, restart: bool = False) -> None:
        argv = self.restart_argv if restart and self.restart_argv else self.argv
        self.proc = subprocess.Popen(argv, start_new_session=True)
        log.info("started %s (pid %d)", self.name, self.proc.pid)

    @property
    def running(self) -> bool:
        return self.proc is not None and self.proc.poll() is None


def command(role: str, *args: str) -> list[str]:
    return [sys.executable, "-m", "deploy.cli", role, *args, "--parent-pid", str(os.getpid())]


def plan(mode: str, train_argv: list[str], swarm: SwarmConfig, agents: int, graph: str, checkpoint: str,
         predictions: str, summary: str, resume: bool, threads: int) -> list[Child]:
    """The processes of a swarm: learner, agents 0..N−1, world (all flags spelled out)."""
    bus = config_argv(swarm)
    common = ["--agents", str(agents), "--graph", graph, "--threads", str(threads)]
    how = ["--train"] if mode == "train" else ["--eval", checkpoint]
    learner = command("learner", *how, *train_argv, *common, *bus)
    children = [Child("learner", learner + (["--resume"] if resume else []), restart_argv=learner + ["--resume"])]
    for i in range(agents):
        children.append(Child(f"agent {i}", command("agent", "--id", str(i), *common, *bus)))
    world = command("world", *how, *train_argv, *common, *bus, "--no-serve-hub")
    if predictions:
        world += ["--predictions", predictions]
    if summary:
        world += ["--summary", summary]
    children.append(Child("world", world))
    return children


def supervise(children: list[Child], swarm: SwarmConfig) -> int:
    """Start the children, watch them, restart or shut down; the exit code of the whole swarm."""
    world = next(c for c in children if c.name == "world")
    try:
        for child in children:
            child.start()
        while True:
            for child in children:
                rc = child.proc.poll() if child.proc is not None else None
                if rc is None:
                    continue
                if child is world:
                    if rc == 0:
                        return finish(children)
                    return fail(children, f"the world failed ({describe_exit(rc)})")
                if rc == 0:
                    child.proc = None  # a clean stop (the world said so)
                    continue
                if child.restarts < swarm.restarts:
                    child.restarts += 1
                    log.warning("%s died (%s); restarting it (%d/%d)", child.name, describe_exit(rc), child.restarts,
                                swarm.restarts)
                    child.start(restart=True)
                    continue
                return fail(children, f"{child.name} died ({describe_exit(rc)})")
            time.sleep(0.05)
    except (Shutdown, KeyboardInterrupt):
        log.warning("interrupted: shutting the swarm down")
        shutdown(children)
        return 130
    finally:
        shutdown(children)


def finish(children: list[Child]) -> int:
    deadline = time.monotonic() + FINISH
    while any(c.running for c in children) and time.monotonic() < deadline:
        time.sleep(0.05)
    late = [c.name for c in children if c.running]
    if late:
        log.warning("%s did not stop within %g s after the world finished", ", ".join(late), FINISH)
    shutdown(children)
    failed = [f"{c.name} ({describe_exit(c.proc.returncode)})" for c in children
              if c.proc is not None and c.proc.returncode not in (0, None) and c.name not in late]
    if failed:
        log.error("maic swarm: %s ended badly", ", ".join(failed))
        return 1
    return 0


def fail(children: list[Child], reason: str) -> int:
    log.error("maic swarm: %s; shutting everything down", reason)
    shutdown(children)
    return 1


def shutdown(children: list[Child]) -> None:
    """SIGTERM every live child, SIGKILL what is left after GRACE seconds, reap them all."""
    live = [c for c in children if c.running]
    for c in live:
        try:
            c.proc.send_signal(signal.SIGTERM)
        except ProcessLookupError:
            pass
    deadline = time.monotonic() + GRACE
    for c in live:
        try:
            c.proc.wait(max(0.0, deadline - time.monotonic()))
        except subprocess.TimeoutExpired:
            log.warning("%s (pid %d) ignored SIGTERM: SIGKILL", c.name, c.proc.pid)
            c.proc.kill()
            c.proc.wait()


def launch(mode: str, train_argv: list[str], swarm: SwarmConfig, agents: int, graph: str, checkpoint: str = "",
           predictions: str = "", summary: str = "", resume: bool = False, threads: int = 1) -> int:
    """Host the hub, run the swarm, return its exit code."""
    install()
    try:
        return _launch(mode, train_argv, swarm, agents, graph, checkpoint, predictions, summary, resume, threads)
    except Shutdown:  # Ctrl-C before the children were started
        return 130


def _launch(mode: str, train_argv: list[str], swarm: SwarmConfig, agents: int, graph: str, checkpoint: str,
            predictions: str, summary: str, resume: bool, threads: int) -> int:
    session = None
    if swarm.zenoh_config:  # every process uses the file; the hub (if any) is wherever it says
        where = f"zenoh config {swarm.zenoh_config}"
    else:
        if swarm.hub == "auto":
            swarm.hub = f"tcp/127.0.0.1:{free_port()}"
        session = open_session(swarm.bus(serve_hub=True))
        where = f"hub {swarm.hub}"
    try:
        token = session.liveliness().declare_token(keys.alive(swarm.run, "supervisor", 0)) if session else None
        log.info("maic swarm: %s, %d agents on graph %s, run %r, %s", mode, agents, graph, swarm.run, where)
        children = plan(mode, train_argv, swarm, agents, graph, checkpoint, predictions, summary, resume, threads)
        rc = supervise(children, swarm)
        if token is not None:
            token.undeclare()
        if rc == 0:
            log.info("maic swarm: done")
        return rc
    finally:
        close_session(session)
