"""The two-stage trainer: stage 1 random walks train perception, communication and prediction;
stage 2 freezes all of that and trains the decision LSTM and the policy.

Every epoch ends with a test evaluation, a metrics row and a checkpoint. Epoch e draws its images
and poses from a generator seeded by (seed, e) (learner/schedule.py), and each batch's moves per
agent from seeds of (seed, slot, agent) (agents/draws.py), so `--resume` continues exactly as an
uninterrupted run would, and a swarm's agents draw the very moves this trainer draws.
"""
from __future__ import annotations

import sys
import time
from dataclasses import dataclass, field, replace
from pathlib import Path
from typing import Any, Callable

import torch
from tqdm import tqdm

from agents.data import ImageSet, load_configured
from agents.draws import batch_draws
from agents.graph import BUILTINS, Graph, is_builtin
from agents.net import DECISION_MODULES, PERCEPTION_MODULES, AgentNet
from agents.precision import native, products
from learner import checkpoint, metrics
from learner.adam import Adam
from learner.augment import batch_images
from learner.config import TrainConfig, describe, resumed
from learner.distributed import SINGLE, Group, from_environment
from learner.evaluate import EVAL_POLICIES, evaluate
from learner.loss import accuracy, generalized_pg_loss, reward
from learner.rollout import rollout
from learner.schedule import batches_per_epoch, epoch_batches, learning_rate, stage_of
from learner.tensorboard import Writer, open_writer


@dataclass
class Run:
    cfg: TrainConfig
    train_set: ImageSet
    test_set: ImageSet
    graph: Graph
    mix: torch.Tensor
    net: AgentNet
    mixes: dict[int, torch.Tensor] = field(default_factory=dict)  # N -> mix matrix, for --agents-min
    group: Group = SINGLE  # the processes that share each batch (learner/distributed.py)

    def mix_for(self, agents: int) -> torch.Tensor:
        """The mix matrix of the run's graph on `agents` agents (built-in graphs only)."""
        if agents == self.cfg.agents:
            return self.mix
        if agents not in self.mixes:
            self.mixes[agents] = self.cfg.load_graph(agents).mix_matrix().to(self.cfg.device)
        return self.mixes[agents]


def set_threads(threads: int) -> None:
    if threads > 0:
        torch.set_num_threads(threads)


def prepare(cfg: TrainConfig, train_set: ImageSet | None = None, test_set: ImageSet | None = None) -> Run:
    """Data, graph and a freshly initialised network (seeded) for `cfg`."""
    set_threads(cfg.threads)
    graph = cfg.load_graph()
    if cfg.agents_min and not is_builtin(cfg.graph):
        raise ValueError(f"--agents-min needs a built-in graph (one of {', '.join(sorted(BUILTINS))}); "
                         f"the graph file {cfg.graph} has a fixed number of agents")
    if train_set is None:
        train_set = load_configured(cfg, True)
    if test_set is None:
        test_set = load_configured(cfg, False)
    train_set, test_set = train_set.subset(cfg.train_subset), test_set.subset(cfg.test_subset)
    _, channels, height, width = train_set.images.shape
    torch.manual_seed(cfg.seed)
    net = AgentNet(cfg.model_config(channels, height, width, train_set.classes)).to(cfg.device)
    return Run(cfg, train_set, test_set, graph, graph.mix_matrix().to(cfg.device), net)


def forward_precision(cfg: TrainConfig, stage: int):
    """The context of an update's forward: --precision in stage 1; stage 2 is float32 always, since its two-pass
    episode (learner/sampled.py) and its recomputed percepts (learner/sampled_all.py) need their passes alike."""
    return products(cfg.precision if stage == 1 else "float32", cfg.device)


def make_optimizer(net: AgentNet, stage: int, cfg: TrainConfig) -> Adam:
    """Adam over the stage's modules; the others are frozen (requires_grad off). Stage 2 trains
    the decision modules alone, or every module with --policy-trains all."""
    everything = PERCEPTION_MODULES + DECISION_MODULES
    trained = PERCEPTION_MODULES if stage == 1 else everything if cfg.policy_trains == "all" else DECISION_MODULES
    for name in everything:
        getattr(net, name).requires_grad_(name in trained)
    # torch.optim.Adam(fused=True)'s kernel (one for all parameters instead of a dozen small ops per tensor: 5% of
    # an update), called without torch.optim, whose first call imports torch._dynamo (learner/adam.py)
    return Adam(net.parameters_of(trained), lr=cfg.lr if stage == 1 else cfg.lr_policy)


