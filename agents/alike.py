"""An agent process's episodes that hold the same state, stepped once: the agent's side of
learner/branches.py, decided from what one agent has.

An agent's state in an episode depends only on the image, its own poses and the messages it has
received so far; so episodes of one image that were alike at the last step, stand at the same
pose now and received bit for bit the same inbox are alike at this step too. A trained policy keeps
an image's rollouts together (docs/PERFORMANCE.md), and then one row computes each group. Inbox rows
are grouped by a 64-bit hash of their bits and then compared with their group's first row: a
collision (or any doubt) parts every episode, never merges unlike ones.
"""
from __future__ import annotations

import torch

_MIX = torch.randint(1, 1 << 62, (4096,), generator=torch.Generator().manual_seed(12345)) | 1  # odd multipliers


def _hash_rows(x: torch.Tensor) -> torch.Tensor:
    """(rows,) int64 of each row's float32 bits (rows, width): equal rows, equal hashes."""
    bits = x.reshape(len(x), -1).contiguous().view(torch.int32).to(torch.int64)
    width = bits.shape[1]
    mix = _MIX[:width] if width <= len(_MIX) else _MIX.repeat(width // len(_MIX) + 1)[:width]
    return (bits * mix).sum(dim=1)  # wraps around in int64: a hash, not a number


class Alike:
    """Groups of E episodes: `member[e]` is episode e's group, `rep[g]` an episode of group g, `parent[g]` the
    group it continued at the previous step (None: the same groups). Groups are made from one int64 key per
    episode that includes the episode's previous group. Once more than 3/4 of the episodes are apart (an
    untrained policy's rollouts after one move), each is its own group from then on, the episodes in order
    (None for rep and every index: the identity): a few alike episodes computed twice cost less than
    regrouping every step. This is the grouping of an agent process (`advance`: its pose and inbox) and of
    the trainer (learner/branches.py: every agent's pose)."""

    def __init__(self, key: torch.Tensor):
        self.episodes, self.parted, self.device = len(key), False, key.device
        self._group(key, None)

    def _group(self, key: torch.Tensor, old: torch.Tensor | None) -> None:
        """Regroup by `key` (exact: equal keys, alike episodes); `old` the groups before (None: the first)."""
        distinct, member = torch.unique(key, return_inverse=True)
        count, device = len(distinct), self.device
        if count * 4 > self.episodes * 3:
            self._part(old)
            return
        parent = None if old is None else torch.empty(count, dtype=torch.long, device=device).scatter_(0, member, old)
        self.parent = None if parent is None or torch.equal(parent, torch.arange(count, device=device)) else parent
        self.member, self.count = member, count
        self.rep = torch.empty(count, dtype=torch.long, device=device).scatter_(0, member, torch.arange(self.episodes, device=device))

    def _part(self, old: torch.Tensor | None) -> None:
        self.parted, self.parent = True, old
        self.member, self.count, self.rep = torch.arange(self.episodes, device=self.device), self.episodes, None

    def regroup(self, key: torch.Tensor) -> None:
        """Regroup at a new step by an exact key that includes each episode's current group."""
        if self.parted:
            self.parent = None
            return
        self._group(key, self.member)

    def advance(self, position: torch.Tensor, inbox: torch.Tensor | None) -> None:
        """An agent process's regrouping at a new step: position (G,) its pose index now, inbox (G, K, n_m) the
        messages it reads at this step (None without messages)."""
        if self.parted:
            self.parent = None
            return
        old = self.member
        key = old * (int(position.max()) + 1) + position
        if inbox is not None:
            key = key * 0x1E3779B97F4A7C15 + _hash_rows(inbox)  # int64 arithmetic wraps: a combined hash
        distinct, member = torch.unique(key, return_inverse=True)
        rep = torch.empty(len(distinct), dtype=torch.long, device=self.device).scatter_(
            0, member, torch.arange(self.episodes, device=self.device))
        first = rep[member]
        same = torch.equal(old[first], old) and torch.equal(position[first], position)
        if same and inbox is not None:
            same = torch.equal(inbox[first], inbox)
        if not same:  # a hash collision: part everyone rather than merge unlike episodes
            self._part(old)
            return
        self._group(key, old)

    def groups_of(self, x: torch.Tensor) -> torch.Tensor:
        """Rows of an episode tensor (G, ...) for the groups (count, ...)."""
        return x if self.rep is None else x.index_select(0, self.rep)

    def episodes_of(self, x: torch.Tensor) -> torch.Tensor:
        """Rows of a group tensor (count, ...) for the episodes (G, ...)."""
        return x if self.parted else x.index_select(0, self.member)

    def continued(self, x: torch.Tensor) -> torch.Tensor:
        """The previous step's group rows (count', ...) handed to this step's groups (count, ...)."""
        return x if self.parent is None else x.index_select(0, self.parent)
