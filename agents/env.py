"""maic as PettingZoo environments: what other MARL libraries import (docs/ENV.md).

Two environments on the same world (agents/world.py: windows, moves, initial layouts):

* ``ImageClassificationEnv`` (agents/world_env.py): the world only, every reward 0, the label in the
  last ``infos``; what maic's own drivers replay against.
* ``ImageClassificationTask`` (agents/task.py): the paper's task as a cooperative, communicating
  MARL benchmark, in which moving, messaging and voting on the class are the agents' actions and the
  team shares a reward for its answer.

This module builds them the way PettingZoo's own environments are built, with working defaults and
the data set loaded as ``maic train`` loads it: ``parallel_env(**kwargs)`` (a ParallelEnv),
``env(**kwargs)`` (AEC, through PettingZoo's ``parallel_to_aec``) and ``vector_env(num_envs, ...)``
(``VectorImageClassificationTask``, below: many images per call, for learners that need speed).
"""
from __future__ import annotations

import functools
from typing import Any

import numpy as np
import torch

from agents import world
from agents.task import (
    MESSAGE_BOUND,
    REWARDS,
    VOTES,
    ImageClassificationTask,
    TaskCore,
    task_spaces,
    team_reward,
)
from agents.task_spec import TaskSpec
from agents.world_env import ImageClassificationEnv

__all__ = [  # the names other libraries import from here; the classes live in world_env.py and task.py
    "ImageClassificationEnv", "ImageClassificationTask", "VectorImageClassificationTask", "TaskCore", "TaskSpec",
    "team_reward", "task_spaces", "REWARDS", "VOTES", "MESSAGE_BOUND", "parallel_env", "env", "vector_env",
]


class VectorImageClassificationTask:
    """``num_envs`` episodes of the task per call, as torch tensors: the fast path for training.

    A PettingZoo env steps one image with dicts of numpy arrays per agent (tens of microseconds per
    agent and step); a learner that batches thousands of episodes would spend its time there. This
    class runs the same TaskCore on B = num_envs images at once. All episodes start together on
    ``reset`` and end together after ``horizon`` steps (the task has a fixed length), so there is no
    auto-reset. Observations are TaskCore.observe()'s tensors with leading dims (B, N); actions are
    tensors ``move`` (B, N), ``message`` (B, N, n_m), ``vote`` (B, N) or (B, N, M); ``step`` returns
    (observation, reward (B,), done, info) with ``info = {"label": (B,), "prediction": (B,)}`` on
    the last step. The per-agent spaces are the PettingZoo env's (``single_observation_space``,
    ``single_action_space``).
    """

    def __init__(self, images: torch.Tensor | np.ndarray, labels: torch.Tensor | np.ndarray, num_envs: int = 256,
                 spec: TaskSpec | None = None, **options: Any):
        """`spec` (agents/task_spec.py), or its fields as keywords, as the PettingZoo env takes them."""
        if num_envs < 1:
            raise ValueError(f"num_envs must be >= 1, got {num_envs}")
        # Validation, layouts and spaces exactly as the PettingZoo env's.
        probe = ImageClassificationTask(images, labels, TaskSpec.of(spec, **options))
        self.images, self.labels, self.classes = probe.images, probe.labels, probe.classes
        self.spec = probe.spec
        self.num_envs, self.n_agents, self.horizon, self.layout = num_envs, probe.n_agents, probe.horizon, probe.layout
        self.core = probe.core
        self.possible_agents = probe.possible_agents
        self.single_observation_space, self.single_action_space = task_spaces(self.core)
        self.generator = torch.Generator().manual_seed(0)

    def reset(self, seed: int | None = None, index: torch.Tensor | None = None):
        """New episodes on the images `index` (any count: an evaluation passes its chunk of the test
        set), or on num_envs images drawn uniformly with the env's generator."""
        if seed is not None:
            self.generator.manual_seed(seed)
        if index is None:
            index = torch.randint(len(self.images), (self.num_envs,), generator=self.generator)
        else:
            index = torch.as_tensor(index, dtype=torch.long).reshape(-1)
            if len(index) and (index.min() < 0 or index.max() >= len(self.images)):
                raise IndexError(f"image indices must lie in 0..{len(self.images) - 1}")
        c = self.core
        poses = world.initial_poses(self.layout, len(index), self.n_agents, c.height, c.width, c.window, self.generator)
        return self.core.start(index, poses), {}

    def step(self, move: torch.Tensor, message: torch.Tensor | None = None, vote: torch.Tensor | None = None):
        obs, reward, prediction = self.core.step(move, message, vote)
        info = {}
        if prediction is not None:
            info = {"label": self.labels[self.core.image_index], "prediction": prediction}
        return obs, reward, self.core.done, info


# ---- module-level constructors, PettingZoo style ------------------------------------------------

@functools.lru_cache(maxsize=4)
def _images(dataset: str, split: str, data_dir: str | None, download: bool):
    """The data set, loaded once per process: PettingZoo's tests and vector learners build many envs."""
    from agents.data import load_dataset

    if split not in ("train", "test"):
        raise ValueError(f"split must be 'train' or 'test', got {split!r}")
    return load_dataset(dataset, split == "train", data_dir or None, download)


def _task_args(dataset, split, data_dir, download, subset):
    from agents.sources import data_dir as resolve_dir

    # the folder resolved before the cache, so a changed MAIC_DATA_DIR is not served stale data
    data = _images(dataset, split, str(resolve_dir(data_dir)), download).subset(subset or None)
    return data.images, data.labels, data.classes


def parallel_env(dataset: str = "mnist", split: str = "train", render_mode: str | None = None, data_dir: str | None = None,
                 download: bool = True, subset: int = 0, **task: Any) -> ImageClassificationTask:
    """The task as a PettingZoo ParallelEnv, on a data set loaded the way ``maic train`` loads it.

    ``dataset`` is any name agents/data.py's load_dataset takes; ``data_dir`` defaults to
    $MAIC_DATA_DIR, then ~/.cache/maic/data; ``subset`` keeps the first K images (0 = all); ``task``
    are agents/task_spec.py's TaskSpec fields (agents=2, window=4, stride=0, horizon=7, layout="inner",
    graph="complete", message_size=12, reward="correct", vote=None), the classes being the data set's.
    """
    spec = TaskSpec.of(**task)
    images, labels, classes = _task_args(dataset, split, data_dir, download, subset)
    return ImageClassificationTask(images, labels, TaskSpec.of(spec, classes=classes), render_mode)


def env(**kwargs):
    """The task as a PettingZoo AEC env (agents act in turn), through PettingZoo's parallel_to_aec."""
    from pettingzoo.utils.conversions import parallel_to_aec

    return parallel_to_aec(parallel_env(**kwargs))


def vector_env(num_envs: int = 256, dataset: str = "mnist", split: str = "train", data_dir: str | None = None,
               download: bool = True, subset: int = 0, **task: Any) -> VectorImageClassificationTask:
    """The task as a VectorImageClassificationTask of num_envs episodes per call; `task` as in parallel_env."""
    spec = TaskSpec.of(**task)
    images, labels, classes = _task_args(dataset, split, data_dir, download, subset)
    return VectorImageClassificationTask(images, labels, num_envs, TaskSpec.of(spec, classes=classes))
