"""`maic swarm`: the world, N agents and the learner as OS processes on one machine, supervised.

The supervisor hosts the Zenoh hub (a session listening on a free loopback port, so several swarms
never meet), writes the run's plan (deploy/plan.py) once and starts every process
(`maic agent|world|learner --plan FILE`) forked from a preloaded server that imported torch and maic
once (deploy/forkserver.py; `--start exec`: each a fresh interpreter, `python -m deploy.cli ...`);
never a bare fork of itself (a child forked after a session was opened hangs). Children run in their
own session, so Ctrl-C reaches only the supervisor, which then shuts them down; each child also
watches the supervisor and exits if it disappears, so nothing is orphaned.

It ends when the world does: exit 0 after the others stopped too. Any process that dies is
restarted up to `restarts` times, each (the learner and the world with --resume: from its checkpoint,
from its journal; docs/SWARM.md, "What survives what"); the world only when a signal killed it, not
when it gave up (exit 1: a batch that keeps failing, a process that never comes back) or refused
its run folder (exit 2). Otherwise everything is shut down (SIGTERM, then SIGKILL after a grace
period) and the exit code is 1 with the reason; Ctrl-C gives 130.
"""
from __future__ import annotations

import logging
import os
import shutil
import signal
import subprocess
import sys
import tempfile
import time
from dataclasses import dataclass
from pathlib import Path

from agents.graph import Graph
from deploy.lifecycle import Shutdown, install
from agents.swarm_config import SwarmConfig
from bus import keys
from bus.node import BusNode
from bus.session import close_session, free_port, open_session
from deploy import capacity, shared_forkserver
from deploy.capacity import oom_hint
from deploy.forkserver import Forked, start_early
from deploy.forkserver import stop as stop_fork_server
from deploy.plan import FILE as PLAN_FILE
from deploy.plan import SwarmPlan

log = logging.getLogger("maic.swarm")

GRACE = 5.0  # seconds between SIGTERM and SIGKILL
FINISH = 20.0  # seconds the others get to stop after the world is done


def killed(rc: int) -> bool:
    """Whether exit status `rc` is a death by a signal (SIGKILL: rc < 0; SIGTERM through a process's
    handler, deploy/lifecycle.py: 128 + signum), not a process's own decision to exit."""
    return rc < 0 or rc > 128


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
    proc: subprocess.Popen | Forked | shared_forkserver.Remote | None = None
    restarts: int = 0
    restart_argv: list[str] | None = None  # argv for a restart (the learner adds --resume)
    fork: bool = False  # forked from the preloaded server (deploy/forkserver.py) instead of exec'd

    def start(self, restart: bool = False) -> None:
        argv = self.restart_argv if restart and self.restart_argv else self.argv
        shared = shared_forkserver.address()
        if self.fork and shared:  # MAIC_FORK_SERVER: a warm server that outlives this swarm
            self.proc = shared_forkserver.Remote(shared, argv[3:])
        elif self.fork:
            self.proc = Forked(argv[3:])  # argv without `python -m deploy.cli`
        else:
            self.proc = subprocess.Popen(argv, start_new_session=True)
        log.info("started %s (pid %d)", self.name, self.proc.pid)

    @property
    def running(self) -> bool:
        return self.proc is not None and self.proc.poll() is None


def command(role: str, *args: str) -> list[str]:
    return [sys.executable, "-m", "deploy.cli", role, *args, "--parent-pid", str(os.getpid())]


def children(plan: SwarmPlan, path: Path) -> list[Child]:
    """The processes of a swarm: learner, agents 0..N−1, world, each reading the plan at `path`."""
    fork = plan.swarm.start == "fork"
    learner = command("learner", "--plan", str(path))
    out = [Child("learner", learner, restart_argv=learner + ["--resume"], fork=fork)]
    out += [Child(f"agent {i}", command("agent", "--plan", str(path), "--id", str(i)), fork=fork)
            for i in range(plan.train.agents)]
    world = command("world", "--plan", str(path), "--no-serve-hub")
    out.append(Child("world", world, restart_argv=world + ["--resume"], fork=fork))
    return out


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
                if child is world and rc == 0:
                    return finish(children)
                if child is world and not killed(rc):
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
                return fail(children, f"{child.name} died ({describe_exit(rc)}){oom_hint(rc)}")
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
    ended = [c for c in children if c.proc is not None and c.proc.returncode not in (0, None) and c.name not in late]
    killed_late = [f"{c.name} ({describe_exit(c.proc.returncode)})" for c in ended if killed(c.proc.returncode)]
    if killed_late:  # the world's clean end means every result is on disk (a training's last checkpoint included)
        log.warning("%s died after the world finished: nothing is lost", ", ".join(killed_late))
    failed = [f"{c.name} ({describe_exit(c.proc.returncode)})" for c in ended if not killed(c.proc.returncode)]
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


