"""Every training option in one typed place; `maic train` builds its flags from these fields.

Defaults follow the paper (N_r = 30, 30 random-walk epochs then 20 policy epochs, batch 64) where
it gives values; the rest are choices measured here (docs/CHOICES.md says what gave what).
"""
from __future__ import annotations

from dataclasses import dataclass, field

from agents.config import DictConfig, ModelConfig, WorldConfig


@dataclass
class TrainConfig(DictConfig):
    # the swarm
    agents: int = field(default=2, metadata={"help": "N: number of agents"})
    graph: str = field(default="complete", metadata={"help": "communication graph: a built-in name or a graph file"})
    window: int = field(default=4, metadata={"help": "f: window side in pixels"})
    stride: int = field(default=0, metadata={"help": "f_m: pixels per move (0 = the window size)"})
    horizon: int = field(default=7, metadata={"help": "T: observations per episode"})
    horizon_min: int = field(default=0, metadata={"help": "train with T drawn per batch from [this, --horizon] (0 = fixed T)"})
    agents_min: int = field(default=0, metadata={"help": "train with N drawn per batch from [this, --agents] (0 = fixed N; built-in graphs)"})
    layout: str = field(default="inner", metadata={"help": "initial poses: inner, inner-random, centre, corners, spread, random or 'y,x;y,x'"})
    communicate: bool = field(default=True, metadata={"help": "exchange messages during the horizon"})
    # the network (the paper's n = 64, n_m = 12)
    hidden: int = field(default=64, metadata={"help": "n: feature/LSTM size"})
    message: int = field(default=12, metadata={"help": "n_m: message size"})
    conv1: int = field(default=16, metadata={"help": "channels of the first conv layer"})
    conv2: int = field(default=16, metadata={"help": "channels of the second conv layer"})
    # the optimisation
    rollouts: int = field(default=30, metadata={"help": "N_r: rollouts per image"})
    rollouts_policy: int = field(default=0, metadata={"help": "N_r in stage 2 (0 = --rollouts)"})
    epochs_walk: int = field(default=30, metadata={"help": "stage 1 epochs (random walks)"})
    epochs_policy: int = field(default=20, metadata={"help": "stage 2 epochs (policy only)"})
    batch_size: int = field(default=64, metadata={"help": "images per update"})
    lr: float = field(default=1e-3, metadata={"help": "Adam learning rate, stage 1"})
    lr_policy: float = field(default=1e-3, metadata={"help": "Adam learning rate, stage 2"})
    reward: str = field(default="l2", metadata={"help": "reward: l2 (the paper's), l2-softmax or ce"})
    baseline: bool = field(default=False, metadata={"help": "subtract the per-image mean reward over rollouts"})
    seed: int = field(default=0, metadata={"help": "seed of every random choice"})
    # data and bookkeeping
    dataset: str = field(default="mnist", metadata={"help": "mnist, fashion-mnist, kmnist or cifar10"})
    data_dir: str = field(default="", metadata={"help": "dataset folder (default $MAIC_DATA_DIR or ~/.cache/maic/data)"})
    download: bool = field(default=True, metadata={"help": "download the dataset when it is missing"})
    resize: int = field(default=0, metadata={"help": "resize every image to SxS pixels (0 = keep the size)"})
    grayscale: bool = field(default=False, metadata={"help": "convert the images to one grey channel"})
    train_subset: int = field(default=0, metadata={"help": "use only the first K training images (0 = all)"})
    test_subset: int = field(default=0, metadata={"help": "evaluate on the first K test images (0 = all)"})
    eval_batch: int = field(default=2000, metadata={"help": "test images per evaluation batch"})
    threads: int = field(default=0, metadata={"help": "torch CPU threads (0 = all cores)"})
    device: str = field(default="cpu", metadata={"help": "torch device: cpu or cuda"})
    out: str = field(default="runs/latest", metadata={"help": "run folder: checkpoints, metrics, figures"})
    progress: bool = field(default=True, metadata={"help": "show progress bars"})

    def __post_init__(self) -> None:
        for name, top in (("horizon_min", self.horizon), ("agents_min", self.agents)):
            low = getattr(self, name)
            if low and not 1 <= low <= top:
                flag = "--" + name.replace("_", "-")
                raise ValueError(f"{flag} {low}: must be 0 (fixed) or between 1 and --{name.split('_')[0]} {top}")

    def rollouts_in(self, stage: int) -> int:
        return self.rollouts_policy if stage == 2 and self.rollouts_policy else self.rollouts

    @property
    def epochs(self) -> int:
        return self.epochs_walk + self.epochs_policy

    def world_config(self) -> WorldConfig:
        return WorldConfig(window=self.window, stride=self.stride, horizon=self.horizon, layout=self.layout)

    def model_config(self, channels: int, height: int, width: int, classes: int) -> ModelConfig:
        return ModelConfig(
            window=self.window, channels=channels, image_height=height, image_width=width, hidden=self.hidden,
            message=self.message, classes=classes, conv1=self.conv1, conv2=self.conv2,
        )

