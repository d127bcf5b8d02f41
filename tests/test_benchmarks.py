"""The training benchmarks run, at toy sizes, and print the JSON line their README figures come from."""
from __future__ import annotations

import json
import os
import subprocess
import sys
from pathlib import Path

import pytest

ROOT = Path(__file__).resolve().parents[1]
PEAK = "512"  # the peak's matmul side: 2048 (the default) took ~2.5 s of every toy run's few seconds of work
TOY = ["--agents", "2", "--window", "4", "--horizon", "3", "--rollouts", "2", "--batch-size", "4", "--threads", "1"]


def _run(script: str, *args: str) -> dict:
    env = {**os.environ, "PYTHONPATH": os.pathsep.join([str(ROOT / "benchmarks"), str(ROOT)])}
    out = subprocess.run([sys.executable, f"benchmarks/{script}", *TOY, *args], cwd=ROOT, env=env,
                         capture_output=True, text=True, timeout=300)
    assert out.returncode == 0, out.stderr
    return json.loads(out.stdout.strip().splitlines()[-1])


@pytest.mark.slow
def test_paired_updates_times_maic_and_plain_alternately():
    row = _run("paired_updates.py", "--stage", "2", "--updates", "3")
    assert row["stage"] == 2 and row["updates"] == 3 and row["rollouts"] == 2
    assert row["maic_ms_median"] > 0 and row["plain_ms_median"] > 0
    assert row["speedup_over_plain_median"] == pytest.approx(row["plain_ms_median"] / row["maic_ms_median"], rel=0.01)


@pytest.mark.slow
def test_train_throughput_reports_the_run_it_measured():
    row = _run("train_throughput.py", "--stage", "1", "--policy-trains", "all", "--batches", "2", "--repeats", "2", "--plain",
               "--nproc", "2", "--peak-size", PEAK)
    assert row["policy_trains"] == "all" and row["when"].endswith("UTC") and row["nproc"] == 2
    assert row["gradient_sum"] == "auto" and row["plain_threads"] == 2  # the plain update on both processes' cores
    assert row["images_per_s"] > 0 and row["plain_images_per_s"] > 0 and 0 < row["fraction_of_peak"] < 1
    assert row["speedup_over_plain"] == pytest.approx(row["images_per_s"] / row["plain_images_per_s"], rel=0.01)
    assert row["speedup_per_block_pair"] > 0 and row["peak_matmul_gflop_s"] > 0


@pytest.mark.slow
def test_train_throughput_on_mnist_images_says_so(mnist_dir):
    row = _run("train_throughput.py", "--images", "mnist", "--data-dir", str(mnist_dir), "--batches", "2", "--repeats", "1",
               "--peak-size", PEAK)
    assert row["images"] == "mnist" and row["images_per_s"] > 0


def test_benchmark_images_are_mnist_or_random(mnist_dir):
    import torch

    sys.path.insert(0, str(ROOT / "benchmarks"))
    from train_throughput import image_set
    from learner.config import TrainConfig

    mnist = image_set("mnist", 16, torch.Generator().manual_seed(0), TrainConfig(data_dir=str(mnist_dir)))
    assert mnist.images.shape == (16, 1, 28, 28) and (mnist.images == 0).float().mean() > 0.5  # the blank border
    rand = image_set("random", 16, torch.Generator().manual_seed(0))
    assert rand.images.shape == (16, 1, 28, 28) and not (rand.images == 0).any()
    with pytest.raises(ValueError, match="--images"):
        image_set("cifar", 4, torch.Generator())
