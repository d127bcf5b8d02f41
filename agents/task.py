"""The paper's task as a cooperative, communicating PettingZoo env: the world, messages, a vote, a reward.

``ImageClassificationTask`` is the paper's task (Mousavi et al., IROS 2019) as a cooperative,
communicating MARL problem that any PettingZoo learner can train on; agents/env.py builds it with
working defaults (MNIST, N = 2, f = 4, T = 7, complete graph) as ``parallel_env()``, ``env()`` (AEC)
and ``vector_env()`` (batched):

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

from typing import Any

import numpy as np
import torch
import torch.nn.functional as F
from gymnasium import spaces

from agents import world
from agents.graph import check_graph, load_graph
from agents.task_spec import TaskSpec
from agents.world_env import ImageClassificationEnv, check_actions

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

    def __init__(self, images: torch.Tensor, labels: torch.Tensor, spec: TaskSpec):
        """`spec.classes` must be given (the task resolves it from the labels)."""
        classes, n_agents, window, stride, horizon = spec.classes, spec.n_agents, spec.window, spec.stride, spec.horizon
        graph, message_size, reward, vote = spec.graph, spec.message_size, spec.reward, spec.vote
        if classes is None:
            raise ValueError("TaskCore needs spec.classes")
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

    def __init__(self, images: torch.Tensor | np.ndarray, labels: torch.Tensor | np.ndarray, spec: TaskSpec | None = None,
                 render_mode: str | None = None, **options: Any):
        """`spec` (agents/task_spec.py), or its fields as keywords (n_agents=3, reward="l2", ...)."""
        spec = TaskSpec.of(spec, **options)
        super().__init__(images, labels, spec, render_mode)
        classes = spec.classes if spec.classes is not None else int(self.labels.max()) + 1
        if self.labels.min() < 0 or self.labels.max() >= classes:
            raise ValueError(f"labels must lie in 0..{classes - 1}, got {int(self.labels.min())}..{int(self.labels.max())}")
        self.spec = TaskSpec.of(spec, classes=classes)
        self.classes = classes
        self.core = TaskCore(self.images, self.labels, self.spec)
        self.graph, self.vote, self.reward_kind = self.core.graph, self.core.vote, spec.reward
        self.message_size = spec.message_size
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
        check_actions(self.agents, actions)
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