def set_learning_rate(opt: Adam, cfg: TrainConfig, epoch: int) -> None:
    """--lr-schedule: the rate of 0-based epoch `epoch` into every parameter group."""
    for group in opt.param_groups:
        group["lr"] = learning_rate(cfg, epoch)


def train_epoch(run: Run, opt: Adam, epoch: int, progress: bool = True, tb: Writer | None = None) -> dict[str, float]:
    """One epoch of updates; `tb` (--tensorboard) also gets each update's loss, reward, accuracy and images/s.

    With a group of P processes (--nproc), each runs its share of every batch's images with the
    batch's random draws (made for the whole batch, then sliced) and the gradients are summed."""
    # long because: the update and its bookkeeping in one place, as the README describes them
    cfg, net, group = run.cfg, run.net, run.group
    stage = stage_of(cfg, epoch)
    wcfg = cfg.world_config()
    images, labels = run.train_set.images, run.train_set.labels
    _, _, H, W = images.shape
    net.train()
    trained = [p for p in net.parameters() if p.requires_grad]
    totals = torch.zeros(4, dtype=torch.float64)  # loss·B, reward·n, correct·n, n (this process's share)
    start = time.perf_counter()
    if tb is not None:
        tb.restart_clock()
    bar = tqdm(total=len(labels), desc=f"epoch {epoch + 1}/{cfg.epochs} stage {stage}", unit="img",
               disable=not (progress and group.main), leave=False)
    first_slot = epoch * batches_per_epoch(cfg, len(labels))  # the schedule's slots, as a swarm's world counts them
    for k, batch in enumerate(epoch_batches(cfg, epoch, len(labels), H, W)):
        B, (_, R, N, _) = len(batch.image_ids), batch.poses0.shape
        T = batch.horizon
        mine = group.share(B)
        idx = batch.image_ids[mine]
        n = len(idx)
        # the batch's draws, whole, per agent as the swarm's agents draw them (agents/draws.py), then this process's share
        draws = batch_draws(batch.policy, cfg.seed, first_slot + k, N, T - 1, B, R, net.cfg.actions, cfg.device)
        acts = draws[:, mine] if batch.policy == "uniform" else None
        noise = draws[:, mine] if batch.policy == "sample" else None
        opt.zero_grad(set_to_none=True)
        if n:
            shifts = batch.shifts[mine] if batch.shifts is not None else None
            imgs, labs = batch_images(images, idx, shifts).to(cfg.device), labels[idx].to(cfg.device)
            # --horizon-min / --agents-min: this batch's T and N (weights are shared, so any N runs)
            with forward_precision(cfg, stage):  # the forward; the backward runs outside
                out = rollout(net, imgs, batch.poses0[mine].to(cfg.device), run.mix_for(N),
                              wcfg if T == wcfg.horizon else replace(wcfg, horizon=T), batch.policy,
                              actions=acts, communicate=cfg.communicate, noise=noise, compile=cfg.compile)
                r = reward(out.q_bar, labs, cfg.reward)
                loss = generalized_pg_loss(out.log_prob, r, cfg.baseline)
            if group.size > 1:
                loss = loss * (n / B)  # the processes' losses sum to the batch's
            loss.backward()
            part = torch.tensor([loss.item() * B, r.detach().mean().item() * n,
                                 accuracy(out.q_bar, labs) * n, n],
                                dtype=torch.float64)
        else:  # fewer images than processes: this one adds nothing to the sum
            part = torch.zeros(4, dtype=torch.float64)
        group.sum_gradients(trained)
        opt.step()
        totals += part
        if tb is not None and (tb.on or cfg.tensorboard):  # off (the default): nothing above changes
            part = group.sum_(part.clone())
            if group.main:
                tb.update(B, loss=part[0].item() / B, reward=part[1].item() / B, accuracy=part[2].item() / B)
        bar.update(B)
        bar.set_postfix(img_s=f"{bar.n / (time.perf_counter() - start):.0f}",
                        loss=f"{totals[0].item() / max(totals[3].item(), 1):.3f}")
    bar.close()
    seconds = time.perf_counter() - start
    totals = group.sum_(totals)
    seen = max(totals[3].item(), 1)
    return {
        "train_loss": totals[0].item() / seen,
        "train_reward": totals[1].item() / seen,
        "train_accuracy": totals[2].item() / seen,
        "train_seconds": seconds,
        "images_per_s": totals[3].item() / seconds if seconds > 0 else 0.0,
    }


