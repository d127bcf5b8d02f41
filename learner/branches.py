"""Rollouts that have not parted yet, stepped once: the R rollouts of an image start alike and stay
alike for as long as their agents stand at the same poses.

A step's state depends only on the image, the poses so far and the previous state (the observation,
λ and the messages are functions of them), so episodes of one image whose agents have stood at the
same poses at every step so far hold the same state: one row per agent of the group computes it.
Groups only ever split (a sampled move sends two members apart), and a group that splits hands its
state to each part. With an untrained policy the R = 4 rollouts part within a step or two, but a
trained one is all but deterministic: after the first policy epoch of the f=2, T=9 recipe 25% of
the rows are distinct at every step, that is, the 4 rollouts of every image are one
(docs/PERFORMANCE.md). learner/sampled.py and learner/sampled_all.py step the groups, not the episodes.

Rows of a group are (group, agent), as episodes' rows are (episode, agent), so every per-row index
below is `group · N + agent`.
"""
from __future__ import annotations

import torch

from agents.alike import Alike

_KEY_LIMIT = 1 << 62  # int64 keys stay below this before each multiplication by the number of positions


class Branches(Alike):
    """The groups of E episodes of N agents at the current step (agents/alike.Alike's grouping, keyed by every
    agent's pose): `member[e]` is episode e's group, `parent[g]` the group at the previous step that group g
    came from (None: the groups did not change). Poses are position indices in [0, positions);
    `advance(position)` regroups after a move. The row indices below are None where they are the identity."""

    def __init__(self, image: torch.Tensor, position: torch.Tensor, positions: int):
        self.agents, self.positions = position.shape[1], positions
        super().__init__(self._key(image, int(image.max()) + 1 if len(image) else 0, position))

    def _key(self, key: torch.Tensor, bound: int, position: torch.Tensor) -> torch.Tensor:
        """key · P^N + the agents' positions, exact: renumbered before it could overflow int64."""
        for i in range(self.agents):
            if bound * self.positions >= _KEY_LIMIT:
                distinct, key = torch.unique(key, return_inverse=True)
                bound = len(distinct)
            key, bound = key * self.positions + position[:, i], bound * self.positions
        return key

    def advance(self, position: torch.Tensor) -> None:
        """Regroup after a move: position (E, N), every agent's pose index now."""
        if not self.parted:
            self.regroup(self._key(self.member, self.count, position))
        else:
            self.parent = None

    def _rows(self, groups: torch.Tensor) -> torch.Tensor:
        return (groups[:, None] * self.agents + torch.arange(self.agents, device=groups.device)).reshape(-1)

    @property
    def rows(self) -> int:
        """Rows computed at this step: groups × agents."""
        return self.count * self.agents

    def episode_rows(self) -> torch.Tensor | None:
        """(E·N,) the group row of each episode row: expands a group-row tensor to the episodes."""
        return None if self.parted else self._rows(self.member)

    def parent_rows(self) -> torch.Tensor | None:
        """(G·N,) the previous step's group row of each group row: hands a split group's state to its parts."""
        return None if self.parent is None else self._rows(self.parent)

    def rep_rows(self) -> torch.Tensor | None:
        """(G·N,) one episode row of each group row: where a group's agents stand."""
        return None if self.parted else self._rows(self.rep)
