"""Training throughput of the vectorized trainer: images/s and achieved FLOP/s vs the machine's peak.

Runs the trainer's own update (rollout -> generalized PG loss -> Adam step) on random images of
MNIST's shape, so it needs no dataset. Prints one JSON line. The figure is the best of --repeats
timed blocks of --batches updates each, so a busy neighbour process inflates it less.

    python benchmarks/train_throughput.py --agents 2 --window 4 --horizon 7 --rollouts 4 --batch-size 64 --stage 1
    python benchmarks/train_throughput.py ... --threads 1 --nproc 2 --plain   # data-parallel, vs the plain reference

`--nproc P` runs P data-parallel processes of --threads threads each (learner/distributed.py);
`--plain` times benchmarks/plain_reference.py in the same run on the same number of cores, its
blocks alternated with maic's (speedup_over_plain: best block against best block;
speedup_per_block_pair: the median over the pairs of neighbouring blocks);
`--compile` runs the random walk through torch.compile (its compilation falls in the warm-up).
The peak is a 2048² matmul (--peak-size) on all the cores, measured after each of maic's blocks (the VM's speed
drifts within minutes): fraction_of_peak is maic's best block against the best peak;
`--images mnist` trains on MNIST's own images (the data dir) instead of random ones, so that what
depends on the content (uniform windows share a percept: learner/rollout.py) shows.
"""
from __future__ import annotations

import argparse
import functools
import json
import platform
import statistics
import time
from dataclasses import replace

import torch
from torch.utils.flop_counter import FlopCounterMode

from agents import world
from agents.draws import batch_draws
from deploy.flags import add_config_flags, config_from_args
from learner.loss import generalized_pg_loss, reward
from learner.rollout import rollout
from learner.config import TrainConfig
from learner.distributed import SINGLE, Group, from_environment
from learner.launch import launch
from learner.train import forward_precision, make_optimizer, prepare
from agents.data import ImageSet, load_configured
from agents.net import AgentNet

OPTIONS = ("agents", "graph", "window", "stride", "horizon", "rollouts", "batch_size", "layout", "hidden", "message",
           "conv1", "conv2", "reward", "threads", "device", "seed", "policy_trains", "data_dir", "gradient_sum", "compile",
           "precision")


def device_sync(device: str):
    """What makes a timer see finished work: CUDA kernels run asynchronously."""
    return torch.cuda.synchronize if torch.device(device).type == "cuda" else (lambda: None)


def peak_matmul_flops(size: int = 2048, reps: int = 10, device: str = "cpu") -> float:
    a, b = torch.rand(size, size, device=device), torch.rand(size, size, device=device)
    sync = device_sync(device)
    for _ in range(3):
        a @ b
    best = float("inf")
    for _ in range(3):
        sync()
        t = time.perf_counter()
        for _ in range(reps):
            a @ b
        sync()
        best = min(best, (time.perf_counter() - t) / reps)
    return 2 * size**3 / best


def block(update, batches: int, sync=lambda: None) -> float:
    """Seconds per update over one block of `batches` updates."""
    sync()
    t = time.perf_counter()
    for _ in range(batches):
        update()
    sync()
    return (time.perf_counter() - t) / batches


IMAGES = ("random", "mnist")


@functools.lru_cache(maxsize=1)
def mnist_train(data_dir: str) -> ImageSet:
    """MNIST's training split, read once per process (maic's and the plain update's images both come from it)."""
    return load_configured(TrainConfig(dataset="mnist", data_dir=data_dir), True)


def image_set(kind: str, count: int, gen: torch.Generator, cfg=None) -> ImageSet:
    """What the updates train on: `count` random images of MNIST's shape (no dataset needed, no
    window alike across images), or `count` images drawn from MNIST's training split (the data dir
    of --data-dir / MAIC_DATA_DIR), whose blank border perceive_rows shares across images."""
    if kind == "random":
        return ImageSet(torch.rand(count, 1, 28, 28, generator=gen), torch.randint(0, 10, (count,), generator=gen), 10, "random")
    if kind != "mnist":
        raise ValueError(f"--images {kind!r}: one of {IMAGES}")
    full = mnist_train(getattr(cfg, "data_dir", ""))
    pick = torch.randperm(len(full.labels), generator=gen)[:count]
    return ImageSet(full.images[pick], full.labels[pick], full.classes, "mnist")


def trained_net(path: str) -> AgentNet:
    """The network of checkpoint `path` (--init): a stage 2 that starts from a trained policy, whose rollouts of one
    image seldom part (learner/branches.py), is what most of a recipe's stage 2 looks like."""
    from learner.checkpoint import load_model

    return load_model(path)[0]


def plain_state(net: AgentNet) -> dict[str, torch.Tensor]:
    """maic's weights in plain_reference.PlainAgent's layout (nn.LSTMCell for the two cells)."""
    cells = ("belief", "decision")
    state = {k: v.clone() for k, v in net.state_dict().items() if k.split(".")[0] not in cells}
    state.update({f"{name}.{k}": v for name in cells for k, v in getattr(net, name).lstm_cell_state().items()})
    return state


