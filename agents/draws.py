"""An episode batch's random draws, per agent: one definition for the agent process and the trainer.

Agent i of the batch at schedule slot s draws from its own generator, seeded by (run seed, s, i)
(agents/seeds.agent_seed): the random walk's moves, or the uniforms whose inversion of π's CDF
samples the policy (agents/step.choose). An agent process (agents/episode.py) draws its (T−1, G)
block; the vectorized trainer (learner/train.py) draws all N blocks and stacks them, so that
`maic swarm --train` makes the very moves `maic train` makes on the same batch, and a batch run again
after a fault draws them again (tests/test_swarm.py, tests/test_train.py).
"""
from __future__ import annotations

import torch

from agents import step as agent_step
from agents.seeds import agent_seed


def agent_draws(policy: str, seed: int, slot: int, agent: int, steps: int, rows: int, actions: int) -> torch.Tensor | None:
    """Agent `agent`'s draws for `rows` episodes and `steps` moves: (steps, rows) long moves for "uniform",
    (steps, rows) uniforms in [0, 1) for "sample", None for the policies that draw nothing."""
    if policy not in ("uniform", "sample"):
        return None
    gen = torch.Generator().manual_seed(agent_seed(seed, slot, agent))
    steps = max(steps, 0)
    if policy == "uniform":
        return agent_step.uniform_moves(steps, (rows,), actions, gen)
    return torch.rand((steps, rows), generator=gen)


def batch_draws(policy: str, seed: int, slot: int, agents: int, steps: int, images: int, rollouts: int, actions: int,
                device: torch.device | str = "cpu") -> torch.Tensor | None:
    """The whole batch's draws (steps, B, R, N), agent i's block in [..., i] laid out as its rows are
    (episode b·R + r); drawn on the CPU, so every device trains on the same moves."""
    if policy not in ("uniform", "sample"):
        return None
    blocks = [agent_draws(policy, seed, slot, i, steps, images * rollouts, actions) for i in range(agents)]
    return torch.stack(blocks, dim=-1).view(max(steps, 0), images, rollouts, agents).to(device)
