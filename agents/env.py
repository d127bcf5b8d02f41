"""maic as PettingZoo environments: the world alone, and the paper's task as a MARL benchmark.

Two environments, sharing the world of agents/world.py (windows, moves, initial layouts):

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

``ImageClassificationTask`` (``parallel_env()``, ``env()`` for AEC, ``vector_env()`` batched) is the
paper's task (Mousavi et al., IROS 2019) as a cooperative, communicating MARL problem that any
PettingZoo learner can train on, with working defaults (MNIST, N = 2, f = 4, T = 7, complete graph):

* ``horizon`` is T, the number of observations, as in ``maic train``: an episode is T env steps; the
  move of step t < T moves the agent before observation t + 1, the move of the last step is ignored
  (T observations, T − 1 moves, exactly maic's episodes).
* action per agent, a ``Dict``: ``"move"`` Discrete(4); ``"message"`` Box[−1, 1]^{n_m} (the paper's
  message m_i(t), clipped into the box), delivered to the agent's out-neighbours at the next step;
  ``"vote"``, read on the last step only: Discrete(M) (``vote="discrete"``) or class scores
  Box(M) (``vote="scores"``, the paper's q_i). A missing "message" counts as zeros and a missing
  "vote" is allowed before the last step, so hand-written drivers stay short.
* observation per agent, a ``Dict``: ``"window"`` float32 (C, f, f); ``"pose"`` int64 (y, x);
  ``"messages"`` float32 (K, n_m), the previous step's messages of the agent's in-neighbours in the
  order of ``Graph.in_neighbours`` (zeros at t = 0; K is the largest in-degree, shorter inboxes are
  zero-padded so that every agent has the same space, which parameter sharing needs); ``"time"``
  Discrete(T + 1), the step index t (T only on the final observation, after which nobody acts).
  With ``message_size=0`` there is no message channel (no "message" action, no "messages" key).
* reward, shared by every agent, 0 until the last step, then from the team's answer q̄ = the mean over
  agents of their one-hot votes (discrete) or of their scores (maic's consensus average):
  ``"correct"``: 1 if q̄'s largest entry is the label, 1/k when k classes tie for it (the expected
  accuracy of a random tie-break, so two agents that disagree earn 0.5 if one is right);
  ``"neg-ce"`` (scores only): log softmax(q̄)[label], maic's ``--reward ce``;
  ``"l2"`` (scores only): −‖q̄ − e_label‖², the paper's reward.
* the episode ends by *termination* after T steps (the task is over, there is nothing to bootstrap),
  never truncation. The final ``infos`` carry ``label``, ``image_index``, ``prediction`` (argmax q̄,
  lowest class on ties) and ``correct``; ``state()`` is the image.

Why a separate class and not rewards in the world env: the world env is what maic's own drivers and
tests replay against, and a reward there would need a classifier; the task makes the classifier part
of the agents' action, so that generic MARL algorithms can learn the whole problem.
"""
from __future__ import annotations

import functools
from typing import Any

import gymnasium
import numpy as np
import torch
import torch.nn.functional as F
from gymnasium import spaces
from gymnasium.utils import seeding
from pettingzoo import ParallelEnv

from agents import world
from agents.graph import Graph, check_graph, load_graph

# Outline colours for render(), one per agent, cycled.
_COLOURS = np.array(
    [[230, 25, 75], [60, 180, 75], [0, 130, 200], [245, 130, 48], [145, 30, 180], [70, 240, 240], [240, 50, 230], [210, 245, 60]],
    dtype=np.uint8,
)


class ImageClassificationEnv(ParallelEnv):
    """Agents moving windows over one image; see the module docstring."""

    metadata = {"name": "maic_image_v0", "render_modes": ["rgb_array"]}

    def __init__(
        self,
        images: torch.Tensor | np.ndarray,
        labels: torch.Tensor | np.ndarray,
        n_agents: int = 2,
        window: int = 4,
        stride: int = 0,
        horizon: int = 7,
        layout: str = "inner",
        render_mode: str | None = None,
    ):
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

        _, channels, height, width = images.shape
        if window > height or window > width:
            raise ValueError(f"window {window} does not fit in a {height}x{width} image")
        # Fail at construction, not at the first reset, on a bad layout (and check it yields in-image poses).
        probe = world.initial_poses(layout, 1, n_agents, height, width, window, torch.Generator().manual_seed(0))
        self._check_poses(probe[0], height, width, window)

        self.images = images
        self.labels = labels
        self.n_agents = n_agents
        self.window = window
        self.stride = stride if stride > 0 else window
        self.horizon = horizon
        self.layout = layout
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
        if not self.agents:
            raise RuntimeError("step() called on a finished (or never reset) episode; call reset() first")
        missing = [a for a in self.agents if a not in actions]
        unknown = [a for a in actions if a not in self.agents]
        if missing or unknown:
            raise ValueError(f"step() needs one action per live agent; missing {missing}, unknown {unknown}")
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

    @staticmethod
    def _check_poses(poses: torch.Tensor, height: int, width: int, window: int) -> None:
        ys, xs = poses[:, 0], poses[:, 1]
        if (ys < 0).any() or (ys > height - window).any() or (xs < 0).any() or (xs > width - window).any():
            raise ValueError(
                f"initial poses {poses.tolist()} put a {window}x{window} window outside the {height}x{width} image"
            )


