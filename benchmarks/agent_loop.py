"""One agent process's episode loop (agents/episode.py) with and without sharing percepts.

An agent perceives its B·R rows at every step; rollouts of one image at the same pose (all of them at
step 0, and more as a trained policy agrees with itself) need one percept, and so does a window that a
row saw at an earlier step. This times the loop as it is (agents/perception.SeenPercepts when R > 1:
each distinct window once per batch) against the two ways before it: each distinct window once per
step (agents/perception.perceive_rows) and every row perceived; alternated batch by batch in one
process, by thread CPU time, on the shipped model and MNIST's training images.

    MAIC_DATA_DIR=... python benchmarks/agent_loop.py [--model mnist-f4t7] [--rollouts 4] [--policies sample,uniform]
"""
from __future__ import annotations

import argparse
import json
import statistics
import time

import torch

from agents import episode, world
from agents.data import load_dataset
from agents.perception import perceive_each, perceive_rows
from agents.sources import data_dir
from learner.checkpoint import load_model
from learner.config import TrainConfig
from learner.models import resolve_model


class PerStep:
    """SeenPercepts' interface, each distinct window perceived once per step (the loop of c4c0d41)."""

    def __init__(self, net, images, window, capacity, decide):
        self.net, self.images, self.window, self.decide = net, images, window, decide

    def __call__(self, image_index, pose):
        return perceive_rows(self.net, self.images, image_index, pose, self.window, self.decide, uniform=False)


class EveryRow(PerStep):
    """Every row perceived: the loop before agents shared percepts."""

    def __call__(self, image_index, pose):
        return perceive_each(self.net, self.images, image_index, pose, self.window, self.decide)


def main(argv: list[str] | None = None) -> list[dict]:
    ap = argparse.ArgumentParser(description=__doc__, formatter_class=argparse.RawDescriptionHelpFormatter)
    ap.add_argument("--model", default="mnist-f4t7", help="a shipped model's name or a checkpoint file")
    ap.add_argument("--rollouts", type=int, default=4)
    ap.add_argument("--batch-size", type=int, default=64)
    ap.add_argument("--policies", default="sample,uniform,greedy")
    ap.add_argument("--batches", type=int, default=60, help="per variant and policy; the first 10 are warm-up")
    args = ap.parse_args(argv)
    threads = torch.get_num_threads()
    torch.set_num_threads(1)
    net, ckpt = load_model(resolve_model(args.model))
    net.eval()
    cfg = TrainConfig.from_dict(ckpt["config"])
    ds = load_dataset("mnist", True, data_dir(), download=False)
    B, R, N = args.batch_size, args.rollouts, cfg.agents
    _, _, H, W = ds.images.shape
    g = torch.Generator().manual_seed(0)
    real = episode.SeenPercepts

    def batch(policy: str, k: int) -> dict:
        idx = torch.arange(k * B, (k + 1) * B)
        p0 = world.initial_poses(cfg.layout, B, N, H, W, cfg.window, g).view(B, 1, N, 2).expand(B, R, N, 2).contiguous()
        return {"batch": k, "slot": k, "epoch_end": False, "epoch": 0, "stage": 2, "mode": "train", "policy": policy,
                "version": 0, "seed": 5, "communicate": True, "window": cfg.window, "stride": cfg.stride,
                "horizon": cfg.horizon, "tol": 1e-6, "max_rounds": 100, "image_ids": idx, "images": ds.images[idx], "poses0": p0}

    inbox = torch.zeros(B * R, 1, net.cfg.message)
    rows = []
    for policy in args.policies.split(","):
        times: dict[str, list[float]] = {"as is": [], "per step": [], "every row": []}
        for k in range(args.batches):
            order = (("as is", real), ("per step", PerStep), ("every row", EveryRow))
            ep = batch(policy, k % 20)  # every way runs the same batch
            for name, fn in order if k % 2 else order[::-1]:
                episode.SeenPercepts = fn  # (R = 1 calls perceive_each either way)
                try:
                    t0 = time.thread_time()
                    episode.run_episodes(net, ep, 0, torch.ones(1, 1), 1, lambda t, m: None, lambda t: inbox, True)
                    times[name].append(time.thread_time() - t0)
                finally:
                    episode.SeenPercepts = real
        med = {n: statistics.median(v[10:]) * 1e3 for n, v in times.items()}
        rows.append({"model": args.model, "policy": policy, "rows": B * R, "horizon": cfg.horizon,
                     "ms_per_batch": {n: round(x, 2) for n, x in med.items()}, "speedup": round(med["every row"] / med["as is"], 3),
                     "speedup_over_per_step": round(med["per step"] / med["as is"], 3)})
        print(json.dumps(rows[-1]), flush=True)
    torch.set_num_threads(threads)
    return rows


if __name__ == "__main__":
    main()
