"""The swarm at scale (docs/SWARM.md, "At scale"): many light agent processes, exact consensus.

A 32-agent swarm on a sparse random digraph predicts what the in-process evaluator does, while each
forked agent stays within a memory budget read from /proc/PID/smaps_rollup; exact consensus over the
bus ends with the evaluator's bits under drops, duplicates and delays; a swarm the machine cannot
hold is refused in one line before anything starts.
"""
from __future__ import annotations

import re
import threading
import time
import tomllib
from pathlib import Path

import pytest
import torch

from deploy.capacity import smaps_mb
from support.swarm import alive, read_predictions, vectorized

ROOT = Path(__file__).resolve().parent.parent

# A forked agent's own pages (Private_Dirty: what it wrote after the fork: its Zenoh session, its tensors) and its
# PSS (those plus its share of the fork server's torch and maic, shared copy-on-write), once all 32 are up. Measured
# here (2026-12-22, 32 agents, mnist-f4t7): 26-28 MB private and 38-39 MB PSS each (median); an exec'd agent is 300-370 MB.
PRIVATE_MB, PSS_MB = 60, 100


class PeakMemory(threading.Thread):
    """The largest figures each agent process reached while all were up, read every 0.2 s (PSS splits the fork
    server's shared pages among the processes that map them: while few agents exist, at the start and at the end,
    each one's share is large, so it is read only while the whole swarm shares them)."""

    def __init__(self, swarm, agents: int):
        super().__init__(daemon=True)
        self.swarm, self.agents = swarm, agents
        self.peak: dict[int, dict[str, float]] = {}
        self.halt = threading.Event()

    def run(self) -> None:
        while not self.halt.is_set():
            lines = [line for _, line in list(self.swarm.lines)]
            if sum(bool(re.search(r"agent \d+ of \d+ up", line)) for line in lines) < self.agents:
                self.halt.wait(0.2)
                continue
            pids = {int(m.group(1)): int(m.group(2)) for line in lines
                    if (m := re.search(r"started agent (\d+) \(pid (\d+)\)", line))}
            if len(pids) < self.agents or not all(alive(p) for p in pids.values()):
                return  # the swarm is shutting down: the last ones alive share the server's pages among fewer
            for i, pid in pids.items():
                seen = self.peak.setdefault(i, {})
                for k, v in smaps_mb(pid).items():
                    seen[k] = max(seen.get(k, 0.0), v)
            self.halt.wait(0.2)


@pytest.mark.slow
def test_32_forked_agents_predict_like_the_evaluator_within_their_memory_budget(checkpoint, test_set, own_fork_server, swarm,
                                                                               tmp_path):
    n, count, graph = 32, 256, "random:p=0.1,seed=1"
    pred = tmp_path / "pred.csv"
    s = swarm("--eval", str(checkpoint), "--agents", str(n), "--graph", graph, "--test-subset", str(count),
              "--batch-size", "64", "--predictions", str(pred))
    mem = PeakMemory(s, n)
    mem.start()
    try:
        rc = s.finish(timeout=240)
    finally:
        mem.halt.set()
        mem.join(5)
    assert rc == 0, s.text()
    _, predicted = read_predictions(pred)
    ev, *_ = vectorized(checkpoint, test_set, graph, n, count)
    assert predicted == ev.predicted.tolist()
    assert len(re.findall(r"agent \d+ of 32 up", s.text())) == n
    sampled = {i: m for i, m in mem.peak.items() if m}
    assert len(sampled) >= n // 2, f"read the memory of only {len(sampled)} agents"
    # every agent's own pages within the budget, and the agents' PSS on average (what the machine pays per agent;
    # one agent's PSS was seen at 164-181 MB in full-suite runs while its private pages were 28 MB)
    worst_private = max(m["Private_Dirty"] for m in sampled.values())
    mean_pss = sum(m["Pss"] for m in sampled.values()) / len(sampled)
    assert worst_private < PRIVATE_MB and mean_pss < PSS_MB, (worst_private, mean_pss, max(sampled.items(), key=lambda kv: kv[1]["Pss"]))


