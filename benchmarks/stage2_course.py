"""Stage 2 as a recipe runs it: maic's update and the plain one alternated over whole epochs of MNIST.

paired_updates.py times 40 updates from one set of weights. A recipe's stage 2 changes speed as it runs: it
starts from a policy that has not trained, whose rollouts of an image part at the first move, and within an
epoch has a confident one, whose rollouts stay together and are stepped once (learner/branches.py). Here both
updates start from one checkpoint (the recipe's stage-1 end), see the same batches of MNIST's training split
in the same order, each trains its own copy of the weights at the policy's rate, and each update is timed by
this process's CPU clock (`--clock wall`: the wall clock); the ratio of the summed times is what a user waiting
for stage 2 sees. Both copies are then evaluated greedily by maic's evaluator (the plain one's weights converted
back), which shows that the two trained alike. Prints one JSON line; `--plot` draws ms per update over the run.

    maic train --agents 2 --window 4 --horizon 7 --reward ce --baseline --rollouts 4 --epochs-walk 2 \\
        --epochs-policy 0 --lr 3e-3 --lr-schedule cosine --threads 2 --out runs/walk   # the 5-minute recipe's stage 1
    PYTHONPATH=benchmarks python benchmarks/stage2_course.py --init runs/walk/last.pt --rollouts 4 \\
        --batch-size 32 --threads 1 --reward ce --baseline --lr-policy 2e-3 [--policy-trains all] --epochs 1
"""
from __future__ import annotations

import argparse
import json
import math
import statistics
import time
from dataclasses import replace
from pathlib import Path

import torch

from agents import world
from agents.data import load_configured
from agents.net import AgentNet
from deploy.flags import add_config_flags, config_from_args
from learner.config import TrainConfig
from learner.evaluate import evaluate
from learner.train import make_optimizer, set_learning_rate
from train_throughput import OPTIONS, as_maic, maic_step, mnist_train, plain_net, trained_net


def plain_step(cfg, start: AgentNet, mix: torch.Tensor):
    """benchmarks/plain_reference.py's update on a given batch, from `start`'s weights, its Adam at the policy's rate."""
    import plain_reference as plain

    net, opt = plain_net(cfg, 2, cfg.lr_policy, start)
    B, R, N, layout = cfg.batch_size, cfg.rollouts, cfg.agents, cfg.world_config().layout

    def update(images: torch.Tensor, labels: torch.Tensor, gen: torch.Generator) -> float:
        p0 = world.initial_poses(layout, B * R, N, 28, 28, cfg.window, gen).view(B, R, N, 2)
        return plain.update(net, opt, images, labels, p0, mix, cfg.horizon, cfg.window, 2, gen, cfg.reward, cfg.baseline)

    return update, net, opt


def plot(path: str, ms: dict[str, list[float]], per: int, title: str) -> None:
    import matplotlib

    matplotlib.use("Agg")
    import matplotlib.pyplot as plt

    fig, ax = plt.subplots(figsize=(7, 3.5))
    for name, values in ms.items():
        medians = [statistics.median(values[i : i + per]) for i in range(0, len(values), per)]
        ax.plot([i + per / 2 for i in range(0, len(values), per)], medians, label=name)
    ax.set_xlabel("update of stage 2")
    ax.set_ylabel(f"ms per update (median of {per})")
    ax.set_ylim(bottom=0)
    ax.set_title(title, fontsize=9)
    ax.legend()
    fig.tight_layout()
    fig.savefig(path, dpi=110)


