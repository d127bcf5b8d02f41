"""A seeded chaos driver for `maic swarm --train`: SIGKILLs its processes at seeded random times, and
the digest that says whether the run still ended with the bits of an undisturbed one.

    python -m deploy.chaos --seed 1 --kills 6 --gap 2,5 --out runs/chaos -- \\
        --agents 2 --graph complete --window 8 --train-subset 2048 --epochs-walk 1 --epochs-policy 1 ...

runs `maic swarm --train ARGS --out OUT --restarts K` and, once training has begun (the world's
first metrics row), kills one victim after each gap: the gaps are drawn uniformly from --gap, the
victims from the world, the learner and the agents so that each role comes up (a seeded shuffle of
them, repeated). `--whole-swarm-at T` instead SIGKILLs everything at once (the supervisor included)
T s into training, then runs `maic swarm --train --out OUT --restarts K --resume`: the folder alone
says which run it continues. It prints a JSON report: the kills,
the wall time, the batches run again (the world's journal) and the run's digest.

`digest(folder)` is what an undisturbed and a disturbed run must share: every tensor of last.pt
(model, optimizer, torch RNG; sha256 of the bytes) with its stage, epoch and version, the results of
every metrics row (learner/journal.RESULTS: timing and fault counters aside), and the learner's
per-update losses (learner_updates.jsonl, without the world's batch ids).
"""
from __future__ import annotations

import argparse
import hashlib
import json
import os
import random
import re
import signal
import subprocess
import sys
import threading
import time
from dataclasses import dataclass, field
from pathlib import Path
from typing import Any

STARTED = re.compile(r"\[swarm\] started (world|learner|agent \d+|fork server) \(pid (\d+)\)")
TRAINING = re.compile(r"\[world\] epoch 0 \(stage")  # the first metrics row: the swarm is up and training
ROW = re.compile(r"\[world\] epoch \d+ \(stage")
BACK = {  # the line that says the swarm is whole again after a kill of ...
    "agent": r"\[world\] {victim} is back",
    "learner": r"\[world\] the learner restarted at weights version",
    "world": r"\[world\] (the learner is at weights version|the world's journal says)",
    "everything": r"\[world\] (the learner is at weights version|the world's journal says)",
}
METRICS, UPDATES = "swarm_metrics.jsonl", "learner_updates.jsonl"


# ------------------------------------------------------------------------------------- digest


def tensor_digest(obj: Any) -> Any:
    """The same nesting with every tensor replaced by its dtype, shape and the sha256 of its bytes."""
    import torch

    if isinstance(obj, torch.Tensor):
        t = obj.detach().cpu().contiguous()
        return f"{t.dtype}{tuple(t.shape)}:{hashlib.sha256(t.reshape(-1).view(torch.uint8).numpy().tobytes()).hexdigest()[:20]}"
    if isinstance(obj, dict):
        return {str(k): tensor_digest(v) for k, v in obj.items()}
    if isinstance(obj, (list, tuple)):
        return [tensor_digest(v) for v in obj]
    return obj


def digest(folder: str | Path) -> dict[str, Any]:
    import torch

    from learner.journal import comparable

    folder = Path(folder)
    data = torch.load(folder / "last.pt", map_location="cpu", weights_only=True)
    ckpt = {k: tensor_digest(data[k]) for k in ("model", "optimizer", "torch_rng", "stage", "epoch", "weights_version")
            if k in data}
    ckpt["swarm"] = {k: v for k, v in data.get("swarm", {}).items() if k != "batch"}  # the world's ids differ
    if "metrics" in data:  # the last update's results, not its replay check (below)
        ckpt["metrics"] = tensor_digest({k: v for k, v in data["metrics"].items() if k in ("loss", "reward")})
    rows = [comparable(json.loads(line)) for line in (folder / METRICS).read_text().splitlines() if line.strip()]
    # each update's results; not the world's batch ids, nor the replay check (staleness, gaps): in stage 1 the
    # agents may run a batch on its slot's version or the one before, as timing has it (learner/world_train.py)
    updates = [{k: v for k, v in json.loads(line).items() if k in ("slot", "version", "loss", "reward")}
               for line in (folder / UPDATES).read_text().splitlines() if line.strip()]
    return {"checkpoint": ckpt, "rows": rows, "updates": updates}


def differences(a: dict[str, Any], b: dict[str, Any], where: str = "") -> list[str]:
    """Where two digests differ (paths into them); [] when they are equal."""
    if isinstance(a, dict) and isinstance(b, dict):
        return [d for k in sorted(set(a) | set(b)) for d in differences(a.get(k), b.get(k), f"{where}/{k}")]
    if isinstance(a, list) and isinstance(b, list) and len(a) == len(b):
        return [d for i, (x, y) in enumerate(zip(a, b)) for d in differences(x, y, f"{where}[{i}]")]
    return [] if a == b else [f"{where}: {a!r} != {b!r}"[:300]]


# ----------------------------------------------------------------------------------- the swarm


