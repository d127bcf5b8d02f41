"""Training throughput of the vectorized trainer: images/s and achieved FLOP/s vs the machine's peak.

Runs the trainer's own update (rollout -> generalized PG loss -> Adam step) on random images of
MNIST's shape, so it needs no dataset. Prints one JSON line. The figure is the best of --repeats
timed blocks of --batches updates each, so a busy neighbour process inflates it less.

    python benchmarks/train_throughput.py --agents 2 --window 4 --horizon 7 --rollouts 4 --batch-size 64 --stage 1
"""
from __future__ import annotations

import argparse
import json
import platform
import time

import torch
from torch.utils.flop_counter import FlopCounterMode

from agents import world
from deploy.cli import add_config_flags, config_from_args
from learner.loss import generalized_pg_loss, reward
from learner.rollout import rollout
from learner.train import make_optimizer, prepare
from agents.data import ImageSet

OPTIONS = ("agents", "graph", "window", "stride", "horizon", "rollouts", "batch_size", "layout", "hidden", "message",
           "conv1", "conv2", "reward", "threads", "device", "seed")


def peak_matmul_flops(size: int = 2048, reps: int = 10) -> float:
    a, b = torch.rand(size, size), torch.rand(size, size)
    for _ in range(3):
        a @ b
    best = float("inf")
    for _ in range(3):
        t = time.perf_counter()
        for _ in range(reps):
            a @ b
        best = min(best, (time.perf_counter() - t) / reps)
    return 2 * size**3 / best


def main() -> None:
    parser = argparse.ArgumentParser(description=__doc__, formatter_class=argparse.RawDescriptionHelpFormatter)
    add_config_flags(parser, only=OPTIONS)
    parser.add_argument("--stage", type=int, choices=(1, 2), default=1)
    parser.add_argument("--batches", type=int, default=30, help="updates per timed block")
    parser.add_argument("--repeats", type=int, default=5, help="timed blocks; the best counts")
    args = parser.parse_args()
    cfg = config_from_args(args)
    gen = torch.Generator().manual_seed(0)
    fake = ImageSet(torch.rand(cfg.batch_size * 4, 1, 28, 28, generator=gen), torch.randint(0, 10, (cfg.batch_size * 4,), generator=gen), 10, "random")
    run = prepare(cfg, fake, fake)
    net, wcfg = run.net, cfg.world_config()
    opt = make_optimizer(net, args.stage, cfg)
    policy = "uniform" if args.stage == 1 else "sample"
    B, R, N = cfg.batch_size, cfg.rollouts, cfg.agents

    def update() -> None:
        idx = torch.randint(0, len(fake), (B,), generator=gen)
        p0 = world.initial_poses(wcfg.layout, B * R, N, 28, 28, cfg.window, gen).view(B, R, N, 2)
        out = rollout(net, fake.images[idx], p0, run.mix, wcfg, policy, generator=gen)
        loss = generalized_pg_loss(out.log_prob, reward(out.q_bar, fake.labels[idx], cfg.reward), cfg.baseline)
        opt.zero_grad(set_to_none=True)
        loss.backward()
        opt.step()

    for _ in range(5):
        update()
    with FlopCounterMode(display=False) as counter:
        update()
    flops_per_update = counter.get_total_flops()
    best = float("inf")
    for _ in range(args.repeats):
        t = time.perf_counter()
        for _ in range(args.batches):
            update()
        best = min(best, (time.perf_counter() - t) / args.batches)
    peak = peak_matmul_flops()
    print(json.dumps({
        "stage": args.stage, "agents": N, "window": cfg.window, "stride": cfg.stride or cfg.window, "horizon": cfg.horizon,
        "rollouts": R, "batch_size": B, "conv": [cfg.conv1, cfg.conv2],
        "images_per_s": round(B / best, 1), "ms_per_update": round(best * 1e3, 2),
        "model_gflop_per_update": round(flops_per_update / 1e9, 4),
        "achieved_gflop_s": round(flops_per_update / best / 1e9, 2), "peak_matmul_gflop_s": round(peak / 1e9, 1),
        "fraction_of_peak": round(flops_per_update / best / peak, 4),
        "threads": torch.get_num_threads(), "torch": torch.__version__, "cpu": platform.processor() or platform.machine(),
    }))


if __name__ == "__main__":
    main()
