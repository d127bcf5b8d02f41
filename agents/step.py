"""ONE batched agent step, shared by every driver (trainer, evaluator, agent process, replay).

Rows are ordered (group, local agent): a driver holding all N agents of B·R episodes uses
groups = B·R and local = N; an agent process holding one agent uses groups = B·R and local = 1.
Messages arrive as an inbox (groups, K, n_m) with a mixing matrix (local, K) whose row l holds
1/in-degree at the in-neighbours of local agent l, so d̄ = mix @ decoder(inbox) in both cases.

The step is split so that a driver can batch the part that depends only on the pose over time:
  perceive(net, obs, pose)                     -> percept  (b and λ on the gates; no recurrence)
  step(net, state, percept, inbox, mix)        -> state', message, logits
"""
from __future__ import annotations

from typing import NamedTuple

import torch
import torch.nn.functional as F

from agents import precision
from agents.net import PERCEPTION_MODULES, AgentNet
from bus.wire import POLICIES


class AgentState(NamedTuple):
    """LSTM states of the belief (h, c) and decision (hd, cd) cells, each (rows, n)."""

    h: torch.Tensor
    c: torch.Tensor
    hd: torch.Tensor
    cd: torch.Tensor


class StepOut(NamedTuple):
    state: AgentState
    message: torch.Tensor | None  # (rows, n_m): the message this agent sends at the next step
    logits: torch.Tensor | None  # (rows, actions), None when the decision cell was skipped


def initial_state(rows: int, hidden: int, device: torch.device | str = "cpu") -> AgentState:
    z = torch.zeros(rows, hidden, device=device)
    return AgentState(z, z, z, z)


def zero_inbox(groups: int, senders: int, message: int, device: torch.device | str = "cpu") -> torch.Tensor:
    """m(0) = 0: the inbox of step 0, so step 0 waits for nobody."""
    return torch.zeros(groups, senders, message, device=device)


def perception_trains(net: AgentNet) -> bool:
    """Whether a gradient can reach a module before the decision cell now: stage 1, or stage 2 with
    --policy-trains all. When none can (the paper's stage 2), the belief chain — belief LSTM,
    messages, decoder, prediction — needs no backward pass: its values are constants to the
    decision cell and the policy, so step() and perceive() keep it off the autograd graph."""
    return torch.is_grad_enabled() and any(p.requires_grad for p in net.parameters_of(PERCEPTION_MODULES))


def perceive(net: AgentNet, obs: torch.Tensor, pose: torch.Tensor, decide: bool = True,
             trains: bool | None = None) -> torch.Tensor:
    """The pose-only part of a step: b and λ, already projected onto the LSTM gates.

    obs (rows, C, f, f), normalised pose (rows, 2) -> (rows, 4n), or (rows, 8n) with the decision
    cell's gates too. Only this part depends on the observation, so a driver that knows the poses
    in advance (random walks, replay) computes it for all T steps in one batch. `trains` is
    perception_trains(net) when the caller knows it (a scan of the parameters: a driver's time
    loop asks once, not twice per step). Under --precision bfloat16 the rows are padded to a bucket
    (agents/precision.py) and the padding cut off again.
    """
    rows, pad = len(obs), precision.padding(len(obs), obs.device)
    if pad:
        obs = torch.cat([obs, obs.new_zeros(pad, *obs.shape[1:])])
        pose = torch.cat([pose, pose.new_zeros(pad, 2)])
        return _perceive(net, obs, pose, decide, trains)[:rows]
    return _perceive(net, obs, pose, decide, trains)


def _perceive(net: AgentNet, obs: torch.Tensor, pose: torch.Tensor, decide: bool, trains: bool | None) -> torch.Tensor:
    b_lam = torch.cat([net.features(obs), net.pose(pose)], dim=1)
    if not decide:
        return F.linear(b_lam, net.belief.percept_weight, net.belief.bias)
    trains = perception_trains(net) if trains is None else trains
    if torch.is_grad_enabled() and not trains:  # only the decision half can carry a gradient
        with torch.no_grad():
            belief = F.linear(b_lam, net.belief.percept_weight, net.belief.bias)
        return torch.cat([belief, F.linear(b_lam, net.decision.percept_weight, net.decision.bias)], dim=1)
    cells = (net.belief, net.decision)
    weight = torch.cat([cell.percept_weight for cell in cells], dim=0)
    bias = torch.cat([cell.bias for cell in cells], dim=0)
    return F.linear(b_lam, weight, bias)


