"""Perception once per distinct window: a percept depends only on the window's pixels and the pose.

Every driver that perceives many rows at once calls perceive_rows: the trainer over all T steps of
a random walk or replay, the evaluator and the sampled path step by step. Rows that share (image,
pose), and uniform windows (MNIST's blank border) that share content and pose across images, are
perceived once and gathered back; tests/test_step.py checks the values and gradients against
perceiving every row. Drivers that learn the poses step by step keep a batch's percepts by (image,
pose) over its steps instead (WindowSlots): an agent process (SeenPercepts, agents/episode.py) and
the trainer's stage 2 (learner/sampled.Percepts, learner/sampled_all.LazyPercepts). Those tables share
blank windows across images through one map made per batch (blank_keys), since the uniform-window
grouping perceive_rows runs on all its rows at once would cost each step more than it saves.
"""
from __future__ import annotations

import torch

from agents import step as agent_step
from agents import world
from agents.net import AgentNet


def perceive_rows(
    net: AgentNet, images: torch.Tensor, image_index: torch.Tensor, poses: torch.Tensor, window: int, decide: bool,
    trains: bool | None = None, uniform: bool = True,
) -> torch.Tensor:
    """agents/step.perceive for every row, computed once per distinct (window content, pose).

    A percept depends only on the window's pixels and the pose, so rows that share both share it.
    Rollouts of one image revisit the same windows (all start at the same poses, and random walks
    cross): at f=4, T=7, N_r=4 only 47% of the rows are distinct (image, pose) pairs, at N_r=30
    only 14%. Uniform windows (every pixel equal: MNIST's blank border) look alike across images
    too: they are 37% of those distinct pairs on MNIST at f=4, T=7, N_r=4 (`uniform_windows`).
    The feature CNN and the gate projection run on the distinct rows and are gathered back.
    """
    _, _, H, W = images.shape
    key = (image_index * H + poses[:, 0]) * W + poses[:, 1]
    distinct, inverse = torch.unique(key, return_inverse=True)
    if len(distinct) == len(key):  # no two rows share (image, pose): the rows as they are, no gather
        d_pose, obs, inverse = poses, world.observe(images, image_index, poses, window), None
    else:
        d_image, d_flat = distinct // (H * W), distinct % (H * W)
        d_pose = torch.stack([d_flat // W, d_flat % W], dim=1)
        obs = world.observe(images, d_image, d_pose, window)
    alike = uniform_windows(obs, d_pose) if uniform else None
    if alike is not None:  # one row per distinct (uniform content, pose); `rep` is its first row
        groups, regroup = alike
        rep = torch.zeros(groups, dtype=torch.long, device=obs.device).scatter_reduce(
            0, regroup, torch.arange(len(regroup), device=obs.device), "amin", include_self=False)
        obs, d_pose, inverse = obs[rep], d_pose[rep], regroup if inverse is None else regroup[inverse]
    percept = agent_step.perceive(net, obs, world.normalise_pose(d_pose, H, W, window), decide, trains)
    return percept if inverse is None else gather_rows(percept, inverse)


def perceive_each(
    net: AgentNet, images: torch.Tensor, image_index: torch.Tensor, poses: torch.Tensor, window: int, decide: bool,
    trains: bool | None = None,
) -> torch.Tensor:
    """agents/step.perceive on every row as it is: for rows that cannot repeat (one rollout per image), where
    finding the distinct ones costs more than it saves."""
    _, _, H, W = images.shape
    obs = world.observe(images, image_index, poses, window)
    return agent_step.perceive(net, obs, world.normalise_pose(poses, H, W, window), decide, trains)


class WindowSlots:
    """Where each distinct (image, pose) of an episode batch sits in a table of its percepts, over all of
    the batch's steps: a window seen at an earlier step, by any rollout of its image, is looked up.

    Poses are kept as position indices y·W' + x (W' = W − f + 1) and rows as keys image·P + position
    (P positions per image); `windows` views every f×f window of every image, so cutting out the new
    ones is one lookup. Blank windows share one slot per position across the batch's images
    (blank_keys: on MNIST at f=4 about 27% fewer windows to perceive at stage 2's start). Subclasses
    fill the table: learner/sampled.Percepts ([b, λ] and both cells' projections, for the trainer's
    decision chain), learner/sampled_all.LazyPercepts (the same, differentiable) and SeenPercepts (an
    agent's step percepts).
    """

    def __init__(self, images: torch.Tensor, window: int):
        B, _, H, W = images.shape
        f = window
        self.height, self.width, self.window = H, W, f
        self.wide = W - f + 1
        self.positions = (H - f + 1) * self.wide
        # every f×f window of every image as a view (B, H', W', C, f, f): what world.observe cuts out
        self.windows = images.unfold(2, f, 1).unfold(3, f, 1).permute(0, 2, 3, 1, 4, 5)
        self.slot = torch.full((B * self.positions,), -1, dtype=torch.long, device=images.device)
        self.size = 0
        self.alias = blank_keys(images, f)  # the key each key's percept is kept under, or None: every key its own

    def position(self, pose: torch.Tensor) -> torch.Tensor:
        return pose[:, 0] * self.wide + pose[:, 1]

    def pose(self, position: torch.Tensor) -> torch.Tensor:
        return torch.stack([position // self.wide, position % self.wide], dim=-1)

    def lookup(self, key: torch.Tensor) -> tuple[torch.Tensor, torch.Tensor | None]:
        """(the table slot of every key, the keys seen for the first time, sorted, or None): the new keys get
        the slots size, size + 1, … in that order, which the caller fills (a blank window's key may stand for
        other images' blank windows at its position)."""
        if self.alias is not None:
            key = self.alias[key]
        slot = self.slot[key]
        new = slot < 0
        if not new.any():
            return slot, None
        fresh = torch.unique(key[new])
        self.slot[fresh] = torch.arange(self.size, self.size + len(fresh), device=key.device)
        self.size += len(fresh)
        return self.slot[key], fresh

    def observe(self, fresh: torch.Tensor) -> tuple[torch.Tensor, torch.Tensor]:
        """(windows (rows, C, f, f), positions) of keys."""
        image, position = fresh // self.positions, fresh % self.positions
        return self.windows[image, position // self.wide, position % self.wide], position


class SeenPercepts(WindowSlots):
    """An agent's step percepts (agents/step.perceive of its rows) for one episode batch, each distinct
    (image, pose) perceived once over all the batch's steps, not once per step.

    A percept depends only on the window and the pose, and the rows of a step's new windows are computed
    by the very function every driver calls; so the values are those of perceiving every row (up to how the
    matmul groups its rows: tests/test_step.py). The rollouts of an image start at the same poses and
    walks cross: at f=4, T=7, N_r=4 an untrained policy's rows are 47% distinct over the batch, 85% per step.
    """

    def __init__(self, net: AgentNet, images: torch.Tensor, window: int, capacity: int, decide: bool):
        super().__init__(images, window)
        self.net, self.decide = net, decide
        # capacity: the batch's rows over its steps, the most distinct windows it can hold
        self.table = torch.empty(capacity, (8 if decide else 4) * net.cfg.hidden, device=images.device)

    def __call__(self, image_index: torch.Tensor, pose: torch.Tensor) -> torch.Tensor:
        """The percepts (rows, 8n; 4n without the decision cell) of the rows at (image_index, pose)."""
        start = self.size
        slot, fresh = self.lookup(image_index * self.positions + self.position(pose))
        if fresh is not None:
            obs, position = self.observe(fresh)
            npose = world.normalise_pose(self.pose(position), self.height, self.width, self.window)
            self.table[start:self.size] = agent_step.perceive(self.net, obs, npose, self.decide)
        return self.table.index_select(0, slot)


class _GatherRows(torch.autograd.Function):
    """src.index_select(0, index) whose backward is one index_add_: index_select's own backward
    expands the index to the gradient's shape and scatters (1.3 ms against 0.4 ms for 1,792 × 256)."""

    @staticmethod
    def forward(ctx, src: torch.Tensor, index: torch.Tensor) -> torch.Tensor:
        ctx.save_for_backward(index)
        ctx.rows = src.shape[0]
        return src.index_select(0, index)

    @staticmethod
    def backward(ctx, grad: torch.Tensor):
        (index,) = ctx.saved_tensors
        return grad.new_zeros((ctx.rows, *grad.shape[1:])).index_add_(0, index, grad), None


def gather_rows(src: torch.Tensor, index: torch.Tensor) -> torch.Tensor:
    """Rows `index` of `src`, differentiable in src (see _GatherRows)."""
    if torch.is_grad_enabled() and src.requires_grad:
        return _GatherRows.apply(src, index)
    return src.index_select(0, index)


def blank_keys(images: torch.Tensor, window: int) -> torch.Tensor | None:
    """For every key image·P + position of a batch (P positions per image), the key under which its percept
    is kept: a window whose every pixel is the background (the first image's top-left pixel, all channels;
    MNIST's blank) takes the key of the first image that is blank there too, every other window keeps its
    own. Equal pixels at an equal pose give an equal percept, so the values do not change, only how often
    they are computed. None when no two windows share a key.

    Only the background value is shared: grouping every uniform value as perceive_rows does costs a sort
    over the batch's windows (1.7 ms for 32 MNIST images against 0.14 ms for this map, one thread)."""
    B, _, H, W = images.shape
    f = window
    if B < 2:
        return None
    background = (images == images[:1, :, :1, :1]).all(dim=1)  # (B, H, W)
    rows = background[:, :, : W - f + 1].clone()  # a pixel and the f − 1 to its right are background
    for k in range(1, f):
        rows &= background[:, :, k : W - f + 1 + k]
    blank = rows[:, : H - f + 1].clone()  # ... and so are the f − 1 rows below: the f×f window
    for k in range(1, f):
        blank &= rows[:, k : H - f + 1 + k]
    blank = blank.reshape(B, -1)
    shared = blank.sum(0) > 1
    if not shared.any():
        return None
    P = blank.shape[1]
    first = (blank.cumsum(0) == 0).sum(0)  # the first image blank at each position (a cumsum: 4x cheaper than argmax)
    keys = torch.arange(B * P, device=images.device).view(B, P)
    return torch.where(blank, first * P + keys[0], keys).view(-1)


def uniform_windows(obs: torch.Tensor, pose: torch.Tensor) -> tuple[int, torch.Tensor] | None:
    """Rows of `obs` (rows, C, f, f) grouped so that uniform windows (each channel one value) with
    the same values and pose share a group and every other row is its own: (groups, group of each
    row), or None when no two rows merge. Rows with equal windows and poses have equal percepts."""
    rows, channels = obs.shape[:2]
    flat = obs.reshape(rows, channels, -1)
    uniform = (flat == flat[:, :, :1]).all(dim=2).all(dim=1)
    u_rows = uniform.nonzero().squeeze(1)
    if len(u_rows) < 2:
        return None
    if channels == 1 and flat.dtype == torch.float32 and int(pose.max()) < 1 << 16:
        # one int64 key per row, (the value's bits, y, x): a 1-D unique, 5x cheaper than unique(dim=0) at 400 rows
        # (61 against 312 µs, one thread), alike at 40;
        # equal bits are equal values, and the rare equal values with other bits (±0) merely stay apart
        bits = flat[u_rows, 0, 0].view(torch.int32).to(torch.int64) & 0xFFFFFFFF
        yx = pose[u_rows]
        kinds, u_group = torch.unique((bits << 32) | (yx[:, 0] << 16) | yx[:, 1], return_inverse=True)
    else:
        signature = torch.cat([flat[u_rows, :, 0], pose[u_rows].to(flat.dtype)], dim=1)  # exact: poses < 2^24
        kinds, u_group = torch.unique(signature, dim=0, return_inverse=True)
    if len(kinds) == len(u_rows):
        return None
    group = torch.arange(rows, device=obs.device)
    group[u_rows] = rows + u_group
    ids, regroup = torch.unique(group, return_inverse=True)
    return len(ids), regroup