def as_maic(plain_net, like: AgentNet) -> AgentNet:
    """A plain_reference network's weights in maic's layout (plain_state's inverse), in a net of `like`'s sizes."""
    net = AgentNet(like.cfg)
    cells = ("belief", "decision")
    net.load_state_dict({k: v for k, v in plain_net.state_dict().items() if k.split(".")[0] not in cells}, strict=False)
    for name in cells:
        getattr(net, name).load_lstm_cell(getattr(plain_net, name))
    return net


def maic_step(cfg, net: AgentNet, opt, stage: int, mix: torch.Tensor, group: Group = SINGLE):
    """learner/train.py's update (rollout with the schedule's draws, loss, gradient sum, Adam) as a function of
    this process's share of a batch's images and labels and of the generator its initial poses come from; it
    returns the loss (not as a float: on CUDA .item() would wait for the kernels)."""
    trained = [p for p in net.parameters() if p.requires_grad]
    policy = "uniform" if stage == 1 else "sample"
    wcfg = cfg.world_config()
    B, R, N, T = cfg.batch_size, cfg.rollouts, cfg.agents, cfg.horizon
    mine = group.share(B)
    slot = iter(range(1 << 62))  # the schedule's slots: each update draws its batch's moves per agent as training does

    def step(images: torch.Tensor, labels: torch.Tensor, gen: torch.Generator) -> torch.Tensor:
        p0 = world.initial_poses(wcfg.layout, B * R, N, 28, 28, cfg.window, gen).view(B, R, N, 2)[mine].to(cfg.device)
        # the batch's draws as learner/train.py makes them: the walk's moves, or the uniforms whose CDF inversion samples π
        draws = batch_draws(policy, cfg.seed, next(slot), N, T - 1, B, R, net.cfg.actions, cfg.device)[:, mine]
        acts = draws if policy == "uniform" else None
        noise = draws if policy == "sample" else None
        with forward_precision(cfg, stage):
            out = rollout(net, images, p0, mix, wcfg, policy, actions=acts, noise=noise, compile=cfg.compile)
            loss = generalized_pg_loss(out.log_prob, reward(out.q_bar, labels, cfg.reward), cfg.baseline)
        opt.zero_grad(set_to_none=True)
        (loss * (len(images) / B)).backward()
        group.sum_gradients(trained)
        opt.step()
        return loss

    return step


def maic_update(cfg, stage: int, group: Group = SINGLE, images: str = "random", init: str = ""):
    """maic's own update (maic_step) on this process's share of a batch drawn from --batch-size × 4 images; `init`:
    start from the weights of that checkpoint instead of fresh ones."""
    gen = torch.Generator().manual_seed(0)
    fake = image_set(images, cfg.batch_size * 4, gen, cfg)
    run = prepare(cfg, fake, fake)
    net = run.net
    if init:
        net.load_state_dict(trained_net(init).state_dict())
    step = maic_step(cfg, net, make_optimizer(net, stage, cfg), stage, run.mix, group)
    mine = group.share(cfg.batch_size)
    images, labels = fake.images.to(cfg.device), fake.labels.to(cfg.device)

    def update() -> None:
        idx = torch.randint(0, len(fake), (cfg.batch_size,), generator=gen)[mine].to(cfg.device)
        step(images[idx], labels[idx], gen)

    return update


def plain_net(cfg, stage: int, lr: float, start: AgentNet | None = None):
    """A plain_reference network and its fused Adam at `lr`, for the stage, with `start`'s weights if given."""
    import plain_reference as plain

    net, opt = plain.make(cfg.window, stage, lr, cfg.policy_trains, hidden=cfg.hidden, message=cfg.message,
                          conv1=cfg.conv1, conv2=cfg.conv2)
    if start is not None:
        state = plain_state(start)
        with torch.no_grad():
            for name, value in net.state_dict().items():  # in place: the optimizer holds these parameters
                value.copy_(state[name])
    return net, opt


def plain_update(cfg, stage: int, images: str = "random", init: str = ""):
    """benchmarks/plain_reference.py's update, same sizes and batch (and `init`'s weights, as maic_update)."""
    import plain_reference as plain

    gen = torch.Generator().manual_seed(0)
    net, opt = plain_net(cfg, stage, cfg.lr, trained_net(init) if init else None)
    batch = image_set(images, cfg.batch_size, gen, cfg)
    images, labels = batch.images, batch.labels
    mix = cfg.load_graph().mix_matrix()  # the run's graph, as maic's update uses
    wcfg = cfg.world_config()
    B, R, N = cfg.batch_size, cfg.rollouts, cfg.agents
    return lambda: plain.update(net, opt, images, labels,
                                world.initial_poses(wcfg.layout, B * R, N, 28, 28, cfg.window, gen).view(B, R, N, 2),
                                mix, cfg.horizon, cfg.window, stage, gen, cfg.reward, cfg.baseline)


def flops_of(update) -> int:
    with FlopCounterMode(display=False) as counter:
        update()
    return counter.get_total_flops()