# =============================================================================================
# The task: the world plus a message channel, a class vote and a shared reward.

REWARDS = ("correct", "neg-ce", "l2")
VOTES = ("discrete", "scores")
MESSAGE_BOUND = 1.0  # messages live in [-1, 1]^n_m, so the observation space is bounded


def team_reward(kind: str, votes: torch.Tensor, labels: torch.Tensor, classes: int) -> tuple[torch.Tensor, torch.Tensor]:
    """The shared reward (B,) and the team's prediction (B,) from every agent's vote.

    votes: (B, N) long class votes, or (B, N, M) float class scores. q̄ is the mean over agents of the
    one-hot votes, or of the scores (the exact consensus average maic's agents reach). "neg-ce" and
    "l2" equal learner/loss.py's "ce" and "l2" rewards of q̄ (a test checks it), so the task's reward
    is the one maic trains on, not a look-alike.
    """
    if kind not in REWARDS:
        raise ValueError(f"unknown reward {kind!r}; choose one of {', '.join(REWARDS)}")
    if votes.dim() == 2:
        if kind != "correct":
            raise ValueError(f"reward {kind!r} needs class scores (vote='scores'), not discrete votes")
        q_bar = F.one_hot(votes, classes).to(torch.float32).mean(1)
    else:
        q_bar = votes.to(torch.float32).mean(1)
    labels = labels.reshape(-1, 1)
    prediction = q_bar.argmax(-1)
    if kind == "correct":
        top = q_bar == q_bar.max(-1, keepdim=True).values
        reward = top.gather(1, labels).squeeze(1).float() / top.sum(-1).float()
    elif kind == "neg-ce":
        reward = torch.log_softmax(q_bar, -1).gather(1, labels).squeeze(1)
    else:
        reward = -(q_bar - F.one_hot(labels.squeeze(1), classes).to(q_bar.dtype)).pow(2).sum(-1)
    return reward, prediction


def _resolve_vote(reward: str, vote: str | None) -> str:
    if reward not in REWARDS:
        raise ValueError(f"unknown reward {reward!r}; choose one of {', '.join(REWARDS)}")
    if vote is None:  # the natural pairing: a vote to count, or scores to score
        vote = "discrete" if reward == "correct" else "scores"
    if vote not in VOTES:
        raise ValueError(f"unknown vote {vote!r}; choose one of {', '.join(VOTES)}")
    if vote == "discrete" and reward != "correct":
        raise ValueError(f"reward {reward!r} needs class scores: use vote='scores' (discrete votes only support 'correct')")
    return vote


