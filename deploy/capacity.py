"""What a swarm of N processes needs of this machine, checked before anything starts.

A swarm too large for the machine must be one clear line naming the limit, never a start that the
kernel's OOM killer ends halfway (64 exec'd agents did exactly that at 18.4 GB of PSS on 24 GB):
  memory        about BASE_MB for the supervisor, the fork server, the world and the learner, plus
                PER_AGENT_MB per agent (forked: its private pages and its share of the server's; exec'd:
                a whole interpreter with torch), against MemAvailable of /proc/meminfo;
  descriptors   a peer of the mesh holds a socket per other process (client mode: one), so the soft
                RLIMIT_NOFILE must cover them; it is raised to the hard limit when that is enough;
  the mesh      above PEER_MAX agents a mesh of peers is refused: at 128 (8,128 links) it held 29,597
                sockets, took 135 s to start and lost liveliness tokens, so its first batch failed 6 times.
The per-agent figures are measured by benchmarks/swarm_scale.py (docs/SWARM.md, "At scale") and
rounded up; a start that still runs out is named by `oom_hint` in the supervisor's error.
"""
from __future__ import annotations

import resource
from pathlib import Path

BASE_MB = 1200  # supervisor (hub), fork server, world (the dataset), learner
PER_AGENT_MB = {"fork": 70, "exec": 420}
FDS_PER_LINK, FDS_SPARE = 2, 256
PEER_MAX = 64  # the largest mesh of peers measured to work here (docs/SWARM.md, "Peer mesh or clients of the hub")


class CapacityError(ValueError):
    """The machine cannot hold the swarm asked for; the message names the limit and a way out."""


def available_mb() -> float | None:
    """MemAvailable in MB, None where /proc/meminfo does not say."""
    try:
        for line in Path("/proc/meminfo").read_text().splitlines():
            if line.startswith("MemAvailable:"):
                return int(line.split()[1]) / 1024
    except OSError:
        pass
    return None


def smaps_mb(pid: int) -> dict[str, float]:
    """Every figure of /proc/PID/smaps_rollup (Pss, Rss, Private_Dirty, Anonymous, ...) in MB; empty once the
    process is gone. What the per-agent figures above were measured with (benchmarks/swarm_scale.py)."""
    try:
        text = Path(f"/proc/{pid}/smaps_rollup").read_text()
    except OSError:
        return {}
    out = {}
    for line in text.splitlines():
        name, _, rest = line.partition(":")
        if rest.endswith(" kB"):
            out[name] = int(rest.split()[0]) / 1024
    return out


def needed_mb(agents: int, start: str) -> float:
    return BASE_MB + agents * PER_AGENT_MB[start]


def check(agents: int, start: str, mode: str) -> None:
    """CapacityError when `agents` processes started by `start` in Zenoh `mode` cannot fit here."""
    if mode == "peer" and agents > PEER_MAX:
        raise CapacityError(f"{agents} agents as a mesh of peers ({agents * (agents - 1) // 2} links): above {PEER_MAX} the "
                            "mesh fails here (at 128: 29,597 sockets, 135 s to start, liveliness lost); use --zenoh-mode "
                            "client or auto (a star of clients through the hub)")
    have = available_mb()
    need = needed_mb(agents, start)
    if have is not None and need > have:
        hint = "; forked agents need far less: --start fork" if start == "exec" else ""
        raise CapacityError(f"{agents} agents need about {need / 1024:.1f} GB of memory ({PER_AGENT_MB[start]} MB per "
                            f"{start}ed agent + {BASE_MB} MB), and this machine has {have / 1024:.1f} GB available: "
                            f"run fewer agents{hint}")
    links = agents + 3 if mode == "peer" else 1
    want = links * FDS_PER_LINK + FDS_SPARE
    soft, hard = resource.getrlimit(resource.RLIMIT_NOFILE)
    if soft != resource.RLIM_INFINITY and soft < want:
        if hard == resource.RLIM_INFINITY or hard >= want:
            resource.setrlimit(resource.RLIMIT_NOFILE, (want if hard == resource.RLIM_INFINITY else hard, hard))
        else:
            raise CapacityError(f"{agents} agents on a mesh of peers need about {want} open files per process and the "
                                f"limit is {hard} (ulimit -n): use --zenoh-mode client, or raise the limit")


def oversubscribed(processes: int, threads: int, cores: int) -> str:
    """A warning where every one of a swarm's `processes` taking `threads` torch threads outnumbers the cores,
    else ''. The agents of a batch and the learner run at once, and torch's threads then wait on each other: on
    2 cores benchmarks/swarm_train_cpu.py's recipe through the swarm took 3.0x the trainer's time with both at
    --threads 2, against 1.8x with both at --threads 1 (docs/SWARM.md, 2026-12-25)."""
    if threads <= 1 or processes * threads <= cores:
        return ""
    return (f"--threads {threads}: each of the swarm's {processes} processes takes {threads} torch threads, "
            f"{processes * threads} on {cores} cores; they slow each other down (docs/SWARM.md), "
            f"--threads {max(1, cores // processes)} is faster here")


def oom_hint(rc: int) -> str:
    """A note for a child killed by SIGKILL that nobody sent: the OOM killer, when memory is short."""
    have = available_mb()
    if rc == -9 and have is not None and have < 1024:
        return f" (out of memory? {have:.0f} MB available now)"
    return ""
