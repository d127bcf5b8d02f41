"""The CUDA path (`--device cuda`): rollouts, training, checkpoints and the throughput benchmark on
a GPU, each checked against the CPU.

Marked `cuda`: they run where torch sees a CUDA device (`pytest -m cuda` on a GPU machine) and skip
elsewhere with that reason. The device handling they rely on (data, generators and noise made on
the model's device, checkpoints saved from it and loaded onto the CPU) is the code every CPU test
runs with device "cpu".
"""
from __future__ import annotations

import json
import subprocess
import sys
from pathlib import Path

import pytest
import torch

from agents import world
from agents.config import ModelConfig, WorldConfig
from agents.graph import load_graph
from agents.net import AgentNet
from learner.checkpoint import load_model
from learner.config import TrainConfig
from learner.evaluate import evaluate
from learner.rollout import rollout, uniform_actions
from learner.train import prepare, train

pytestmark = [pytest.mark.cuda,
              pytest.mark.skipif(not torch.cuda.is_available(), reason="no CUDA device here (torch.cuda.is_available() is False)")]
ROOT = Path(__file__).resolve().parents[1]


@pytest.mark.parametrize("policy", ["uniform", "replay", "greedy"])
def test_a_rollout_on_cuda_matches_the_cpu(policy):
    torch.manual_seed(0)
    B, R, N = 8, 3, 3
    cpu = AgentNet(ModelConfig(window=4, hidden=32, message=8))
    gpu = AgentNet(ModelConfig(window=4, hidden=32, message=8)).cuda()
    gpu.load_state_dict(cpu.state_dict())
    wcfg = WorldConfig(window=4, horizon=5, layout="inner-random")
    gen = torch.Generator().manual_seed(1)
    images = torch.rand(B, 1, 28, 28, generator=gen)
    p0 = world.initial_poses(wcfg.layout, B * R, N, 28, 28, 4, gen).view(B, R, N, 2)
    mix = load_graph("directed-ring", N).mix_matrix()
    acts = uniform_actions(5, B, R, N, 4, gen, "cpu") if policy != "greedy" else None
    a = rollout(cpu, images, p0, mix, wcfg, policy, actions=acts)
    b = rollout(gpu, images.cuda(), p0.cuda(), mix.cuda(), wcfg, policy, actions=None if acts is None else acts.cuda())
    assert (a.q_bar - b.q_bar.cpu()).abs().max().item() < 1e-4
    assert (a.log_prob - b.log_prob.cpu()).abs().max().item() < 1e-4
    if policy == "greedy":  # argmax ties aside, the same moves
        assert (a.actions == b.actions.cpu()).float().mean().item() > 0.99


@pytest.mark.slow
def test_training_on_cuda_learns_and_its_checkpoint_evaluates_the_same_on_the_cpu(mnist_train, mnist_test, tmp_path):
    cfg = TrainConfig(agents=2, window=4, horizon=5, rollouts=2, batch_size=32, lr=3e-3, lr_policy=3e-3, reward="ce",
                      baseline=True, epochs_walk=2, epochs_policy=1, train_subset=2000, test_subset=500,
                      progress=False, device="cuda", out=str(tmp_path))
    path = train(cfg, run=prepare(cfg, mnist_train, mnist_test), plot=False)
    rows = [json.loads(line) for line in (tmp_path / "metrics.jsonl").read_text().splitlines()]
    assert rows[-1]["test_greedy"] > 0.3, rows
    net, data = load_model(path)  # onto the CPU
    assert all(p.device.type == "cpu" for p in net.parameters())
    run = prepare(TrainConfig.from_dict({**data["config"], "device": "cpu"}), mnist_train, mnist_test)
    ev = evaluate(net, run.test_set.images, run.test_set.labels, run.mix, run.cfg.world_config(), 2, "greedy")
    assert abs(ev.accuracy - rows[-1]["test_greedy"]) <= 2 / 500  # a tie broken otherwise on one or two images


@pytest.mark.slow
def test_the_throughput_benchmark_runs_on_cuda():
    out = subprocess.run([sys.executable, "benchmarks/train_throughput.py", "--device", "cuda", "--batches", "3",
                          "--repeats", "1", "--rollouts", "4"], cwd=ROOT, capture_output=True, text=True, timeout=300)
    assert out.returncode == 0, out.stderr
    row = json.loads(out.stdout.strip().splitlines()[-1])
    assert row["images_per_s"] > 0 and row["achieved_gflop_s"] > 0
