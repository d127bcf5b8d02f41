"""Stage 2 with --policy-trains all: sampled rollouts where every module trains, in one pass with
autograd, its perception once per distinct (image, pose) of the whole batch with one batched
backward (LazyPercepts). The policy's sampled moves make the episodes run step by step, so each step's windows are known
only then. agents/perception.perceive_rows perceives the distinct windows of one step (about 85% of
the rows at f=4, T=7, N_r=4 with an untrained policy), each step with its own autograd graph;
across all steps only about 47% of the rows are distinct. LazyPercepts perceives a window the
first time any step meets it, without autograd, into a table, and gives each step its rows
through a gather whose backward adds into one gradient table. The table itself is the output of
one autograd node (_Table) that every step's gather hangs from, so autograd runs its backward once,
after all of them: it perceives the table's windows again, in one batch with autograd, and
backpropagates the summed gradient through that (as activation checkpointing does).

rollout() gives learner.rollout.rollout(policy="sample")'s episodes, log p and q, and the same
loss and gradients (tests/test_sampled.py compares them with the per-step path's).
"""
from __future__ import annotations

import torch

from agents import step as agent_step
from agents import world
from agents.config import WorldConfig
from agents.net import AgentNet
from agents.perception import WindowSlots, gather_rows
from learner.branches import Branches
from learner.sampled import mixer

PERCEIVING = ("features", "pose")  # with the cells' percept weights and biases: what agents/step.perceive uses


class _Table(torch.autograd.Function):
    """A (1,) anchor standing for the percept table; its backward is the table's batched backward."""

    @staticmethod
    def forward(ctx, table, *params):
        ctx.table = table
        return params[0].new_zeros(1)

    @staticmethod
    def backward(ctx, _):
        return (None, *ctx.table.backward())


class _Rows(torch.autograd.Function):
    """Rows `slot` of the percept table, as (belief part, decision part); backward adds their
    gradient into the table's."""

    @staticmethod
    def forward(ctx, anchor, table, slot):
        ctx.table = table
        ctx.save_for_backward(slot)
        four = table.values.shape[1] // 2
        return table.values[:, :four].index_select(0, slot), table.values[:, four:].index_select(0, slot)

    @staticmethod
    def backward(ctx, d_belief, d_decision):
        (slot,) = ctx.saved_tensors
        ctx.table.accumulate(slot, d_belief, d_decision)
        return d_belief.new_zeros(1), None, None


class LazyPercepts(WindowSlots):
    """agents/step.perceive for a step's rows (image_index, pose) as its belief and decision parts,
    (rows, 4n) each, from a table filled as windows are first seen (WindowSlots: by any step, any rollout
    of the image, or any image where the window is blank); differentiable in the perception weights (see
    the module doc)."""

    def __init__(self, net: AgentNet, images: torch.Tensor, window: int, capacity: int):
        super().__init__(images, window)
        self.net = net
        self.values = torch.empty(capacity, 8 * net.cfg.hidden, device=images.device)
        self.keys, self.grad = [], None
        cells = [p for cell in (net.belief, net.decision) for p in (cell.percept_weight, cell.bias)]
        self.params = [p for p in net.parameters_of(PERCEIVING) + cells if p.requires_grad]
        self.anchor = _Table.apply(self, *self.params)

    def perceive(self, keys: torch.Tensor) -> torch.Tensor:
        obs, position = self.observe(keys)
        pose = world.normalise_pose(self.pose(position), self.height, self.width, self.window)
        return agent_step.perceive(self.net, obs, pose, True, True)

    def __call__(self, image_index: torch.Tensor, pose: torch.Tensor) -> tuple[torch.Tensor, torch.Tensor]:
        start = self.size
        slot, fresh = self.lookup(image_index * self.positions + self.position(pose))
        if fresh is not None:
            with torch.no_grad():
                self.values[start:self.size] = self.perceive(fresh)
            self.keys.append(fresh)
        return _Rows.apply(self.anchor, self, slot)

    def accumulate(self, slot: torch.Tensor, d_belief: torch.Tensor, d_decision: torch.Tensor) -> None:
        four = d_belief.shape[1]
        if self.grad is None:
            self.grad = d_belief.new_zeros(self.size, 2 * four)
        self.grad[:, :four].index_add_(0, slot, d_belief)
        self.grad[:, four:].index_add_(0, slot, d_decision)

    def backward(self) -> tuple[torch.Tensor | None, ...]:
        if self.grad is None or not self.params:
            return (None,) * len(self.params)
        grad, self.grad = self.grad, None  # a second backward (retain_graph) adds up its own gradient
        with torch.enable_grad():
            values = self.perceive(torch.cat(self.keys))
            return torch.autograd.grad(values, self.params, grad, allow_unused=True)


