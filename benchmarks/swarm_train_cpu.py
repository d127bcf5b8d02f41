"""Where a swarm training's time goes: CPU seconds per role against the vectorized trainer's.

Runs `maic train` and then `maic swarm --train` on one recipe (one torch thread each), reads every
swarm process's CPU time from /proc while it runs (the forked children name themselves
`maic-world`, `maic-agent-i`, `maic-learner`: deploy/forkserver.py), and reports per role its CPU
seconds, the wall times, and how busy the machine's cores were. Both runs end with the same weights
(tests/test_swarm.py), so the difference is the swarm's cost: the agents' own forward passes, the
learner's replay of them, and the bus.

    MAIC_DATA_DIR=... python benchmarks/swarm_train_cpu.py [--train-subset 16384] [--out DIR]

writes benchmarks/results/swarm_train_cpu.json.
"""
from __future__ import annotations

import argparse
import json
import os
import resource
import subprocess
import sys
import tempfile
import time
from collections import defaultdict
from pathlib import Path

ROOT = Path(__file__).resolve().parents[1]
TICK = os.sysconf("SC_CLK_TCK")


def cpu_of(pid: int) -> tuple[str, float] | None:
    """(comm, user + system CPU seconds) of a live process, None once it is gone."""
    try:
        comm = Path(f"/proc/{pid}/comm").read_text().strip()
        fields = Path(f"/proc/{pid}/stat").read_text().rpartition(")")[2].split()
    except OSError:
        return None
    return comm, (int(fields[11]) + int(fields[12])) / TICK


def timed(argv: list[str], log: Path) -> tuple[float, dict[str, float]]:
    """Wall seconds of `argv`, and the CPU seconds of every `maic-*` process seen while it ran, per role."""
    seen: dict[int, tuple[str, float]] = {}
    start = time.perf_counter()
    with log.open("w") as out:
        proc = subprocess.Popen(argv, stdout=out, stderr=subprocess.STDOUT)
        while proc.poll() is None:
            for pid in (int(name) for name in os.listdir("/proc") if name.isdigit()):
                got = cpu_of(pid)
                if got and (got[0].startswith("maic-") or pid == proc.pid):
                    seen[pid] = ("maic-supervisor" if pid == proc.pid else got[0], got[1])  # its last reading
            time.sleep(0.5)
    wall = time.perf_counter() - start
    if proc.returncode:
        sys.exit(f"{argv[1]} failed ({proc.returncode}); see {log}")
    roles: dict[str, float] = defaultdict(float)
    for comm, cpu in seen.values():
        roles["agents" if comm.startswith("maic-agent") else comm.removeprefix("maic-")] += cpu
    return wall, dict(roles)


def main() -> None:
    ap = argparse.ArgumentParser(description=__doc__, formatter_class=argparse.RawDescriptionHelpFormatter)
    ap.add_argument("--train-subset", type=int, default=16384)
    ap.add_argument("--out", default="", help="run folder (default: a temporary one)")
    args = ap.parse_args()
    recipe = ["--rollouts", "4", "--epochs-walk", "1", "--epochs-policy", "1", "--reward", "ce", "--baseline", "--threads", "1",
              "--train-subset", str(args.train_subset), "--test-subset", "2000"]
    out = Path(args.out or tempfile.mkdtemp(prefix="swarm_cpu_"))
    out.mkdir(parents=True, exist_ok=True)
    maic = [sys.executable, "-m", "deploy.cli"]
    before = resource.getrusage(resource.RUSAGE_CHILDREN)
    train_wall, _ = timed([*maic, "train", *recipe, "--no-progress", "--out", str(out / "train")], out / "train.log")
    after = resource.getrusage(resource.RUSAGE_CHILDREN)
    train_cpu = (after.ru_utime - before.ru_utime) + (after.ru_stime - before.ru_stime)
    swarm_wall, roles = timed([*maic, "swarm", "--train", *recipe, "--out", str(out / "swarm")], out / "swarm.log")
    cores = os.cpu_count() or 1
    fig = {
        "recipe": " ".join(recipe), "cores": cores,
        "train": {"wall_s": round(train_wall, 1), "cpu_s": round(train_cpu, 1)},
        "swarm": {"wall_s": round(swarm_wall, 1), "cpu_s": {k: round(v, 1) for k, v in sorted(roles.items())},
                  "cpu_total_s": round(sum(roles.values()), 1),
                  "cores_busy": round(sum(roles.values()) / (swarm_wall * cores), 3)},
        "wall_ratio": round(swarm_wall / train_wall, 2),
        "cpu_ratio": round(sum(roles.values()) / train_cpu, 2),
    }
    print(json.dumps(fig, indent=1))
    dest = ROOT / "benchmarks" / "results" / "swarm_train_cpu.json"
    dest.write_text(json.dumps(fig, indent=1) + "\n")


if __name__ == "__main__":
    main()
