"""Perception of sampled rollouts whose perception trains (stage 2 with --policy-trains all), once
per distinct (image, pose) of the whole episode batch, with one batched backward.

The policy's sampled moves make the episodes run step by step, so each step's windows are known
only then. learner.rollout.perceive_rows perceives the distinct windows of one step (about 85% of
the rows at f=4, T=7, N_r=4 with an untrained policy), each step with its own autograd graph;
across all steps only about 47% of the rows are distinct. LazyPercepts perceives a window the
first time any step meets it, without autograd, into a table, and gives each step its rows
through a gather whose backward adds into one gradient table. The table itself is the output of
one autograd node (_Table) that every step's gather hangs from, so autograd runs its backward once,
after all of them: it perceives the table's windows again, in one batch with autograd, and
backpropagates the summed gradient through that (as activation checkpointing does).

Values and gradients are perceive_rows' (tests/test_sampled.py compares the rollouts' losses and
gradients with the per-step path's).
"""
from __future__ import annotations

import torch

from agents import step as agent_step
from agents import world
from agents.net import PERCEPTION_MODULES, AgentNet

PERCEIVING = ("features", "pose")  # with the cells' percept weights and biases: what agents/step.perceive uses


class _Table(torch.autograd.Function):
    """A (1,) anchor standing for the percept table; its backward is the table's batched backward."""

    @staticmethod
    def forward(ctx, table, *params):
        ctx.table = table
        return params[0].new_zeros(1)

    @staticmethod
    def backward(ctx, _):
        grads = ctx.table.backward()
        ctx.table = None
        return (None, *grads)


class _Rows(torch.autograd.Function):
    """Rows `slot` of the percept table; backward adds their gradient into the table's."""

    @staticmethod
    def forward(ctx, anchor, table, slot):
        ctx.table = table
        ctx.save_for_backward(slot)
        return table.values.index_select(0, slot)

    @staticmethod
    def backward(ctx, grad):
        (slot,) = ctx.saved_tensors
        ctx.table.accumulate(slot, grad)
        return grad.new_zeros(1), None, None


class LazyPercepts:
    """agents/step.perceive for a step's rows (image_index, pose), (rows, 8n), from a table filled
    as windows are first seen; differentiable in the perception weights (see the module doc)."""

    def __init__(self, net: AgentNet, images: torch.Tensor, window: int, capacity: int):
        self.net, self.images, self.window = net, images, window
        B, _, self.H, self.W = images.shape
        device = images.device
        self.slot = torch.full((B * self.H * self.W,), -1, dtype=torch.long, device=device)
        self.values = torch.empty(capacity, 8 * net.cfg.hidden, device=device)
        self.size, self.keys, self.grad = 0, [], None
        cells = [p for cell in (net.belief, net.decision) for p in (cell.percept_weight, cell.bias)]
        self.params = [p for p in net.parameters_of(PERCEIVING) + cells if p.requires_grad]
        self.anchor = _Table.apply(self, *self.params)

    def perceive(self, keys: torch.Tensor) -> torch.Tensor:
        H, W, f = self.H, self.W, self.window
        image, flat = keys // (H * W), keys % (H * W)
        pose = torch.stack([flat // W, flat % W], dim=1)
        obs = world.observe(self.images, image, pose, f)
        return agent_step.perceive(self.net, obs, world.normalise_pose(pose, H, W, f), True, True)

    def __call__(self, image_index: torch.Tensor, pose: torch.Tensor) -> torch.Tensor:
        key = (image_index * self.H + pose[:, 0]) * self.W + pose[:, 1]
        slot = self.slot[key]
        new = slot < 0
        if new.any():
            fresh = torch.unique(key[new])
            rows = slice(self.size, self.size + len(fresh))
            with torch.no_grad():
                self.values[rows] = self.perceive(fresh)
            self.slot[fresh] = torch.arange(rows.start, rows.stop, device=key.device)
            self.keys.append(fresh)
            self.size = rows.stop
            slot = self.slot[key]
        return _Rows.apply(self.anchor, self, slot)

    def accumulate(self, slot: torch.Tensor, grad: torch.Tensor) -> None:
        if self.grad is None:
            self.grad = grad.new_zeros(self.size, grad.shape[1])
        self.grad.index_add_(0, slot, grad)

    def backward(self) -> tuple[torch.Tensor | None, ...]:
        if self.grad is None or not self.params:
            return (None,) * len(self.params)
        with torch.enable_grad():
            values = self.perceive(torch.cat(self.keys))
            return torch.autograd.grad(values, self.params, self.grad, allow_unused=True)


def applies(net: AgentNet, policy: str, trains: bool) -> bool:
    """Whether rollout() perceives this way: moves drawn step by step, and a gradient reaching perception."""
    return policy in ("sample", "greedy") and trains and torch.is_grad_enabled() and any(
        p.requires_grad for p in net.parameters_of(PERCEPTION_MODULES))
