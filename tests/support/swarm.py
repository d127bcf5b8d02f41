"""`maic swarm` as the tests run it: in the background, its stderr lines kept with their arrival times.

The process-cleaning `swarm` fixture (tests/conftest.py) starts these and checks that every process
is gone afterwards; `vectorized` is the in-process evaluator that a swarm's predictions must equal.
"""
from __future__ import annotations

import csv
import os
import re
import signal
import subprocess
import sys
import threading
import time
from pathlib import Path


class Swarm:
    """`maic swarm ...` in the background; its stderr lines kept with their arrival times."""

    def __init__(self, *args: str, cwd: Path, data: Path):
        env = {**os.environ, "MAIC_DATA_DIR": str(data), "PYTHONUNBUFFERED": "1"}
        self.proc = subprocess.Popen([sys.executable, "-m", "deploy.cli", "swarm", *args], cwd=str(cwd), env=env,
                                     stdout=subprocess.PIPE, stderr=subprocess.PIPE, text=True)
        self.lines: list[tuple[float, str]] = []
        self.stdout = ""
        self._cond = threading.Condition()
        self._reader = threading.Thread(target=self._read, daemon=True)
        self._reader.start()
        self._out_reader = threading.Thread(target=self._read_stdout, daemon=True)
        self._out_reader.start()

    def _read_stdout(self) -> None:
        self.stdout = self.proc.stdout.read()

    def _read(self) -> None:
        for line in self.proc.stderr:
            with self._cond:
                self.lines.append((time.monotonic(), line.rstrip("\n")))
                self._cond.notify_all()

    def wait_line(self, pattern: str, timeout: float = 60.0, after: float = 0.0) -> tuple[float, re.Match]:
        rx = re.compile(pattern)
        deadline = time.monotonic() + timeout
        with self._cond:
            while True:
                for when, line in self.lines:
                    m = rx.search(line)
                    if m and when >= after:
                        return when, m
                left = deadline - time.monotonic()
                if left <= 0 or self.proc.poll() is not None and not self._reader.is_alive():
                    raise AssertionError(f"no line matching {pattern!r}; output:\n{self.text()}")
                self._cond.wait(min(left, 0.2))

    def pid(self, name: str) -> int:
        return int(self.wait_line(rf"started {name} \(pid (\d+)\)")[1].group(1))

    def pids(self) -> list[int]:
        return [int(m.group(1)) for _, line in list(self.lines) if (m := re.search(r"\(pid (\d+)\)", line))]

    def finish(self, timeout: float = 120.0) -> int:
        try:
            self.proc.wait(timeout=timeout)
        except subprocess.TimeoutExpired:
            self.kill()
            raise AssertionError(f"swarm still running after {timeout} s; output:\n{self.text()}")
        self._reader.join(5)
        self._out_reader.join(5)
        return self.proc.returncode

    def kill(self) -> None:
        if self.proc.poll() is None:
            self.proc.send_signal(signal.SIGTERM)
            try:
                self.proc.wait(15)
            except subprocess.TimeoutExpired:
                self.proc.kill()
                self.proc.wait()

    def text(self) -> str:
        return "\n".join(line for _, line in list(self.lines))


def alive(pid: int) -> bool:
    try:
        os.kill(pid, 0)
    except ProcessLookupError:
        return False
    try:  # a zombie is dead too
        return Path(f"/proc/{pid}/stat").read_text().split()[2] != "Z"
    except OSError:
        return False


def stop_all(started: list[Swarm]) -> list[int]:
    """Stop every swarm; SIGKILL what is still alive 10 s later, and return those orphans' pids."""
    orphans = []
    for s in started:
        s.kill()
        deadline = time.monotonic() + 10
        while any(alive(p) for p in s.pids()) and time.monotonic() < deadline:
            time.sleep(0.1)
        left = [p for p in s.pids() if alive(p)]
        for p in left:
            os.kill(p, signal.SIGKILL)
        orphans += left
    return orphans


def read_predictions(path: Path) -> tuple[list[int], list[int]]:
    with open(path) as fh:
        rows = list(csv.DictReader(fh))
    return [int(r["label"]) for r in rows], [int(r["predicted"]) for r in rows]


def vectorized(checkpoint: Path, test_set, graph: str, agents: int, count: int):
    """The in-process evaluator (learner/evaluate.py) on the first `count` images: (result, net, cfg, mix)."""
    from agents.graph import load_graph
    from learner.checkpoint import load_model
    from learner.config import TrainConfig
    from learner.evaluate import evaluate

    net, data = load_model(checkpoint)
    cfg = TrainConfig.from_dict(data["config"])
    mix = load_graph(graph, agents).mix_matrix()
    images, labels = test_set.images[:count], test_set.labels[:count]
    ev = evaluate(net, images, labels, mix, cfg.world_config(), agents, "greedy", seed=0, communicate=cfg.communicate)
    return ev, net, cfg, mix


# The learning-rate schedule of a swarm's learner, checked on a training swarm that passes these flags (2 walk
# epochs and 1 policy epoch): tests/test_secure.py's training swarm where cryptography is installed, else
# tests/test_swarm.py's own (one swarm fewer per run: the schedule and the transport are independent).
LR_SCHEDULE_FLAGS = ("--epochs-walk", "2", "--epochs-policy", "1", "--lr", "0.004", "--lr-policy", "0.002",
                     "--lr-schedule", "cosine", "--policy-trains", "all")


def check_lr_schedule(out: Path) -> None:
    """--lr-schedule cosine: the learner set each epoch's rate as the vectorized trainer does (the checkpoint after
    each epoch holds the rate Adam used in it), and --policy-trains all reached it (stage 2 trained every module)."""
    import torch

    from learner.config import TrainConfig
    from learner.schedule import learning_rate

    cfg = TrainConfig(epochs_walk=2, epochs_policy=1, lr=0.004, lr_policy=0.002, lr_schedule="cosine")
    rates = [torch.load(out / f"epoch{e:03d}.pt", map_location="cpu", weights_only=True)["optimizer"]["param_groups"][0]["lr"]
             for e in (1, 2)]
    assert rates == [learning_rate(cfg, 0), learning_rate(cfg, 1)] == [0.004, 0.002]
    last = torch.load(out / "last.pt", map_location="cpu", weights_only=True)
    assert last["stage"] == 2 and last["optimizer"]["param_groups"][0]["lr"] == learning_rate(cfg, 2) == 0.002
    # stage 2 trained every module: the optimizer holds all of the network's parameters
    assert len(last["optimizer"]["param_groups"][0]["params"]) == len(last["model"])
