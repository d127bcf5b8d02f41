"""Every training option in one typed place; `maic train` builds its flags from these fields.

Defaults follow the paper (N_r = 30, 30 random-walk epochs then 20 policy epochs, batch 64) where
it gives values; the rest are choices measured here (docs/CHOICES.md says what gave what).
Each field's metadata also names its --help `group` and the values it allows (`min`, `above`,
`choices`); `validate()` checks every option at once (the CLI calls it before loading anything).
"""
from __future__ import annotations

from dataclasses import dataclass, field
from pathlib import Path
from typing import Any

from agents.config import PRECISIONS, DictConfig, ModelConfig, WorldConfig
from agents.graph import Graph, load_graph
from agents.layouts import LAYOUTS, parse_layout
from agents.sources import DATASETS, FILE_SOURCES
from agents.swarm_config import ConfigError, check_fields

# the choices of two options, here (torch-free) for the options' checks; learner/loss.py and learner/distributed.py
# implement them
REWARDS = ("l2", "l2-softmax", "ce")
GRADIENT_SUMS = ("auto", "shared-memory", "all-reduce")

LR_SCHEDULES = ("constant", "cosine")
POLICY_TRAINS = ("decision", "all")


@dataclass
class TrainConfig(DictConfig):
    # the swarm
    agents: int = field(default=2, metadata={"help": "N: number of agents", "group": "model", "min": 1})
    graph: str = field(default="complete", metadata={"help": "communication graph: a built-in name or a graph file", "group": "model"})
    window: int = field(default=4, metadata={"help": "f: window side in pixels", "group": "model", "min": 1})
    stride: int = field(default=0, metadata={"help": "f_m: pixels per move (0 = the window size)", "group": "model", "min": 0})
    horizon: int = field(default=7, metadata={"help": "T: observations per episode", "group": "model", "min": 1})
    horizon_min: int = field(default=0, metadata={"help": "train with T drawn per batch from [this, --horizon] (0 = fixed T)", "group": "training", "min": 0})
    agents_min: int = field(default=0, metadata={"help": "train with N drawn per batch from [this, --agents] (0 = fixed N; built-in graphs)", "group": "training", "min": 0})
    layout: str = field(default="inner", metadata={"help": "initial poses: inner, inner-random, centre, corners, spread, random or 'y,x;y,x'", "group": "model"})
    communicate: bool = field(default=True, metadata={"help": "exchange messages during the horizon", "group": "model"})
    # the network (the paper's n = 64, n_m = 12)
    hidden: int = field(default=64, metadata={"help": "n: feature/LSTM size", "group": "model", "min": 1})
    message: int = field(default=12, metadata={"help": "n_m: message size", "group": "model", "min": 1})
    conv1: int = field(default=16, metadata={"help": "channels of the first conv layer", "group": "model", "min": 1})
    conv2: int = field(default=16, metadata={"help": "channels of the second conv layer", "group": "model", "min": 1})
    # the optimisation
    rollouts: int = field(default=30, metadata={"help": "N_r: rollouts per image", "group": "training", "min": 1})
    rollouts_policy: int = field(default=0, metadata={"help": "N_r in stage 2 (0 = --rollouts)", "group": "training", "min": 0})
    epochs_walk: int = field(default=30, metadata={"help": "stage 1 epochs (random walks)", "group": "training", "min": 0})
    epochs_policy: int = field(default=20, metadata={"help": "stage 2 epochs (policy only)", "group": "training", "min": 0})
    batch_size: int = field(default=64, metadata={"help": "images per update", "group": "training", "min": 1})
    lr: float = field(default=1e-3, metadata={"help": "Adam learning rate, stage 1", "group": "training", "above": 0})
    lr_policy: float = field(default=1e-3, metadata={"help": "Adam learning rate, stage 2", "group": "training", "above": 0})
    lr_schedule: str = field(default="constant", metadata={"help": "learning rate over each stage's epochs: constant, or cosine (from --lr/--lr-policy at a stage's first epoch towards 0, set at each epoch's start)", "group": "training", "choices": LR_SCHEDULES})
    policy_trains: str = field(default="decision", metadata={"help": "what stage 2 trains: decision (the decision LSTM and the policy, the paper's) or all (every module, on the policy's own trajectories)", "group": "training", "choices": POLICY_TRAINS})
    reward: str = field(default="l2", metadata={"help": "reward: l2 (the paper's), l2-softmax or ce", "group": "training", "choices": REWARDS})
    baseline: bool = field(default=False, metadata={"help": "subtract the per-image mean reward over rollouts", "group": "training"})
    augment_shift: int = field(default=0, metadata={"help": "train on images shifted by up to K pixels each way, drawn per image and epoch (0 = none; tests are never shifted)", "group": "training", "min": 0})
    seed: int = field(default=0, metadata={"help": "seed of every random choice", "group": "training", "min": 0})
    # data and bookkeeping
    dataset: str = field(default="mnist", metadata={"help": "mnist, fashion-mnist, kmnist, cifar10, imagefolder:PATH or npz:PATH (your own images, docs/ENV.md)", "group": "data"})
    data_dir: str = field(default="", metadata={"help": "dataset folder", "group": "data"})
    download: bool = field(default=True, metadata={"help": "download the dataset when it is missing", "group": "data"})
    resize: int = field(default=0, metadata={"help": "resize every image to SxS pixels (0 = keep the size)", "group": "data", "min": 0})
    grayscale: bool = field(default=False, metadata={"help": "convert the images to one grey channel", "group": "data"})
    train_subset: int = field(default=0, metadata={"help": "use only the first K training images (0 = all)", "group": "data", "min": 0})
    test_subset: int = field(default=0, metadata={"help": "evaluate on the first K test images (0 = all)", "group": "data", "min": 0})
    eval_batch: int = field(default=2000, metadata={"help": "test images per evaluation batch", "group": "data", "min": 1})
    threads: int = field(default=0, metadata={"help": "torch CPU threads (0 = all cores)", "group": "training", "min": 0})
    device: str = field(default="cpu", metadata={"help": "torch device: cpu or cuda", "group": "training"})
    nproc: int = field(default=1, metadata={"help": "data-parallel processes sharing each batch (torch.distributed: gloo on cpu, nccl on cuda; torchrun sets its own)", "group": "training", "min": 1})
    gradient_sum: str = field(default="auto", metadata={"help": "how the --nproc processes sum gradients: shared-memory (one host: each writes its row, one barrier, each adds the rows), all-reduce (gloo/nccl), or auto (shared memory for CPU processes that all see /dev/shm, else all-reduce)", "group": "training", "choices": GRADIENT_SUMS})
    compile: bool = field(default=False, metadata={"help": "run the random walk's T steps through torch.compile (stage 1; inductor compiles once per batch shape at the start, ~40 s on 2 cores)", "group": "training"})
    precision: str = field(default="float32", metadata={"help": "the random walks' (stage 1's) matrix products: float32, or bfloat16 (mixed: weights, LSTM states, optimizer and loss stay float32; 1.3x faster stage-1 updates with --compile on this AVX512-BF16 CPU, docs/PERFORMANCE.md); stage 2 and evaluation run float32", "group": "training", "choices": PRECISIONS})
    out: str = field(default="runs/latest", metadata={"help": "run folder: checkpoints, metrics, figures", "group": "training"})
    progress: bool = field(default=True, metadata={"help": "show progress bars", "group": "training"})
    tensorboard: bool = field(default=False, metadata={"help": "also write TensorBoard scalars into OUT/tensorboard/ (the tensorboard extra)", "group": "training"})

    def __post_init__(self) -> None:
        for name, top in (("horizon_min", self.horizon), ("agents_min", self.agents)):
            low = getattr(self, name)
            if low and not 1 <= low <= top:
                flag = "--" + name.replace("_", "-")
                raise ValueError(f"{flag} {low}: must be 0 (fixed) or between 1 and --{name.split('_')[0]} {top}")

    def validate(self) -> "TrainConfig":
        """Every option within what it allows, else a one-line ConfigError "--flag VALUE: allowed"."""
        check_fields(self)
        self.__post_init__()  # --horizon-min / --agents-min against the (maybe since changed) tops
        if not self.graph:
            raise ConfigError("--graph '': give a built-in graph name or a graph file")
        try:
            parse_layout(self.layout)
        except ValueError:
            raise ConfigError(f"--layout {self.layout!r}: one of {', '.join(LAYOUTS)} or poses 'y,x;y,x;...'") from None
        kind, sep, path = self.dataset.partition(":")
        if not ((not sep and kind.lower() in DATASETS) or (sep and kind.lower() in FILE_SOURCES and path)):
            raise ConfigError(f"--dataset {self.dataset}: one of {', '.join(DATASETS)}, imagefolder:PATH or npz:PATH")
        check_device(self.device)
        if Path(self.out).exists() and not Path(self.out).is_dir():
            raise ConfigError(f"--out {self.out}: is a file; give a run folder (new, or one to --resume)")
        if self.tensorboard:
            from learner.tensorboard import require

            require()
        return self

    def rollouts_in(self, stage: int) -> int:
        return self.rollouts_policy if stage == 2 and self.rollouts_policy else self.rollouts

    @property
    def epochs(self) -> int:
        return self.epochs_walk + self.epochs_policy

    def load_graph(self, agents: int = 0) -> Graph:
        """The run's graph on `agents` (default --agents) agents; strongly connected unless N = 1."""
        n = agents or self.agents
        return load_graph(self.graph, n, need_strong=n > 1)

    def world_config(self) -> WorldConfig:
        return WorldConfig(window=self.window, stride=self.stride, horizon=self.horizon, layout=self.layout)

    def model_config(self, channels: int, height: int, width: int, classes: int) -> ModelConfig:
        return ModelConfig(
            window=self.window, channels=channels, image_height=height, image_width=width, hidden=self.hidden,
            message=self.message, classes=classes, conv1=self.conv1, conv2=self.conv2,
        )