def evaluate_all(run: Run, policies: tuple[str, ...] = EVAL_POLICIES) -> dict[str, float]:
    cfg = run.cfg
    test = run.test_set
    out = {}
    for policy in policies:
        ev = evaluate(run.net, test.images.to(cfg.device), test.labels, run.mix, cfg.world_config(), cfg.agents,
                      policy, cfg.eval_batch, seed=cfg.seed, communicate=cfg.communicate)
        out[f"test_{policy}"] = ev.accuracy
    return out


def train(
    cfg: TrainConfig,
    resume: bool = False,
    run: Run | None = None,
    on_epoch: Callable[[dict[str, Any]], None] | None = None,
    plot: bool = True,
    group: Group | None = None,
) -> Path:
    """Train per `cfg` into cfg.out; returns the final checkpoint's path. `plot` redraws
    accuracy.png every epoch (off for many tiny runs, where drawing costs more than training).
    `group`: the data-parallel processes (default: torchrun's, if any, else this one alone); only
    its rank 0 evaluates and writes metrics, checkpoints and figures, and calls `on_epoch`."""
    # long because: resume, the stage switch and the per-epoch bookkeeping read best in one loop
    group = group or from_environment(cfg.device, cfg.gradient_sum) or SINGLE
    main = group.main
    out = Path(cfg.out)
    out.mkdir(parents=True, exist_ok=True)
    last = out / "last.pt"
    log = out / "metrics.jsonl"
    start_epoch = 0
    state = None
    if resume:
        state = checkpoint.load(last)
        cfg = resumed(cfg, state)
        start_epoch = int(state["epoch"])
    elif log.exists() and main:
        log.unlink()
    if run is None:
        run = prepare(cfg)
    else:
        run.cfg = cfg
    run.group = group
    opt = make_optimizer(run.net, stage_of(cfg, start_epoch), cfg)
    if state is not None:  # the optimizer state only fits the stage it was saved in
        checkpoint.restore(state, run.net, opt if state["stage"] == stage_of(cfg, start_epoch) else None,
                           log if main else None)
    if main and cfg.precision == "bfloat16" and not native(cfg.device):
        print(f"maic train: --precision bfloat16 on {cfg.device}, which has no bfloat16 products in hardware: stage 1 "
              "computes the same but may run slower than in float32", file=sys.stderr)
    path = last
    tb = open_writer(cfg.tensorboard and main, out)
    tb.step = start_epoch * -(-len(run.train_set) // cfg.batch_size)  # updates before this epoch (resume)
    for epoch in range(start_epoch, cfg.epochs):
        stage = stage_of(cfg, epoch)
        if epoch > start_epoch and stage != stage_of(cfg, epoch - 1):
            opt = make_optimizer(run.net, stage, cfg)
        set_learning_rate(opt, cfg, epoch)
        row: dict[str, Any] = {"epoch": epoch + 1, "stage": stage, "processes": group.size, "lr": learning_rate(cfg, epoch)}
        row.update(train_epoch(run, opt, epoch, cfg.progress, tb))
        if not main:
            continue
        row.update(evaluate_all(run))
        tb.scalars("epoch", {k: v for k, v in row.items() if k not in ("epoch", "stage", "processes")}, epoch + 1)
        tb.flush()
        metrics.append(log, row)
        payload = checkpoint.payload(cfg, run.net, opt, epoch + 1, row, stage=stage, version=epoch + 1)
        checkpoint.save(out / f"epoch{epoch + 1:03d}.pt", payload)
        path = checkpoint.save(last, payload)
        if plot:
            metrics.plot_accuracy(metrics.read(log), out / "accuracy.png", title=describe(cfg))
        if on_epoch:
            on_epoch(row)
    tb.close()
    group.barrier()  # the others wait for rank 0's last evaluation and checkpoint
    return path