class SwarmProcess:
    """`maic swarm ...` in the background: its stderr kept (and teed to `log`), its children's pids by name."""

    def __init__(self, argv: list[str], log: Path | None = None, env: dict[str, str] | None = None):
        self.started = time.monotonic()
        self.proc = subprocess.Popen([sys.executable, "-m", "deploy.cli", "swarm", *argv], stdout=subprocess.PIPE,
                                     stderr=subprocess.PIPE, text=True, env={**os.environ, "PYTHONUNBUFFERED": "1", **(env or {})})
        self.lines: list[tuple[float, str]] = []
        self.pids: dict[str, int] = {}
        self.every_pid: list[int] = []
        self.stdout = ""
        self._log = open(log, "a") if log else None
        self._cond = threading.Condition()
        threading.Thread(target=self._read, daemon=True).start()
        threading.Thread(target=self._read_stdout, daemon=True).start()

    def _read_stdout(self) -> None:
        self.stdout = self.proc.stdout.read()

    def _read(self) -> None:
        for line in self.proc.stderr:
            line = line.rstrip("\n")
            m = STARTED.search(line)
            with self._cond:
                if m:
                    self.pids[m.group(1)] = int(m.group(2))
                    self.every_pid.append(int(m.group(2)))
                self.lines.append((time.monotonic(), line))
                self._cond.notify_all()
            if self._log:
                self._log.write(f"{time.monotonic() - self.started:8.2f} {line}\n")
                self._log.flush()
        with self._cond:
            self._cond.notify_all()

    def wait_line(self, pattern: re.Pattern, timeout: float) -> bool:
        deadline = time.monotonic() + timeout
        with self._cond:
            while not any(pattern.search(line) for _, line in self.lines):
                left = deadline - time.monotonic()
                if left <= 0 or self.proc.poll() is not None:
                    return any(pattern.search(line) for _, line in self.lines)
                self._cond.wait(min(left, 0.2))
        return True

    def back_after(self, when: float, victim: str) -> float | None:
        """Seconds from `when` (monotonic) to the first line saying the swarm recovered from killing `victim`."""
        rx = re.compile(BACK[victim.split()[0]].format(victim=victim))
        with self._cond:
            return next((t - when for t, line in self.lines if t >= when and rx.search(line)), None)

    def kill(self, name: str) -> int | None:
        """SIGKILL the current process of `name` ('world', 'learner', 'agent 1'); its pid, or None if none lives."""
        with self._cond:
            pid = self.pids.get(name)
        if pid is None or not _alive(pid):
            return None
        os.kill(pid, signal.SIGKILL)
        return pid

    def kill_all(self) -> list[int]:
        """SIGKILL the supervisor, its fork server and every child at once: a power cut, as far as they can tell."""
        with self._cond:
            pids = [self.proc.pid] + list(self.pids.values())
        for pid in pids:
            try:
                os.kill(pid, signal.SIGKILL)
            except ProcessLookupError:
                pass
        return pids

    def finish(self, timeout: float) -> int:
        try:
            return self.proc.wait(timeout)
        except subprocess.TimeoutExpired:
            self.proc.send_signal(signal.SIGTERM)
            try:
                self.proc.wait(15)
            except subprocess.TimeoutExpired:
                self.proc.kill()
            raise RuntimeError(f"maic swarm still running after {timeout:g} s:\n{self.text()[-4000:]}") from None
        finally:
            time.sleep(0.2)
            if self._log:
                self._log.flush()

    def leftovers(self, wait: float = 10.0) -> list[int]:
        """Children still alive (none should be, once the supervisor is gone)."""
        deadline = time.monotonic() + wait
        while time.monotonic() < deadline and any(_alive(p) for p in self.every_pid):
            time.sleep(0.1)
        return [p for p in self.every_pid if _alive(p)]

    def text(self) -> str:
        with self._cond:
            return "\n".join(line for _, line in self.lines)


def _alive(pid: int) -> bool:
    from deploy.lifecycle import alive

    return alive(pid)


# ------------------------------------------------------------------------------------ the plan


@dataclass
class KillPlan:
    """Seeded: the gaps between kills (uniform in [low, high] s) and the victims (a shuffle of the roles, repeated)."""

    seed: int
    kills: int
    agents: int
    gap: tuple[float, float] = (2.0, 5.0)
    roles: tuple[str, ...] = ()

    def schedule(self) -> list[tuple[float, str]]:
        rng = random.Random(self.seed)
        roles = list(self.roles or ("world", "learner", *(f"agent {i}" for i in range(self.agents))))
        victims: list[str] = []
        while len(victims) < self.kills:
            batch = roles[:]
            rng.shuffle(batch)
            victims += batch
        return [(rng.uniform(*self.gap), v) for v in victims[: self.kills]]