def check_device(device: str) -> None:
    """--device: cpu, cuda, cuda:N or mps, and only one this machine has."""
    if device == "cpu":  # (the default: no torch import, which a supervisor checking the options does not need)
        return
    import torch

    try:
        dev = torch.device(device)
    except (RuntimeError, ValueError):
        dev = None
    if dev is None or dev.type not in ("cpu", "cuda", "mps"):
        raise ConfigError(f"--device {device}: one of cpu, cuda, cuda:N or mps")
    if dev.type == "cuda" and not torch.cuda.is_available():
        raise ConfigError(f"--device {device}: no CUDA device is available here (torch {torch.__version__}); use --device cpu")
    if dev.type == "cuda" and dev.index is not None and dev.index >= torch.cuda.device_count():
        raise ConfigError(f"--device {device}: this machine has {torch.cuda.device_count()} CUDA device(s), cuda:0.."
                          f"cuda:{torch.cuda.device_count() - 1}")
    if dev.type == "mps" and not torch.backends.mps.is_available():
        raise ConfigError(f"--device {device}: no MPS device is available here; use --device cpu")


def resumed(cfg: TrainConfig, state: dict[str, Any]) -> TrainConfig:
    """The config a --resume of checkpoint `state` trains with: the run's identity comes from the
    checkpoint; only the epoch counts may grow, and the bookkeeping (output, threads, ...) is `cfg`'s."""
    saved = TrainConfig.from_dict(state["config"])
    saved.epochs_walk, saved.epochs_policy = cfg.epochs_walk, cfg.epochs_policy
    saved.progress, saved.out, saved.data_dir, saved.threads = cfg.progress, cfg.out, cfg.data_dir, cfg.threads
    saved.tensorboard, saved.nproc, saved.gradient_sum, saved.compile = cfg.tensorboard, cfg.nproc, cfg.gradient_sum, cfg.compile
    saved.precision = cfg.precision  # a speed setting, as --compile: the checkpoint's weights are float32 either way
    return saved


def span(low: int, high: int) -> str:
    """"4..10" for a range trained with --horizon-min / --agents-min, "4" for a fixed value (low 0 or high)."""
    return f"{low}..{high}" if low and low < high else f"{high}"


def describe(cfg: TrainConfig) -> str:
    return (f"N={span(cfg.agents_min, cfg.agents)} f={cfg.window} T={span(cfg.horizon_min, cfg.horizon)} N_r={cfg.rollouts} graph={cfg.graph} "
            f"layout={cfg.layout} reward={cfg.reward}")
