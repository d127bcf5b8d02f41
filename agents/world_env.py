"""The world (agents/world.py) as a PettingZoo ParallelEnv, so other MARL libraries can drive it.

``ImageClassificationEnv`` is the *world only*: an image, each agent's pose, the observation window
o(I, p) and the motion map g(p, a). It holds no model and every reward is 0; the true label is handed
over in ``infos[agent]["label"]`` on the last step, for a caller that scores its own classifier
(this is how maic's own trainer sees the world). ``horizon`` counts *moves* here: the trainer's T
(observations per episode, T − 1 moves) is an env with ``horizon = T - 1``. Episode: ``reset`` picks an
image (uniformly with the env's ``np_random``, or ``options={"index": k}``) and the initial poses
(``world.initial_poses``); each ``step`` moves every agent by one action (up, down, left, right; a move
that would leave the image keeps the agent in place). After ``horizon`` steps every agent is truncated
(never terminated) and ``agents`` becomes empty. Observation per agent: ``{"window": float32 (C, f, f),
"pose": int64 (y, x)}``; ``state()`` is the full image, float32 (C, H, W).
"""
from __future__ import annotations

import functools
from typing import Any

import gymnasium
import numpy as np
import torch
from gymnasium import spaces
from gymnasium.utils import seeding
from pettingzoo import ParallelEnv

from agents import world
from agents.task_spec import TaskSpec

# Outline colours for render(), one per agent, cycled.
_COLOURS = np.array(
    [[230, 25, 75], [60, 180, 75], [0, 130, 200], [245, 130, 48], [145, 30, 180], [70, 240, 240], [240, 50, 230], [210, 245, 60]],
    dtype=np.uint8,
)


def check_actions(live: list[str], actions: dict[str, Any]) -> None:
    """The parallel API's contract for step(): exactly one action per live agent (both envs of maic)."""
    if not live:
        raise RuntimeError("step() called on a finished (or never reset) episode; call reset() first")
    missing = [a for a in live if a not in actions]
    unknown = [a for a in actions if a not in live]
    if missing or unknown:
        raise ValueError(f"step() needs one action per live agent; missing {missing}, unknown {unknown}")


