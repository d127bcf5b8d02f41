"""maic's update against the plain reference, alternated update by update in one process.

benchmarks/train_throughput.py times blocks of updates one after the other; on these shared VMs the
speed drifts by up to 2× within minutes, so two blocks a minute apart can differ by more than what
is being measured. Here one maic update and one plain update alternate --updates times on one
thread, and the medians (and 20th percentiles) of each are compared: drift hits both alike.

    PYTHONPATH=benchmarks python benchmarks/paired_updates.py --stage 1 --batch-size 32 --updates 80

Batch 32 at one thread is one process's share of a batch of 64 under --nproc 2. Prints one JSON line.
`--clock cpu` times each update by this process's CPU time (time.process_time) instead of the wall
clock: on a machine shared with other jobs, the time the scheduler gives them is then not counted
(at --threads 1 it is the update's own time; with more threads, the CPU time of all of them).
"""
from __future__ import annotations

import argparse
import json
import statistics
import time

import torch

from agents.config import PRECISIONS
from agents.precision import products
from deploy.flags import add_config_flags, config_from_args
from train_throughput import IMAGES, OPTIONS, maic_update, plain_update


def quantile(values: list[float], q: float) -> float:
    return sorted(values)[int(q * (len(values) - 1))]


def main() -> None:
    parser = argparse.ArgumentParser(description=__doc__, formatter_class=argparse.RawDescriptionHelpFormatter)
    add_config_flags(parser, only=OPTIONS)
    parser.add_argument("--stage", type=int, choices=(1, 2), default=1)
    parser.add_argument("--updates", type=int, default=60, help="updates of each, alternated")
    parser.add_argument("--images", choices=IMAGES, default="random", help="as in train_throughput.py")
    parser.add_argument("--init", default="", metavar="CHECKPOINT",
                        help="start both from this checkpoint's weights (e.g. models/mnist-f4t7.pt: a trained policy)")
    parser.add_argument("--clock", choices=("wall", "cpu"), default="wall",
                        help="time updates by the wall clock or by this process's CPU time (shared machines)")
    parser.add_argument("--plain-precision", choices=PRECISIONS, default="float32",
                        help="run the plain update under this precision's autocast (agents/precision.products; all of it, "
                             "one call): what mixed precision alone gives a plain implementation")
    args = parser.parse_args()
    clock = time.perf_counter if args.clock == "wall" else time.process_time
    cfg = config_from_args(args)
    torch.set_num_threads(max(1, cfg.threads or 1))
    plain = plain_update(cfg, args.stage, args.images, args.init)

    def plain_at_its_precision() -> None:
        with products(args.plain_precision, cfg.device):  # the whole update: the plain one is one call
            plain()

    runs = {"maic": maic_update(cfg, args.stage, images=args.images, init=args.init), "plain": plain_at_its_precision}
    for update in runs.values():  # warm-up
        for _ in range(3):
            update()
    ms: dict[str, list[float]] = {name: [] for name in runs}
    for _ in range(args.updates):
        for name, update in runs.items():
            t = clock()
            update()
            ms[name].append((clock() - t) * 1e3)
    med = {name: statistics.median(v) for name, v in ms.items()}
    p20 = {name: quantile(v, 0.2) for name, v in ms.items()}
    print(json.dumps({
        "stage": args.stage, "agents": cfg.agents, "window": cfg.window, "horizon": cfg.horizon, "rollouts": cfg.rollouts,
        "batch_size": cfg.batch_size, "threads": torch.get_num_threads(), "policy_trains": cfg.policy_trains, "compile": cfg.compile,
        "precision": cfg.precision, "plain_precision": args.plain_precision,
        "images": args.images, "init": args.init or None, "updates": args.updates, "clock": args.clock, "when": time.strftime("%Y-%m-%d %H:%M UTC", time.gmtime()),
        "maic_ms_median": round(med["maic"], 2), "plain_ms_median": round(med["plain"], 2),
        "maic_ms_p20": round(p20["maic"], 2), "plain_ms_p20": round(p20["plain"], 2),
        "speedup_over_plain_median": round(med["plain"] / med["maic"], 3),
        "speedup_over_plain_p20": round(p20["plain"] / p20["maic"], 3),
    }))


if __name__ == "__main__":
    main()