def launch(plan: SwarmPlan, watch_port: int = -1, graph: Graph | None = None) -> int:
    """Host the hub, run the swarm (and `maic watch` on `watch_port` unless it is −1), return its exit code.
    `graph`: the plan's, where the caller has loaded it already (secure mode's access control needs it)."""
    install()
    try:
        return _launch(plan, watch_port, graph)
    except Shutdown:  # Ctrl-C before the children were started
        return 130


def watcher(swarm: SwarmConfig, port: int, mode: str = "peer") -> Child:
    """`maic watch` beside the swarm: not supervised (its death only logs), stopped with the others."""
    port = port or free_port()
    where = ["--zenoh-config", swarm.zenoh_config] if swarm.zenoh_config else ["--hub", swarm.hub, "--zenoh-mode", mode]
    if swarm.tls:  # secure mode: the watcher is the observer, whom the hub lets receive only
        where += ["--tls", swarm.tls]
    child = Child("watch", command("watch", *where, "--run", swarm.run, "--port", str(port)))
    child.start()
    log.info("maic swarm: watch at http://127.0.0.1:%d/", port)
    return child


WATCH_WAIT = 30.0  # seconds --watch waits for its page's subscriptions before the swarm starts


def wait_for_watcher(session, run: str, watch: Child) -> None:
    """Start the swarm once `maic watch` listens (a publisher on an agent's trace key matches its subscriber),
    so that the page sees the run from its first batch: agents trace a batch only while someone listens."""
    pub = session.declare_publisher(keys.agent_trace(run, 0))
    deadline = time.monotonic() + WATCH_WAIT
    try:
        while time.monotonic() < deadline and watch.running:
            try:
                if pub.matching_status.matching:
                    return
            except Exception:  # a Zenoh without matching status: start without waiting
                return
            time.sleep(0.05)
        log.warning("maic watch is not listening after %g s: the swarm starts without it", WATCH_WAIT)
    finally:
        pub.undeclare()


def _launch(plan: SwarmPlan, watch_port: int = -1, graph: Graph | None = None) -> int:
    swarm = plan.swarm
    capacity.check(plan.train.agents, swarm.start, swarm.mode_for(plan.train.agents))  # before anything starts
    own_server = swarm.start == "fork" and not shared_forkserver.address()
    if own_server:
        start_early()
    session, node = None, None
    if swarm.zenoh_config:  # every process uses the file; the hub (if any) is wherever it says
        where = f"zenoh config {swarm.zenoh_config}"
    elif swarm.tls:  # secure mode: a router hub over mutual TLS, the graph its access control
        from deploy.hub import open_secure_hub

        if swarm.hub == "auto":
            swarm.hub = f"tls/127.0.0.1:{free_port()}"
        session = open_secure_hub(swarm, graph or plan.train.load_graph())
        where = f"secure hub {swarm.hub}"
    else:
        if swarm.hub == "auto":
            swarm.hub = f"tcp/127.0.0.1:{free_port()}"
        session = open_session(swarm.bus(plan.train.agents, serve_hub=True))
        where = f"hub {swarm.hub}"
    # training writes the plan into its run folder; an evaluation has none, so a temporary one
    folder = Path(plan.train.out) if plan.mode == "train" else Path(tempfile.mkdtemp(prefix="maic-swarm-"))
    try:
        path = plan.write(folder / PLAN_FILE)
        if session is not None:  # the supervisor's own token, on the hub's session (bus/node.py declares it)
            node = BusNode(swarm.run, swarm.bus(plan.train.agents), "supervisor")
            node.open({}, [], session=session)
        log.info("maic swarm: %s, %d agents on graph %s, run %r, %s", plan.mode, plan.train.agents, plan.train.graph,
                 swarm.run, where)
        watch = watcher(swarm, watch_port, swarm.mode_for(plan.train.agents)) if watch_port >= 0 else None
        if watch is not None and session is not None:
            wait_for_watcher(session, swarm.run, watch)
        try:
            rc = supervise(children(plan, path), swarm)
        finally:
            if watch is not None:
                shutdown([watch])
        if node is not None:
            node.close()  # (the hub's session with it)
            session = None
        if rc == 0:
            log.info("maic swarm: done")
        return rc
    finally:
        close_session(session)
        if own_server:
            stop_fork_server()
        if plan.mode != "train":
            shutil.rmtree(folder, ignore_errors=True)
