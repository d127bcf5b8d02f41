"""One `maic swarm --eval` run for the benchmarks: its summary JSON, its wall-clock and its log.

The benchmarks that time whole swarms (swarm_throughput, secure_cost, lossy_links, watch_overhead)
run them through this one function, so that they start and read a swarm the same way.
"""
from __future__ import annotations

import json
import subprocess
import sys
import tempfile
import time
from pathlib import Path

ROOT = Path(__file__).resolve().parents[1]


def swarm_eval(model: str | Path, agents: int, graph: str, images: int, *extra: str, env: dict | None = None,
               timeout: float = 900) -> tuple[dict, str]:
    """(the swarm's --summary JSON with "wall_s" added, its stderr) of `maic swarm --eval MODEL ... EXTRA`;
    a RuntimeError with the command and the log's tail when it fails."""
    with tempfile.TemporaryDirectory(prefix="maic-bench-") as tmp:
        summary = Path(tmp) / "summary.json"
        cmd = [sys.executable, "-m", "deploy.cli", "swarm", "--eval", str(model), "--agents", str(agents), "--graph", graph,
               "--test-subset", str(images), "--summary", str(summary), *extra]
        t0 = time.perf_counter()
        proc = subprocess.run(cmd, cwd=ROOT, env=env, capture_output=True, text=True, timeout=timeout)
        if proc.returncode != 0:
            raise RuntimeError(f"{' '.join(cmd)}: exit {proc.returncode}\n{proc.stderr[-3000:]}")
        fig = json.loads(summary.read_text())
    fig["wall_s"] = time.perf_counter() - t0
    return fig, proc.stderr