def measure(config: dict, stage: int, batches: int, repeats: int, out: dict, images: str = "random",
            plain: bool = False, peak_size: int = 2048) -> None:
    """In each process of the group (or alone): time maic's update; rank 0 fills `out`. With `plain`,
    rank 0 times the plain update between maic's blocks, alternated, on all the group's cores
    (threads × P; the other processes wait at a barrier meanwhile), so both see the same machine."""
    # long because: maic's and the plain update's blocks alternate in one loop, and both are reported
    cfg = TrainConfig.from_dict(config)
    group = from_environment(cfg.device, cfg.gradient_sum) or SINGLE
    torch.set_num_threads(max(1, cfg.threads))
    update = maic_update(cfg, stage, group, images)
    # counted on an eager twin (FlopCounterMode is a dispatch mode, which torch.compile refuses): the same operations
    counted = maic_update(replace(cfg, compile=False), stage, group, images) if cfg.compile else update
    flops = flops_of(counted) * group.size  # every process does its share
    sync = device_sync(cfg.device)
    reference = plain_update(cfg, stage, images) if plain and group.main else None
    all_cores = max(1, cfg.threads) * group.size
    if reference is not None:
        torch.set_num_threads(all_cores)
        plain_flops = flops_of(reference)
        for _ in range(5):
            reference()
        torch.set_num_threads(max(1, cfg.threads))
    for _ in range(5):
        update()
    mine, theirs, peaks = [], [], []
    for _ in range(repeats):
        mine.append(block(update, batches, lambda: (sync(), group.barrier())))
        if group.main:  # the plain update and the peak on all the group's cores, between maic's blocks
            torch.set_num_threads(all_cores)
            if reference is not None:
                theirs.append(block(reference, batches))
            peaks.append(peak_matmul_flops(peak_size, reps=3, device=cfg.device))
            torch.set_num_threads(max(1, cfg.threads))
        group.barrier()
    if not group.main:
        return
    best = min(mine)
    out.update(images_per_s=round(cfg.batch_size / best, 1), ms_per_update=round(best * 1e3, 2),
               model_gflop_per_update=round(flops / 1e9, 4), achieved_gflop_s=round(flops / best / 1e9, 2),
               peak_matmul_gflop_s=round(max(peaks) / 1e9, 1),
               fraction_of_peak=round(flops / best / max(peaks), 4))
    if reference is not None:
        out.update(plain_images_per_s=round(cfg.batch_size / min(theirs), 1), plain_threads=all_cores,
                   plain_gflop_s=round(plain_flops / min(theirs) / 1e9, 2),
                   speedup_over_plain=round(min(theirs) / best, 3),
                   speedup_per_block_pair=round(statistics.median(p / m for p, m in zip(theirs, mine)), 3))


def main() -> None:
    # long because: the options, the measurements and the one JSON line they make, in order
    parser = argparse.ArgumentParser(description=__doc__, formatter_class=argparse.RawDescriptionHelpFormatter)
    add_config_flags(parser, only=OPTIONS)
    parser.add_argument("--stage", type=int, choices=(1, 2), default=1)
    parser.add_argument("--batches", type=int, default=30, help="updates per timed block")
    parser.add_argument("--repeats", type=int, default=5, help="timed blocks; the best counts")
    parser.add_argument("--nproc", type=int, default=1, help="data-parallel processes (learner/distributed.py), --threads each")
    parser.add_argument("--plain", action="store_true", help="also time benchmarks/plain_reference.py in the same run")
    parser.add_argument("--peak-size", type=int, default=2048,
                        help="side of the square matmul that measures the peak (default 2048; the tests' toy runs: 512)")
    parser.add_argument("--images", choices=IMAGES, default="random",
                        help="random images of MNIST's shape (no dataset), or MNIST's own (its blank border is shared)")
    args = parser.parse_args()
    cfg = config_from_args(args)
    threads = cfg.threads or torch.get_num_threads()
    cfg.threads = threads
    out = {
        "stage": args.stage, "agents": cfg.agents, "window": cfg.window, "stride": cfg.stride or cfg.window,
        "horizon": cfg.horizon, "rollouts": cfg.rollouts, "batch_size": cfg.batch_size, "conv": [cfg.conv1, cfg.conv2],
        "nproc": args.nproc, "gradient_sum": cfg.gradient_sum if args.nproc > 1 else None, "threads": threads,
        "torch": torch.__version__, "cpu": platform.processor() or platform.machine(),
        "policy_trains": cfg.policy_trains, "compile": cfg.compile, "precision": cfg.precision, "images": args.images, "when": time.strftime("%Y-%m-%d %H:%M UTC", time.gmtime()),
    }
    if args.nproc > 1:
        import multiprocessing

        shared = multiprocessing.Manager().dict()
        launch(args.nproc, measure, cfg.to_dict(), args.stage, args.batches, args.repeats, shared, args.images, args.plain,
               args.peak_size)
        out.update(dict(shared))
    else:
        measure(cfg.to_dict(), args.stage, args.batches, args.repeats, out, args.images, args.plain, args.peak_size)
    print(json.dumps(out))


if __name__ == "__main__":
    main()