def test_the_fork_servers_entry_is_the_maic_script():
    """Forked agents run the function that `maic` runs (pyproject.toml's script), resolved by name."""
    from deploy import forkserver

    scripts = tomllib.loads((ROOT / "pyproject.toml").read_text())["project"]["scripts"]
    assert scripts["maic"] == forkserver.ENTRY


def test_a_swarm_too_large_for_the_memory_is_one_line_before_anything_starts(monkeypatch, capsys):
    from deploy import capacity
    from deploy.cli import main

    monkeypatch.setattr(capacity, "available_mb", lambda: 3000.0)
    started = time.monotonic()
    assert main(["swarm", "--eval", "mnist-f4t7", "--agents", "256", "--graph", "directed-ring",
                 "--start", "exec"]) == 2
    err = capsys.readouterr().err.strip().splitlines()
    assert len(err) == 1 and "256 agents need about" in err[0] and "2.9 GB available" in err[0], err
    assert "--start fork" in err[0]
    assert time.monotonic() - started < 5  # refused, not started


def test_the_capacity_figures_scale_with_the_start():
    from deploy import capacity

    assert capacity.needed_mb(256, "fork") < capacity.needed_mb(64, "exec")  # why fork is the default
    capacity.check(2, "fork", "peer")  # two agents fit any machine that runs the suite


def test_threads_that_outnumber_the_cores_across_a_swarms_processes_are_warned_of():
    from deploy.capacity import oversubscribed

    assert oversubscribed(4, 1, 2) == "" and oversubscribed(2, 2, 4) == ""  # one thread each, or room for all
    warning = oversubscribed(4, 2, 2)
    assert "4 processes takes 2 torch threads, 8 on 2 cores" in warning and warning.endswith("--threads 1 is faster here")
    assert oversubscribed(10, 4, 16).endswith("--threads 1 is faster here") and "--threads 2 " in oversubscribed(4, 8, 8)


def test_a_mesh_of_peers_too_large_is_refused_in_one_line(capsys):
    from deploy.cli import main

    assert main(["swarm", "--eval", "mnist-f4t7", "--agents", "128", "--graph", "directed-ring", "--zenoh-mode", "peer"]) == 2
    err = capsys.readouterr().err.strip().splitlines()
    assert len(err) == 1 and "128 agents as a mesh of peers (8128 links)" in err[0] and "--zenoh-mode client" in err[0], err


@pytest.mark.parametrize("graph_name", ["directed-ring", "random:p=0.3,seed=2"])
def test_exact_consensus_over_the_bus_with_faults_has_the_evaluators_bits(graph_name):
    """Every agent's own exact driver in a thread over one hub, links dropping, duplicating and delaying payloads:
    each ends with the bits of the evaluator's mean (agents/exact_consensus.team_mean) and its class."""
    from agents.consensus_all import agree_over_bus
    from agents.exact_consensus import team_mean, team_of
    from agents.graph import load_graph
    from agents.swarm_config import SwarmConfig
    from bus.session import free_port

    graph = load_graph(graph_name, 6)
    q = torch.randn(graph.n, 5, 10, generator=torch.Generator().manual_seed(3))
    swarm = SwarmConfig(run="exact", hub=f"tcp/127.0.0.1:{free_port()}", step_timeout=10, msg_wait=0.05,
                        faults="drop=0.2,dup=0.2,delay=3ms,seed=4").validate()
    results, nodes = agree_over_bus(graph, q, swarm, 60, method="exact")
    assert all(not isinstance(r, Exception) for r in results.values()), results
    mean = team_mean(team_of(q.float()))  # q is agent-major (N, G, M)
    for r in results.values():
        assert torch.equal(r.value.float(), mean) and torch.equal(r.classes, mean.argmax(-1))
    counts = [node.injector.counts for node in nodes]
    assert sum(c["dropped"] for c in counts) > 0 and sum(c["duplicated"] for c in counts) > 0