def main() -> None:
    # long because: one alternation loop, its checks and its report read best as one piece
    parser = argparse.ArgumentParser(description=__doc__, formatter_class=argparse.RawDescriptionHelpFormatter)
    add_config_flags(parser, only=OPTIONS + ("lr_policy", "lr_schedule", "baseline"))
    parser.add_argument("--init", required=True, metavar="CHECKPOINT", help="the recipe's stage-1 checkpoint")
    parser.add_argument("--epochs", type=float, default=1.0, help="epochs of MNIST's training split (fractions allowed)")
    parser.add_argument("--test-images", type=int, default=2000, help="test images each trained copy is evaluated on")
    parser.add_argument("--plot", default="", metavar="PNG", help="draw ms per update over the run")
    parser.add_argument("--clock", choices=("cpu", "wall"), default="cpu",
                        help="time updates by this process's CPU time (with more threads, all of theirs) or the wall clock")
    args = parser.parse_args()
    # stage 2 alone, --epochs of it: --lr-schedule decays --lr-policy per epoch as the recipe does (learner/schedule.py)
    cfg = replace(config_from_args(args), epochs_walk=0, epochs_policy=math.ceil(args.epochs))
    torch.set_num_threads(max(1, cfg.threads or 1))
    clock = time.process_time if args.clock == "cpu" else time.perf_counter
    start = trained_net(args.init)
    train = mnist_train(cfg.data_dir)
    net = AgentNet(start.cfg)
    net.load_state_dict(start.state_dict())
    mix = cfg.load_graph().mix_matrix()
    opts = {"maic": make_optimizer(net, 2, cfg)}
    maic = maic_step(cfg, net, opts["maic"], 2, mix)
    runs = {"maic": lambda images, labels, gen: maic(images, labels, gen).item()}
    runs["plain"], plain, opts["plain"] = plain_step(cfg, start, mix)
    shuffle = torch.Generator().manual_seed(cfg.seed)
    orders = [torch.randperm(len(train.labels), generator=shuffle) for _ in range(cfg.epochs_policy)]  # one per epoch
    per_epoch = len(train.labels) // cfg.batch_size
    updates = int(args.epochs * per_epoch)
    gens = {name: torch.Generator().manual_seed(cfg.seed) for name in runs}
    ms: dict[str, list[float]] = {name: [] for name in runs}
    losses: dict[str, list[float]] = {name: [] for name in runs}
    for u in range(updates):
        epoch, within = divmod(u, per_epoch)
        pick = orders[epoch][within * cfg.batch_size:][: cfg.batch_size]
        images, labels = train.images[pick], train.labels[pick]
        for opt in opts.values():
            set_learning_rate(opt, cfg, epoch)
        for name, update in runs.items():
            t = clock()
            losses[name].append(update(images, labels, gens[name]))
            ms[name].append((clock() - t) * 1e3)
    test_set = load_configured(TrainConfig(dataset="mnist", data_dir=cfg.data_dir), False).subset(args.test_images)
    accuracy = {name: evaluate(model, test_set.images, test_set.labels, mix, cfg.world_config(), cfg.agents).accuracy
                for name, model in (("maic", net), ("plain", as_maic(plain, start)))}
    tenth = max(1, len(ms["maic"]) // 10)
    if args.plot:
        ratio = sum(ms["plain"]) / sum(ms["maic"])
        plot(args.plot, ms, tenth, f"stage 2 (--policy-trains {cfg.policy_trains}) from {Path(args.init).name}, batch "
                                   f"{cfg.batch_size}, {torch.get_num_threads()} thread(s): maic {ratio:.2f}x the plain")
    total = {name: sum(v) / 1e3 for name, v in ms.items()}
    print(json.dumps({
        "init": args.init, "policy_trains": cfg.policy_trains, "rollouts": cfg.rollouts, "batch_size": cfg.batch_size,
        "threads": torch.get_num_threads(), "clock": args.clock, "lr_policy": cfg.lr_policy, "reward": cfg.reward, "baseline": cfg.baseline,
        "updates": len(ms["maic"]), "when": time.strftime("%Y-%m-%d %H:%M UTC", time.gmtime()),
        "maic_s": round(total["maic"], 3), "plain_s": round(total["plain"], 3),
        "speedup_over_plain": round(total["plain"] / total["maic"], 3),
        "speedup_by_tenth": [round(statistics.median(ms["plain"][i:i + tenth]) / statistics.median(ms["maic"][i:i + tenth]), 3)
                             for i in range(0, len(ms["maic"]) - tenth + 1, tenth)],
        "loss_last_tenth": {name: round(statistics.mean(v[-tenth:]), 4) for name, v in losses.items()},
        "greedy_accuracy": {name: round(a, 4) for name, a in accuracy.items()},
    }))


if __name__ == "__main__":
    main()