def mix_messages(net: AgentNet, inbox: torch.Tensor, mix: torch.Tensor) -> torch.Tensor:
    """d̄ for every (group, local agent) row: decode each inbox message, average over in-neighbours."""
    decoded = net.decoder(inbox)  # (G, K, n)
    G, K, n = decoded.shape
    # one (L, K) @ (K, G·n) matmul: a broadcast (L, K) @ (G, K, n) runs G tiny bmm's, 2x slower
    with precision.float32(decoded.device):  # K = 2..N: bfloat16 would only add a cast
        mixed = mix @ decoded.permute(1, 0, 2).reshape(K, G * n)  # (L, G·n)
    return mixed.view(-1, G, n).permute(1, 0, 2).reshape(-1, n)


def step(
    net: AgentNet,
    state: AgentState,
    percept: torch.Tensor,
    inbox: torch.Tensor,
    mix: torch.Tensor,
    decide: bool = True,
    send: bool = True,
    trains: bool | None = None,
) -> StepOut:
    """Advance every row by one step. `decide=False` skips the decision cell (random walks);
    `send=False` skips the message (the last step's message has no reader) and returns None;
    `trains` as in perceive()."""
    four_n = 4 * net.cfg.hidden
    belief_percept = percept[:, :four_n]
    if not (perception_trains(net) if trains is None else trains):  # the belief chain: constants to what trains
        belief_percept = belief_percept.detach()
    dbar = mix_messages(net, inbox, mix)
    h, c = net.belief(belief_percept, dbar, state.h, state.c)
    if decide:
        hd, cd = net.decision(percept[:, four_n:], dbar, state.hd, state.cd)
        logits = net.policy(hd)
    else:
        hd, cd, logits = state.hd, state.cd, None
    return StepOut(AgentState(h, c, hd, cd), net.message(h) if send else None, logits)


CHOICES = tuple(p for p in POLICIES if p != "uniform") + ("replay",)  # a random walk draws no action from π


def choose(logits: torch.Tensor, how: str, generator: torch.Generator | None = None,
           recorded: torch.Tensor | None = None, noise: torch.Tensor | None = None) -> tuple[torch.Tensor, torch.Tensor]:
    """(action, log π(action)) per row from the policy's logits (rows, actions): drawn from π
    ("sample"), its argmax ("greedy") or the `recorded` one ("replay", the learner's). The action
    never carries a gradient; log π does, for the policy-gradient term. With `noise` (rows,) of
    uniforms in [0, 1), "sample" inverts π's CDF instead of drawing: a caller that drew the noise
    for a whole batch can hand any slice of it to any process (data-parallel training)."""
    logp_all = torch.log_softmax(logits, dim=1)
    if how == "sample" and noise is not None:
        cdf = logp_all.detach().exp().cumsum(dim=1)
        a = (cdf < noise[:, None]).sum(dim=1).clamp_max(logits.shape[1] - 1)
    elif how == "sample":
        a = torch.multinomial(logp_all.detach().exp(), 1, generator=generator).squeeze(1)
    elif how == "greedy":
        a = logp_all.detach().argmax(dim=1)
    elif how == "replay" and recorded is not None:
        a = recorded
    else:
        raise ValueError(f"choose: {how!r} (with recorded={'given' if recorded is not None else 'None'}); one of {CHOICES}")
    return a, logp_all.gather(1, a[:, None]).squeeze(1)


def sample_move(logits: torch.Tensor, t: int, generator: torch.Generator | None, noise: torch.Tensor | None,
                recorded: torch.Tensor | None) -> tuple[torch.Tensor, torch.Tensor]:
    """choose(logits, "sample") at step t of a batch (rows flattened): drawn by `noise[t]` (or the
    generator), or, given the `recorded` moves (T−1, ...), step t's recorded one, with the very
    operations of the draw: the swarm's learner replays a sampled batch as the trainer computed it."""
    rows = logits.shape[0]
    if recorded is not None:
        return choose(logits, "replay", None, recorded[t].reshape(rows))
    return choose(logits, "sample", generator, None, noise[t].reshape(rows) if noise is not None else None)


def uniform_moves(steps: int, rows: tuple[int, ...], actions: int, generator: torch.Generator | None,
                  device: torch.device | str = "cpu") -> torch.Tensor:
    """A random walk's moves (steps, *rows), uniform over the actions: the one draw that the trainer
    (rows = (B, R, N)) and an agent process (rows = (G,)) both make."""
    return torch.randint(0, actions, (max(steps, 0), *rows), generator=generator, device=device)


def predict(net: AgentNet, state: AgentState) -> torch.Tensor:
    """q_i = predict(c_i(T)): each agent's class scores (rows, M), before consensus."""
    return net.predict(state.c)