class TaskCore:
    """The task's dynamics for B episodes at once, on tensors (no Python loop over agents or images).

    Both the PettingZoo env (B = 1) and the vectorized env (B = num_envs) run on it, so they cannot
    drift apart. Windows and moves are agents/world.py's; the inbox is one gather through
    ``inbox_index`` (N, K): slot k of agent i holds sender ``in_neighbours(i)[k]``, and a missing
    sender points at an extra all-zero row, so zero-padding costs nothing.
    """

    def __init__(
        self,
        images: torch.Tensor,
        labels: torch.Tensor,
        classes: int,
        n_agents: int,
        window: int,
        stride: int,
        horizon: int,
        graph: str | Graph,
        message_size: int,
        reward: str,
        vote: str | None,
    ):
        if message_size < 0:
            raise ValueError(f"message_size must be >= 0 (0 = no messages), got {message_size}")
        if horizon < 1:
            raise ValueError(f"horizon must be >= 1, got {horizon}")
        self.images, self.labels, self.classes = images, labels, classes
        self.n_agents, self.window, self.horizon = n_agents, window, horizon
        self.stride = stride if stride > 0 else window
        self.message_size = message_size
        self.reward_kind, self.vote = reward, _resolve_vote(reward, vote)
        self.graph = load_graph(graph, n_agents) if isinstance(graph, str) else check_graph(graph, n_agents)
        ins = [self.graph.in_neighbours(i) for i in range(n_agents)]
        self.inbox_size = max(1, max(len(s) for s in ins))
        index = torch.full((n_agents, self.inbox_size), n_agents, dtype=torch.long)
        for i, senders in enumerate(ins):
            index[i, : len(senders)] = torch.tensor(senders, dtype=torch.long)
        self.inbox_index = index
        _, self.channels, self.height, self.width = images.shape
        self.image_index: torch.Tensor | None = None
        self.poses: torch.Tensor | None = None  # (B, N, 2)
        self.sent: torch.Tensor | None = None  # (B, N + 1, n_m); row N stays zero
        self.t = 0

    def start(self, image_index: torch.Tensor, poses: torch.Tensor) -> dict[str, Any]:
        """New episodes on images `image_index` (B,) from poses (B, N, 2); returns the first observation."""
        self.image_index = image_index.to(torch.long)
        self.poses = poses.to(torch.long).clone()
        self.sent = torch.zeros(len(image_index), self.n_agents + 1, self.message_size)
        self.t = 0
        return self.observe()

    def observe(self) -> dict[str, Any]:
        """{"window": (B, N, C, f, f), "pose": (B, N, 2), "messages": (B, N, K, n_m), "time": int}."""
        B, N = self.poses.shape[:2]
        windows = world.observe(
            self.images, self.image_index.repeat_interleave(N), self.poses.reshape(B * N, 2), self.window
        ).view(B, N, self.channels, self.window, self.window)
        obs: dict[str, Any] = {"window": windows, "pose": self.poses.clone(), "time": self.t}
        if self.message_size:
            obs["messages"] = self.sent[:, self.inbox_index]
        return obs

    @property
    def done(self) -> bool:
        return self.t >= self.horizon

    def step(self, move: torch.Tensor, message: torch.Tensor | None, vote: torch.Tensor | None):
        """One step of every episode: move (B, N) long, message (B, N, n_m), vote (B, N) or (B, N, M).

        Returns (observation, reward (B,), prediction (B,) or None). The reward is zero and the vote
        unread before the last step; the move of the last step is not taken.
        """
        if self.done:
            raise RuntimeError("step() on finished episodes; call reset() first")
        B, N = self.poses.shape[:2]
        last = self.t == self.horizon - 1
        if not last:
            moved = world.move(self.poses.reshape(B * N, 2), move.reshape(B * N).to(torch.long), self.stride,
                               self.height, self.width, self.window)
            self.poses = moved.view(B, N, 2)
        if self.message_size:
            if message is None:
                message = torch.zeros(B, N, self.message_size)
            # in place: observe() hands out copies (advanced indexing), never views of self.sent
            self.sent[:, :N] = message.to(torch.float32).clamp(-MESSAGE_BOUND, MESSAGE_BOUND)
        self.t += 1
        prediction = None
        reward = torch.zeros(B)
        if last:
            if vote is None:
                raise ValueError("the last step needs every agent's vote")
            reward, prediction = team_reward(self.reward_kind, vote, self.labels[self.image_index], self.classes)
        return self.observe(), reward, prediction