class ImageClassificationEnv(ParallelEnv):
    """Agents moving windows over one image; see the module docstring."""

    metadata = {"name": "maic_image_v0", "render_modes": ["rgb_array"]}

    def __init__(self, images: torch.Tensor | np.ndarray, labels: torch.Tensor | np.ndarray, spec: TaskSpec | None = None,
                 render_mode: str | None = None, **options: Any):
        """`spec` (agents/task_spec.py), or its fields as keywords (n_agents=3, window=8, ...): the world reads
        the agents, window, stride, horizon and layout."""
        spec = TaskSpec.of(spec, **options)
        images, labels = self._check_arguments(images, labels, spec, render_mode)
        channels, height, width = images.shape[1:]
        n_agents, window = spec.n_agents, spec.window

        self.spec = spec
        self.images = images
        self.labels = labels
        self.n_agents = n_agents
        self.window = window
        self.stride = spec.stride if spec.stride > 0 else window
        self.horizon = spec.horizon
        self.layout = spec.layout
        self.render_mode = render_mode
        self.channels, self.height, self.width = channels, height, width

        self.possible_agents = [f"agent_{i}" for i in range(n_agents)]
        self.agents: list[str] = []
        self.observation_spaces = {
            a: spaces.Dict(
                {
                    "window": spaces.Box(0.0, 1.0, (channels, window, window), np.float32),
                    "pose": spaces.Box(
                        low=np.zeros(2, dtype=np.int64),
                        high=np.array([height - window, width - window], dtype=np.int64),
                        shape=(2,),
                        dtype=np.int64,
                    ),
                }
            )
            for a in self.possible_agents
        }
        self.action_spaces = {a: spaces.Discrete(4) for a in self.possible_agents}
        self.state_space = spaces.Box(0.0, 1.0, (channels, height, width), np.float32)

        self._np_random: np.random.Generator | None = None
        self.image_index: int | None = None
        self.poses: torch.Tensor | None = None  # (n_agents, 2), long
        self.timestep = 0

    # ---- spaces -------------------------------------------------------------------------------
    # The same object on every call (PettingZoo's api test checks identity; seeding relies on it).
    @functools.lru_cache(maxsize=None)
    def observation_space(self, agent: str) -> spaces.Dict:
        return self.observation_spaces[agent]

    @functools.lru_cache(maxsize=None)
    def action_space(self, agent: str) -> spaces.Discrete:
        return self.action_spaces[agent]

    # ---- RNG ----------------------------------------------------------------------------------
    @property
    def np_random(self) -> np.random.Generator:
        if self._np_random is None:
            self._np_random, _ = seeding.np_random()
        return self._np_random

    # ---- episode ------------------------------------------------------------------------------
    def _draw_episode(self, seed: int | None, options: dict[str, Any] | None) -> tuple[int, torch.Tensor]:
        """The image index and initial poses (n_agents, 2) of a new episode, from the env's RNG.

        Shared by this env and ImageClassificationTask, so both draw episodes the same way.
        """
        if seed is not None:
            self._np_random, _ = seeding.np_random(seed)
        rng = self.np_random
        options = options or {}
        if options.get("index") is not None:
            index = int(options["index"])
            if not 0 <= index < len(self.images):
                raise IndexError(f"image index {index} is outside 0..{len(self.images) - 1}")
        else:
            index = int(rng.integers(len(self.images)))
        # Always draw the torch seed, so the RNG stream does not depend on the layout or on "index".
        generator = torch.Generator().manual_seed(int(rng.integers(2**63 - 1)))
        poses = world.initial_poses(self.layout, 1, self.n_agents, self.height, self.width, self.window, generator)[0]
        self._check_poses(poses, self.height, self.width, self.window)
        return index, poses

    def reset(self, seed: int | None = None, options: dict[str, Any] | None = None):
        index, poses = self._draw_episode(seed, options)
        self.image_index = index
        self.poses = poses.clone()
        self.timestep = 0
        self.agents = self.possible_agents[:]
        infos = {a: {} for a in self.agents}
        return self._observations(), infos

    def step(self, actions: dict[str, Any]):
        check_actions(self.agents, actions)
        acts = []
        for a in self.agents:
            act = int(np.asarray(actions[a]).reshape(()))
            if not self.action_spaces[a].contains(act):
                raise ValueError(f"{a}: action {actions[a]!r} is not in {self.action_spaces[a]}")
            acts.append(act)
        self.poses = world.move(
            self.poses, torch.tensor(acts, dtype=torch.long), self.stride, self.height, self.width, self.window
        )
        self.timestep += 1

        live = self.agents
        observations = self._observations()
        rewards = {a: 0.0 for a in live}
        terminations = {a: False for a in live}
        done = self.timestep >= self.horizon
        truncations = {a: done for a in live}
        if done:
            label = int(self.labels[self.image_index])
            infos = {a: {"label": label, "image_index": self.image_index} for a in live}
            self.agents = []
        else:
            infos = {a: {} for a in live}
        return observations, rewards, terminations, truncations, infos

    def state(self) -> np.ndarray:
        if self.image_index is None:
            raise RuntimeError("state() before reset()")
        return self.images[self.image_index].numpy().copy()

    def render(self) -> np.ndarray | None:
        """With render_mode "rgb_array": the current image as uint8 (H', W', 3), each agent's window outlined.

        The image is scaled up by an integer factor (to about 224 pixels a side) so a 1-pixel outline
        does not cover the small windows.
        """
        if self.render_mode is None:
            gymnasium.logger.warn("render() called without a render_mode; pass render_mode='rgb_array'")
            return None
        if self.image_index is None:
            raise RuntimeError("render() before reset()")
        img = self.images[self.image_index].numpy()
        if img.shape[0] == 3:
            rgb = img.transpose(1, 2, 0)
        else:  # grey (or any other channel count): show the channel mean as grey
            rgb = np.repeat(img.mean(axis=0)[:, :, None], 3, axis=2)
        rgb = (rgb * 255.0 + 0.5).astype(np.uint8)
        scale = max(1, 224 // max(self.height, self.width))
        rgb = np.ascontiguousarray(rgb.repeat(scale, axis=0).repeat(scale, axis=1))
        f = self.window * scale
        for i, (y, x) in enumerate(self.poses.tolist()):
            y0, x0, y1, x1 = y * scale, x * scale, y * scale + f - 1, x * scale + f - 1
            c = _COLOURS[i % len(_COLOURS)]
            rgb[y0, x0 : x1 + 1] = c
            rgb[y1, x0 : x1 + 1] = c
            rgb[y0 : y1 + 1, x0] = c
            rgb[y0 : y1 + 1, x1] = c
        return rgb

    def close(self):
        pass

    # ---- helpers ------------------------------------------------------------------------------
    def _observations(self) -> dict[str, dict[str, np.ndarray]]:
        index = torch.full((self.n_agents,), self.image_index, dtype=torch.long)
        windows = world.observe(self.images, index, self.poses, self.window).numpy()
        poses = self.poses.numpy().astype(np.int64)
        return {
            a: {"window": windows[i].copy(), "pose": poses[i].copy()}
            for i, a in enumerate(self.possible_agents)
            if a in self.agents
        }

    def _check_arguments(self, images, labels, spec: TaskSpec, render_mode):
        """The constructor's arguments as (B, C, H, W) float32 images and (B,) labels, or a ValueError
        naming the first bad one; a bad layout fails here rather than at the first reset."""
        images = torch.as_tensor(images).detach().to("cpu", torch.float32).contiguous()
        labels = torch.as_tensor(labels).detach().to("cpu").reshape(-1)
        if images.dim() != 4:
            raise ValueError(f"images must be (B, C, H, W), got shape {tuple(images.shape)}")
        if len(labels) != len(images):
            raise ValueError(f"{len(images)} images but {len(labels)} labels")
        if len(images) == 0:
            raise ValueError("no images")
        if not torch.isfinite(images).all() or images.min() < 0 or images.max() > 1:
            raise ValueError("images must be floats in [0, 1]")
        n_agents, window, stride, horizon, layout = spec.n_agents, spec.window, spec.stride, spec.horizon, spec.layout
        if n_agents < 1:
            raise ValueError(f"n_agents must be >= 1, got {n_agents}")
        if horizon < 1:
            raise ValueError(f"horizon must be >= 1, got {horizon}")
        if window < 1:
            raise ValueError(f"window must be >= 1, got {window}")
        if stride < 0:
            raise ValueError(f"stride must be >= 0 (0 means the window size), got {stride}")
        if render_mode is not None and render_mode not in self.metadata["render_modes"]:
            raise ValueError(f"render_mode {render_mode!r} is not one of {self.metadata['render_modes']}")

        _, _, height, width = images.shape
        if window > height or window > width:
            raise ValueError(f"window {window} does not fit in a {height}x{width} image")
        # Fail at construction, not at the first reset, on a bad layout (and check it yields in-image poses).
        probe = world.initial_poses(layout, 1, n_agents, height, width, window, torch.Generator().manual_seed(0))
        self._check_poses(probe[0], height, width, window)
        return images, labels

    @staticmethod
    def _check_poses(poses: torch.Tensor, height: int, width: int, window: int) -> None:
        ys, xs = poses[:, 0], poses[:, 1]
        if (ys < 0).any() or (ys > height - window).any() or (xs < 0).any() or (xs > width - window).any():
            raise ValueError(
                f"initial poses {poses.tolist()} put a {window}x{window} window outside the {height}x{width} image"
            )