@dataclass
class Report:
    rc: int = 0
    seconds: float = 0.0  # wall time of the whole run (all its `maic swarm` commands)
    train_seconds: float = 0.0  # the last command's first metrics row to its last (training and the test evaluations)
    kills: list[dict[str, Any]] = field(default_factory=list)  # at (s from the start), victim, pid, back_s (to recovery)
    reruns: int = 0  # training batches run again (the world's journal: slot records beyond the first)
    mismatches: int = 0  # re-runs whose result differed from the first run's (0: deterministic)
    world_starts: int = 0
    leftovers: list[int] = field(default_factory=list)
    text: str = ""


def run(swarm_args: list[str], out: Path, plan: KillPlan | None = None, whole_swarm_at: float = 0.0,
        timeout: float = 600.0, log: Path | None = None, restarts: int = 1000) -> Report:
    """One training through `maic swarm` with the kills of `plan` (none: undisturbed), or a whole-swarm
    SIGKILL `whole_swarm_at` s into training followed by the same command with --resume."""
    from learner import journal

    argv = ["--train", *swarm_args, "--out", str(out), "--restarts", str(restarts)]
    rep = Report()
    t0 = time.monotonic()
    swarm = SwarmProcess(argv, log)
    texts = []
    try:
        if plan is not None or whole_swarm_at > 0:
            if not swarm.wait_line(TRAINING, timeout):
                raise RuntimeError(f"the swarm never started training:\n{swarm.text()[-4000:]}")
        if whole_swarm_at > 0:
            time.sleep(whole_swarm_at)
            if swarm.proc.poll() is None:
                now = time.monotonic()
                rep.kills.append({"at": round(now - t0, 2), "victim": "everything", "pids": swarm.kill_all(), "when": now})
                swarm.finish(30)
                rep.leftovers += swarm.leftovers()
                texts.append(swarm.text())
                swarm = SwarmProcess(["--train", "--out", str(out), "--restarts", str(restarts), "--resume"], log)
        for gap, victim in (plan.schedule() if plan is not None else []):
            time.sleep(gap)
            if swarm.proc.poll() is not None:
                break
            now = time.monotonic()
            pid = swarm.kill(victim)
            rep.kills.append({"at": round(now - t0, 2), "victim": victim, "pid": pid, "when": now})
        rep.rc = swarm.finish(timeout)
    finally:
        if swarm.proc.poll() is None:
            swarm.proc.kill()
        rep.seconds = time.monotonic() - t0
        rows = [when for when, line in swarm.lines if ROW.search(line)]
        rep.train_seconds = rows[-1] - rows[0] if rows else 0.0
        for k in rep.kills:
            when = k.pop("when")
            back = swarm.back_after(when, k["victim"]) if k.get("pid", 1) is not None else None
            k["back_s"] = round(back, 2) if back is not None else None
        rep.leftovers += swarm.leftovers()
        texts.append(swarm.text())
        rep.text = "\n".join(texts)
    if (out / journal.FILE).is_file():
        state = journal.read(out / journal.FILE)
        rep.reruns, rep.mismatches, rep.world_starts = state.reruns, state.mismatches, state.starts
    return rep


def main(argv: list[str] | None = None) -> int:
    p = argparse.ArgumentParser(prog="python -m deploy.chaos", description=__doc__.split("\n\n")[0])
    p.add_argument("--seed", type=int, default=0, help="seed of the kill times and victims (default: 0)")
    p.add_argument("--kills", type=int, default=6, help="processes to SIGKILL, one after each gap (default: 6)")
    p.add_argument("--gap", default="2,5", help="seconds between kills, drawn uniformly from LOW,HIGH (default: 2,5)")
    p.add_argument("--roles", default="", help="victims to draw from, comma-separated (default: world, learner, every agent)")
    p.add_argument("--whole-swarm-at", type=float, default=0.0, help="instead: SIGKILL everything T s into training, then --resume")
    p.add_argument("--agents", type=int, default=2, help="the swarm's --agents (also passed to it; default: 2)")
    p.add_argument("--out", required=True, help="the run folder (--out of maic swarm)")
    p.add_argument("--timeout", type=float, default=1800.0, help="seconds the run may take (default: 1800)")
    p.add_argument("--log", default="", help="append the swarm's stderr to this file")
    p.add_argument("swarm", nargs=argparse.REMAINDER, help="-- then `maic swarm --train`'s other flags")
    args = p.parse_args(argv)
    swarm_args = ["--agents", str(args.agents)] + [a for a in args.swarm if a != "--"]
    low, high = (float(x) for x in args.gap.split(","))
    plan = None if args.whole_swarm_at else KillPlan(args.seed, args.kills, args.agents, (low, high),
                                                      tuple(r.strip() for r in args.roles.split(",") if r.strip()))
    rep = run(swarm_args, Path(args.out), plan, args.whole_swarm_at, args.timeout, Path(args.log) if args.log else None)
    out = {k: v for k, v in rep.__dict__.items() if k != "text"}
    out["digest"] = digest(args.out) if rep.rc == 0 else None
    print(json.dumps(out))
    return rep.rc


if __name__ == "__main__":
    sys.exit(main())