class ImageClassificationTask(ImageClassificationEnv):
    """The paper's task as a cooperative, communicating PettingZoo ParallelEnv; see the module docstring.

    A subclass of the world env, so that validation, image choice and seeding, ``state()`` and
    ``render()`` are the world's; only the spaces, ``step`` and the observations are the task's.
    """

    metadata = {"name": "maic_classify_v0", "render_modes": ["rgb_array"], "is_parallelizable": True}

    def __init__(
        self,
        images: torch.Tensor | np.ndarray,
        labels: torch.Tensor | np.ndarray,
        n_agents: int = 2,
        window: int = 4,
        stride: int = 0,
        horizon: int = 7,
        graph: str | Graph = "complete",
        message_size: int = 12,
        layout: str = "inner",
        reward: str = "correct",
        vote: str | None = None,
        classes: int | None = None,
        render_mode: str | None = None,
    ):
        super().__init__(images, labels, n_agents, window, stride, horizon, layout, render_mode)
        if classes is None:
            classes = int(self.labels.max()) + 1
        if self.labels.min() < 0 or self.labels.max() >= classes:
            raise ValueError(f"labels must lie in 0..{classes - 1}, got {int(self.labels.min())}..{int(self.labels.max())}")
        self.classes = classes
        self.core = TaskCore(self.images, self.labels, classes, n_agents, window, stride, horizon, graph,
                             message_size, reward, vote)
        self.graph, self.vote, self.reward_kind = self.core.graph, self.core.vote, reward
        self.message_size = message_size
        obs, act = task_spaces(self.core)
        self.observation_spaces = {a: obs for a in self.possible_agents}
        self.action_spaces = {a: act for a in self.possible_agents}
        # The base class caches observation_space()/action_space() per instance and agent; the cache
        # is keyed on self, so the task's dicts above are what they return.

    def reset(self, seed: int | None = None, options: dict[str, Any] | None = None):
        index, poses = self._draw_episode(seed, options)
        self.image_index, self.timestep = index, 0
        obs = self.core.start(torch.tensor([index]), poses[None])
        self.poses = self.core.poses[0]
        self.agents = self.possible_agents[:]
        return self._split(obs), {a: {} for a in self.agents}

    def step(self, actions: dict[str, Any]):
        if not self.agents:
            raise RuntimeError("step() called on a finished (or never reset) episode; call reset() first")
        missing = [a for a in self.agents if a not in actions]
        unknown = [a for a in actions if a not in self.agents]
        if missing or unknown:
            raise ValueError(f"step() needs one action per live agent; missing {missing}, unknown {unknown}")
        last = self.timestep == self.horizon - 1
        moves, messages, votes = zip(*(self._parse(a, actions[a], last) for a in self.agents))
        message = torch.from_numpy(np.stack(messages))[None] if self.message_size else None
        if not last:
            vote = None
        elif self.vote == "discrete":
            vote = torch.tensor([votes], dtype=torch.long)
        else:
            vote = torch.from_numpy(np.stack(votes))[None]
        obs, reward, prediction = self.core.step(torch.tensor([moves], dtype=torch.long), message, vote)
        self.poses = self.core.poses[0]
        self.timestep += 1

        live = self.agents
        observations = self._split(obs)  # before the agents leave: the final observation is theirs
        r = float(reward[0])
        rewards = {a: r for a in live}
        terminations = {a: last for a in live}
        truncations = {a: False for a in live}
        if last:
            label = int(self.labels[self.image_index])
            info = {"label": label, "image_index": self.image_index, "prediction": int(prediction[0]),
                    "correct": r}
            infos = {a: dict(info) for a in live}
            self.agents = []
        else:
            infos = {a: {} for a in live}
        return observations, rewards, terminations, truncations, infos

    # ---- helpers ------------------------------------------------------------------------------
    def _parse(self, agent: str, action: Any, last: bool):
        """One agent's action as (move, message array, vote), with a one-line error for a bad one."""
        if not isinstance(action, dict) or "move" not in action:
            raise ValueError(f"{agent}: an action is a dict with 'move' (and 'message', 'vote'), got {action!r}")
        move = int(np.asarray(action["move"]).reshape(()))
        if not 0 <= move < 4:
            raise ValueError(f"{agent}: move {action['move']!r} is not one of 0..3")
        message = None
        if self.message_size:
            raw = action.get("message")
            message = np.zeros(self.message_size, np.float32) if raw is None else np.asarray(raw, np.float32)
            if message.shape != (self.message_size,) or not np.isfinite(message).all():
                raise ValueError(f"{agent}: message must be {self.message_size} finite numbers, got shape {message.shape}")
        vote = action.get("vote")
        if last:
            if vote is None:
                raise ValueError(f"{agent}: the last step (t = {self.horizon - 1}) needs a 'vote'")
            if self.vote == "discrete":
                vote = int(np.asarray(vote).reshape(()))
                if not 0 <= vote < self.classes:
                    raise ValueError(f"{agent}: vote {action['vote']!r} is not a class in 0..{self.classes - 1}")
            else:
                vote = np.asarray(vote, np.float32)
                if vote.shape != (self.classes,) or not np.isfinite(vote).all():
                    raise ValueError(f"{agent}: vote must be {self.classes} finite class scores, got shape {vote.shape}")
        return move, message, vote

    def _split(self, obs: dict[str, Any]) -> dict[str, dict[str, Any]]:
        windows, poses = obs["window"][0].numpy(), obs["pose"][0].numpy().astype(np.int64)
        messages = obs["messages"][0].numpy() if self.message_size else None
        out = {}
        for i, a in enumerate(self.possible_agents):
            if a not in self.agents:
                continue
            o = {"window": windows[i].copy(), "pose": poses[i].copy(), "time": np.int64(obs["time"])}
            if messages is not None:
                o["messages"] = messages[i].copy()
            out[a] = o
        return out


