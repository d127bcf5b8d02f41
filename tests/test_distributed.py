"""Data-parallel training (learner/distributed.py): P processes give the updates of one.

Each case runs the real command (`maic train --nproc 2`, spawned processes over gloo) against one
process (the same command, run in the test's own process) on the same data and seed, with a last
batch of one image (so one process has an empty share), through both stages, and a resume in the
middle.
"""
from __future__ import annotations

import json
import subprocess
import sys
import time
from pathlib import Path

import pytest
import torch

from learner.distributed import Group

# --augment-shift: each process takes its share of the batch's shifts too
ARGS = ["--train-subset", "129", "--test-subset", "200", "--batch-size", "64", "--rollouts", "3",
        "--horizon", "5", "--epochs-policy", "1", "--augment-shift", "1", "--no-progress", "--threads", "1"]


def maic_train(out, *extra, data):
    """The command run to its end; while it runs, the parent's memory map is read every 0.1 s: a parent of
    --nproc only starts and waits (learner/launch.py), so it must never map torch's library."""
    cmd = [sys.executable, "-m", "deploy.cli", "train", *ARGS, "--data-dir", str(data), "--out", str(out), *extra]
    with subprocess.Popen(cmd, stdout=subprocess.PIPE, stderr=subprocess.PIPE, text=True) as proc:
        reads, torch_mapped = 0, False
        while proc.poll() is None:
            try:
                maps = Path(f"/proc/{proc.pid}/maps").read_text()
            except OSError:  # it exited between poll and read
                break
            reads, torch_mapped = reads + 1, torch_mapped or "libtorch" in maps
            time.sleep(0.1)
        stdout, stderr = proc.communicate(timeout=300)
    done = subprocess.CompletedProcess(cmd, proc.returncode, stdout, stderr)
    assert done.returncode == 0, done.stderr[-3000:]
    assert reads > 10 and not torch_mapped, (reads, torch_mapped)
    return done


def weights(path):
    return torch.load(path, weights_only=False)["model"]


def rows(path):
    return [json.loads(line) for line in path.read_text().splitlines()]


def test_shares_cover_a_batch_once():
    for n in (0, 1, 5, 64):
        for size in (1, 2, 3):
            got = [i for r in range(size) for i in range(n)[Group(r, size).share(n)]]
            assert got == list(range(n))


@pytest.fixture(scope="module")
def runs(tmp_path_factory, mnist_dir):
    from deploy.cli import main

    base = tmp_path_factory.mktemp("dp")
    # the reference, one process: the same command run here (in a subprocess it cost one more torch import, ~3 s)
    assert main(["train", *ARGS, "--data-dir", str(mnist_dir), "--out", str(base / "one"), "--epochs-walk", "2"]) == 0
    # two processes, stopped after epoch 1 and resumed: the resumed command crosses from stage 1 to stage 2 in
    # one run, the first from nothing to a checkpoint (an uninterrupted two-process run adds no transition)
    maic_train(base / "two", "--epochs-walk", "1", "--epochs-policy", "0", "--nproc", "2", data=mnist_dir)
    resumed = maic_train(base / "two", "--epochs-walk", "2", "--nproc", "2", "--resume", data=mnist_dir)
    return base, resumed


@pytest.mark.slow
def test_two_processes_make_the_updates_of_one(runs):
    base, _ = runs
    want, got = weights(base / "one" / "last.pt"), weights(base / "two" / "last.pt")
    worst = max((want[k] - got[k]).abs().max().item() for k in want)
    assert worst < 1e-4, worst  # float rounding only: the gradient sum is taken in another order
    assert any((want[k] - weights(base / "one" / "epoch001.pt")[k]).abs().max() > 1e-3 for k in want)  # it trained
    a, b = rows(base / "one" / "metrics.jsonl"), rows(base / "two" / "metrics.jsonl")
    assert [r["epoch"] for r in b] == [1, 2, 3]  # one row per epoch: written by rank 0 only
    assert [r["processes"] for r in a] == [1, 1, 1] and [r["processes"] for r in b] == [2, 2, 2]
    for x, y in zip(a, b):
        assert x["stage"] == y["stage"]
        assert abs(x["train_loss"] - y["train_loss"]) < 1e-4
        assert abs(x["train_accuracy"] - y["train_accuracy"]) < 1e-6


@pytest.mark.slow
def test_rank_zero_alone_reports_and_writes(runs):
    base, resumed = runs
    assert resumed.stdout.strip().splitlines() == [str(base / "two" / "last.pt")]  # one path, not one per process
    assert resumed.stderr.count("epoch 3 (stage 2)") == 1
    assert sorted(p.name for p in (base / "two").glob("*.pt")) == ["epoch001.pt", "epoch002.pt", "epoch003.pt", "last.pt"]
