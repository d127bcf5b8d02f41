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

_KEY_LIMIT = 1 << 62  # int64 keys stay below this before each multiplication by the number of positions


class Branches:
    """The groups of E episodes of N agents at the current step: `member[e]` is episode e's group.

    Poses are position indices in [0, positions). `advance(position)` regroups after a move; then
    `parent[g]` is the group at the previous step that group g came from (None: the groups did not
    change). Once more than 3/4 of the episodes are groups of their own (an untrained policy's rollouts after
    one move), every episode becomes its own group (a few alike episodes computed twice cost less than
    regrouping every step): members are the episodes in order and stay so (None for every index below:
    the identity)."""

    def __init__(self, image: torch.Tensor, position: torch.Tensor, positions: int):
        self.episodes, self.agents = position.shape
        self.positions = positions
        self.member, self.parent, self.count = image, None, int(image.max()) + 1 if len(image) else 0
        self.parted = False
        self._regroup(position, first=True)

    def _regroup(self, position: torch.Tensor, first: bool = False) -> None:
        if self.parted:
            self.parent = None
            return
        key, bound = self.member, self.count
        for i in range(self.agents):
            if bound * self.positions >= _KEY_LIMIT:  # renumber the keys so far before they could overflow
                distinct, key = torch.unique(key, return_inverse=True)
                bound = len(distinct)
            key, bound = key * self.positions + position[:, i], bound * self.positions
        distinct, member = torch.unique(key, return_inverse=True)
        count, device = len(distinct), key.device
        if count * 4 > self.episodes * 3:  # (nearly) all parted: the episodes themselves, in order, from here on
            parent, count = None if first else self.member, self.episodes
            self.member, self.parted = torch.arange(count, device=device), True
        else:  # keys are sorted with the old group first, so an unsplit grouping keeps its order
            parent = None if first or count == self.count else (
                torch.empty(count, dtype=torch.long, device=device).scatter_(0, member, self.member))
            self.member = member
        self.parent, self.count = parent, count
        self._rep = None if self.parted else torch.empty(count, dtype=torch.long, device=device).scatter_(
            0, member, torch.arange(self.episodes, device=device))

    def advance(self, position: torch.Tensor) -> None:
        """Regroup after a move: position (E, N), every agent's pose index now."""
        self._regroup(position)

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
        return None if self.parted else self._rows(self._rep)