def task_spaces(core: TaskCore) -> tuple[spaces.Dict, spaces.Dict]:
    """One agent's observation and action space (the same for every agent, for parameter sharing)."""
    f, C, H, W = core.window, core.channels, core.height, core.width
    obs = {
        "window": spaces.Box(0.0, 1.0, (C, f, f), np.float32),
        "pose": spaces.Box(np.zeros(2, np.int64), np.array([H - f, W - f], np.int64), (2,), np.int64),
        "time": spaces.Discrete(core.horizon + 1),
    }
    act: dict[str, spaces.Space] = {"move": spaces.Discrete(4)}
    if core.message_size:
        obs["messages"] = spaces.Box(-MESSAGE_BOUND, MESSAGE_BOUND, (core.inbox_size, core.message_size), np.float32)
        act["message"] = spaces.Box(-MESSAGE_BOUND, MESSAGE_BOUND, (core.message_size,), np.float32)
    if core.vote == "discrete":
        act["vote"] = spaces.Discrete(core.classes)
    else:
        act["vote"] = spaces.Box(-np.inf, np.inf, (core.classes,), np.float32)
    return spaces.Dict(obs), spaces.Dict(act)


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

    def __init__(
        self,
        images: torch.Tensor | np.ndarray,
        labels: torch.Tensor | np.ndarray,
        num_envs: int = 256,
        n_agents: int = 2,
        window: int = 4,
        stride: int = 0,
        horizon: int = 7,
        graph: str | Graph = "complete",
        message_size: int = 12,
        layout: str = "inner",
        reward: str = "correct",
        vote: str | None = None,
        classes: int | None = None,
    ):
        if num_envs < 1:
            raise ValueError(f"num_envs must be >= 1, got {num_envs}")
        # Validation, layouts and spaces exactly as the PettingZoo env's.
        probe = ImageClassificationTask(images, labels, n_agents, window, stride, horizon, graph, message_size,
                                        layout, reward, vote, classes)
        self.images, self.labels, self.classes = probe.images, probe.labels, probe.classes
        self.num_envs, self.n_agents, self.horizon, self.layout = num_envs, n_agents, horizon, layout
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
    from agents.data import data_dir as resolve_dir

    # the folder resolved before the cache, so a changed MAIC_DATA_DIR is not served stale data
    data = _images(dataset, split, str(resolve_dir(data_dir)), download).subset(subset or None)
    return data.images, data.labels, data.classes


def parallel_env(
    dataset: str = "mnist",
    split: str = "train",
    agents: int = 2,
    window: int = 4,
    stride: int = 0,
    horizon: int = 7,
    graph: str = "complete",
    message_size: int = 12,
    layout: str = "inner",
    reward: str = "correct",
    vote: str | None = None,
    render_mode: str | None = None,
    data_dir: str | None = None,
    download: bool = True,
    subset: int = 0,
) -> ImageClassificationTask:
    """The task as a PettingZoo ParallelEnv, on a data set loaded the way ``maic train`` loads it.

    ``dataset`` is any name agents/data.py's load_dataset takes; ``data_dir`` defaults to
    $MAIC_DATA_DIR, then ~/.cache/maic/data; ``subset`` keeps the first K images (0 = all).
    """
    images, labels, classes = _task_args(dataset, split, data_dir, download, subset)
    return ImageClassificationTask(images, labels, agents, window, stride, horizon, graph, message_size, layout,
                                   reward, vote, classes, render_mode)


def env(**kwargs):
    """The task as a PettingZoo AEC env (agents act in turn), through PettingZoo's parallel_to_aec."""
    from pettingzoo.utils.conversions import parallel_to_aec

    return parallel_to_aec(parallel_env(**kwargs))


def vector_env(num_envs: int = 256, dataset: str = "mnist", split: str = "train", agents: int = 2, window: int = 4,
               stride: int = 0, horizon: int = 7, graph: str = "complete", message_size: int = 12,
               layout: str = "inner", reward: str = "correct", vote: str | None = None, data_dir: str | None = None,
               download: bool = True, subset: int = 0) -> VectorImageClassificationTask:
    """The task as a VectorImageClassificationTask of num_envs episodes per call."""
    images, labels, classes = _task_args(dataset, split, data_dir, download, subset)
    return VectorImageClassificationTask(images, labels, num_envs, agents, window, stride, horizon, graph,
                                         message_size, layout, reward, vote, classes)