def applies(policy: str, trains: bool, record_messages: bool) -> bool:
    """Whether learner.rollout.rollout takes this path: moves sampled step by step and a gradient
    reaching perception (`trains`: agents/step.perception_trains, which asks for autograd too)."""
    return policy == "sample" and trains and not record_messages


def rollout(net: AgentNet, images: torch.Tensor, poses0: torch.Tensor, mix: torch.Tensor, cfg: WorldConfig,
            generator: torch.Generator | None = None, communicate: bool = True, noise: torch.Tensor | None = None,
            recorded: torch.Tensor | None = None):
    """learner.rollout.rollout(policy="sample") where perception trains: (q, log p (B, R), actions, poses);
    `recorded` moves (T−1, B, R, N) are taken instead of drawn (agents/step.sample_move). Episodes that have
    not parted are stepped once (learner/branches.py): a group's rows are gathered into its parts' when it
    splits and into its episodes' for their moves and predictions, so autograd adds up their gradients."""
    # long because: one step loop, as learner/rollout.py's _time_loop
    B, R, N, _ = poses0.shape
    T, f = cfg.horizon, cfg.window
    _, _, H, W = images.shape
    rows, E, n = B * R * N, B * R, net.cfg.hidden
    device = images.device
    image_index = torch.arange(B, device=device).repeat_interleave(R * N)
    pose = poses0.reshape(rows, 2)
    percepts, mixing = LazyPercepts(net, images, f, T * rows), mixer(mix)

    def position(p: torch.Tensor) -> torch.Tensor:
        return (p[:, 0] * W + p[:, 1]).view(E, N)

    groups = Branches(torch.arange(B, device=device).repeat_interleave(R), position(pose), H * W)
    h = c = hd = cd = torch.zeros(groups.rows, n, device=device)
    inbox = agent_step.zero_inbox(groups.count, N, net.cfg.message, device)
    log_prob, taken, seen = torch.zeros(rows, device=device), [], [pose]
    for t in range(T):
        last = t == T - 1
        if t > 0:
            groups.advance(position(pose))
            parents = groups.parent_rows()
            if parents is not None:  # split groups hand their state and inbox to their parts
                h, c, hd, cd = (gather_rows(x, parents) for x in (h, c, hd, cd))
                inbox = gather_rows(inbox.flatten(1), groups.parent).view(groups.count, N, -1)
        at = groups.rep_rows()
        pre_b, pre_d = percepts(image_index, pose) if at is None else percepts(image_index[at], pose[at])
        dbar = mixing(net, inbox)
        h, c = net.belief(pre_b, dbar, h, c)
        if last:
            break
        hd, cd = net.decision(pre_d, dbar, hd, cd)
        logits = net.policy(hd)
        if communicate:
            inbox = net.message(h).view(groups.count, N, -1)
        spread = groups.episode_rows()
        a, logp = agent_step.sample_move(logits if spread is None else gather_rows(logits, spread), t, generator, noise, recorded)
        log_prob = log_prob + logp
        pose = world.move(pose, a, cfg.move, H, W, f)
        seen.append(pose)
        taken.append(a)
    spread = groups.episode_rows()
    q = agent_step.predict(net, agent_step.AgentState(h, c, hd, cd))
    q = (q if spread is None else gather_rows(q, spread)).view(B, R, N, -1)
    percepts.anchor = None  # the gathers hold it; the table must not (a cycle through autograd's graph)
    actions = torch.stack(taken) if taken else torch.zeros(0, rows, dtype=torch.long, device=device)
    return q, log_prob.view(B, R, N).sum(2), actions.view(T - 1, B, R, N), torch.stack(seen).view(T, B, R, N, 2)
