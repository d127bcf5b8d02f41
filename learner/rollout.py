"""Batched episodes over (images × rollouts × agents), calling agents/step.py once per time step.

Rows are ordered (image, rollout, agent), so a (B·R·N, …) tensor views as (B, R, N, …) for free.
Agents observe T windows and make T−1 moves (the move after the last observation could not
change the prediction, so it is neither taken nor counted in log p).

Policies:
  uniform   random walk, actions uniform (stage 1); poses are known up front, so the feature CNN
            runs once over all T steps and the decision cell is skipped
  sample    actions drawn from π (stage 2 training, sampled evaluation)
  greedy    argmax π (evaluation)
  replay    recorded actions (the learner's replay): poses known up front, log p of those actions
"""
from __future__ import annotations

from typing import NamedTuple

import torch

from agents import step as agent_step
from agents import world
from agents.config import WorldConfig
from agents.net import AgentNet
from agents.perception import perceive_rows
from bus import wire
from learner import sampled
from learner import sampled_all

POLICIES = wire.POLICIES + ("replay",)  # the behaviour policies, and the learner's replay of recorded moves


class Rollout(NamedTuple):
    q: torch.Tensor  # (B, R, N, M) each agent's prediction
    q_bar: torch.Tensor  # (B, R, M) the exact average of the q_i
    log_prob: torch.Tensor  # (B, R) Σ over agents and moves of log π(a); zeros for uniform
    actions: torch.Tensor  # (T−1, B, R, N) long
    poses: torch.Tensor  # (T, B, R, N, 2) long: the pose of every observation
    messages: torch.Tensor | None  # (T, B, R, N, n_m) messages sent after each step, when recorded


def uniform_actions(horizon: int, images: int, rollouts: int, agents: int, actions: int,
                    generator: torch.Generator | None, device: torch.device | str) -> torch.Tensor:
    """A random walk's moves (T−1, B, R, N), drawn as rollout(policy="uniform") draws them: a
    figure or a baseline that redraws them with the same generator sees the same walks."""
    return agent_step.uniform_moves(horizon - 1, (images, rollouts, agents), actions, generator, device)


def trajectory_poses(poses0: torch.Tensor, actions: torch.Tensor, cfg: WorldConfig, height: int, width: int) -> torch.Tensor:
    """All T poses (T, rows, 2) from initial poses (rows, 2) and actions (T−1, rows)."""
    poses = [poses0]
    for a in actions:
        poses.append(world.move(poses[-1], a, cfg.move, height, width, cfg.window))
    return torch.stack(poses)


def _shared_first_step(net, state, percept, inbox, mix, B, R, N, decide, send, trains) -> agent_step.StepOut:
    """Step 0 of rollouts that start from the same poses: identical for all R rollouts of an image
    (same window, zero state, zero inbox), so it is computed once per image and expanded; the
    expansion's backward sums the R rollouts' gradients, as the R separate copies would."""

    def first(x: torch.Tensor) -> torch.Tensor:
        return x.view(B, R, N, *x.shape[1:])[:, 0].reshape(B * N, *x.shape[1:])

    def expand(x: torch.Tensor | None) -> torch.Tensor | None:
        if x is None:
            return None
        return x.view(B, 1, N, *x.shape[1:]).expand(B, R, N, *x.shape[1:]).reshape(B * R * N, *x.shape[1:])

    small = agent_step.step(net, agent_step.AgentState(*map(first, state)), first(percept), inbox[::R], mix,
                            decide=decide, send=send, trains=trains)
    return agent_step.StepOut(agent_step.AgentState(*map(expand, small.state)), expand(small.message), expand(small.logits))


def _time_loop(net: AgentNet, percept_at, act, state: agent_step.AgentState, mix: torch.Tensor, T: int, B: int, R: int,
               N: int, shared_first: bool, decide: bool, communicate: bool, record_messages: bool, trains: bool):
    """The T steps of B·R episodes, in the order agents/episode.py runs them in an agent process:
    percept_at(t) is step t's percept, act(t, logits) makes step t's move and returns (action, log π
    of it or None). Every policy runs this one loop; the known-pose ones may run it compiled."""
    G, n_m, device = B * R, net.cfg.message, state.h.device
    inbox = agent_step.zero_inbox(G, N, n_m, device)
    log_prob = torch.zeros(G * N, device=device)
    taken, sent = [], []
    for t in range(T):
        percept = percept_at(t)
        last = t == T - 1
        send = (communicate and not last) or record_messages
        if t == 0 and shared_first:
            out = _shared_first_step(net, state, percept, inbox, mix, B, R, N, decide and not last, send, trains)
        else:
            out = agent_step.step(net, state, percept, inbox, mix, decide=decide and not last, send=send, trains=trains)
        state = out.state
        if communicate and not last:
            inbox = out.message.view(G, N, n_m)
        if record_messages:
            sent.append(out.message.detach().view(B, R, N, n_m))
        if last:
            break
        a, logp = act(t, out.logits)
        if logp is not None:
            log_prob = log_prob + logp
        taken.append(a)
    return state, log_prob, taken, sent


def _known_walk(net: AgentNet, percepts: torch.Tensor, actions: torch.Tensor, state: agent_step.AgentState, mix: torch.Tensor,
                B: int, R: int, N: int, shared_first: bool, decide: bool, communicate: bool, record_messages: bool, trains: bool):
    """_time_loop over percepts (T, rows, ·) and moves (T−1, rows) known in advance (random walks,
    replay): no perception and no draw inside, so torch.compile can take the T steps as one graph."""

    def act(t: int, logits: torch.Tensor | None):
        if not decide:
            return actions[t], None
        return agent_step.choose(logits, "replay", recorded=actions[t])

    steps = percepts.unbind(0)  # one backward stack, not T zero-filled selects
    return _time_loop(net, lambda t: steps[t], act, state, mix, len(steps), B, R, N, shared_first, decide,
                      communicate, record_messages, trains)


def compile_options() -> dict[str, bool]:
    """Inductor options of compiled_walk. Inductor's CPU tanh (Sleef) costs 3-6x eager's here; its exp form
    2/(1+e^-2x) - 1 about half of it, within 2e-7 of eager's, so the LSTM cells' tanh costs less in the forward
    and in the backward's recomputation: 1.02x alone, 1.09x with agents/net.ReLU's (benchmarks/compile_kernels.py).
    Left out where this torch lacks the option (added to inductor in 2025); the GPU backend ignores it."""
    from torch._inductor import config

    return {"cpp.use_decompose_tanh": True} if hasattr(config.cpp, "use_decompose_tanh") else {}


_compiled_walk = None


def compiled_walk():
    """_known_walk through torch.compile (inductor; made at the first call, each new shape compiles once)."""
    global _compiled_walk
    if _compiled_walk is None:
        _compiled_walk = torch.compile(_known_walk, fullgraph=True, options=compile_options())
    return _compiled_walk


def rollout(
    net: AgentNet,
    images: torch.Tensor,
    poses0: torch.Tensor,
    mix: torch.Tensor,
    cfg: WorldConfig,
    policy: str = "sample",
    actions: torch.Tensor | None = None,
    generator: torch.Generator | None = None,
    communicate: bool = True,
    record_messages: bool = False,
    noise: torch.Tensor | None = None,
    compile: bool = False,
    fast: bool = True,
) -> Rollout:
    """Run B·R episodes of N agents: images (B, C, H, W), poses0 (B, R, N, 2), mix (N, N).

    `actions` are the recorded moves (replay) or, for "uniform", moves drawn beforehand (else drawn
    here), or for "sample" the moves a draw made, taken in its place with the draw's own operations (the
    swarm's learner: the trainer's bits, agents/step.sample_move); `noise` (T−1, B, R, N) uniforms make
    "sample" invert π's CDF (agents/step.choose).
    `compile` (--compile) runs the T steps of the known-pose policies (uniform, replay) through
    torch.compile: the same operations, fused (tests/test_compile.py checks it against eager). The paper's
    stage 2 (sampled moves, only the decision modules training) runs in learner/sampled.py's two passes, and
    with every module training (--policy-trains all) in learner/sampled_all.py; `fast=False` keeps both on
    the per-step path, which tests/test_sampled.py compares them with."""
    # long because: the checks, the known poses' perception and both ways into _time_loop (known moves, or
    # moves drawn step by step) read best side by side: they must give the same episodes (tests/test_step.py)
    if policy not in POLICIES:
        raise ValueError(f"unknown policy {policy!r}; choose one of {POLICIES}")
    B, R, N, _ = poses0.shape
    T, f = cfg.horizon, cfg.window
    _, _, H, W = images.shape
    device = images.device
    rows = B * R * N
    image_index = torch.arange(B, device=device).repeat_interleave(R * N)
    pose = poses0.reshape(rows, 2)

    given = actions is not None and policy in ("uniform", "replay", "sample")
    if (actions is None and policy == "replay") or (given and actions.shape != (T - 1, B, R, N)):
        raise ValueError(f"{policy} needs actions of shape {(T - 1, B, R, N)}, got {None if actions is None else tuple(actions.shape)}")
    recorded = actions if policy == "sample" else None
    trains = agent_step.perception_trains(net)  # asked once: the parameters do not change mid-rollout
    if fast and sampled.applies(net, policy, trains, record_messages):
        q, log_prob, taken_moves, seen_poses = sampled.rollout(net, images, poses0, mix, cfg, generator, communicate, noise, recorded)
        return Rollout(q=q, q_bar=q.mean(dim=2), log_prob=log_prob, actions=taken_moves, poses=seen_poses, messages=None)
    if fast and sampled_all.applies(policy, trains, record_messages):
        q, log_prob, taken_moves, seen_poses = sampled_all.rollout(net, images, poses0, mix, cfg, generator, communicate, noise,
                                                                   recorded)
        return Rollout(q=q, q_bar=q.mean(dim=2), log_prob=log_prob, actions=taken_moves, poses=seen_poses, messages=None)
    known = policy in ("uniform", "replay")
    decide = policy != "uniform"
    # step 0 of rollouts that start alike is computed once per image
    shared_first = R > 1 and torch.equal(poses0, poses0[:, :1].expand_as(poses0))
    state = agent_step.initial_state(rows, net.cfg.hidden, device)
    if policy == "uniform" and actions is None:
        actions = uniform_actions(T, B, R, N, net.cfg.actions, generator, device)
    if known:
        moves = actions.reshape(T - 1, rows)
        all_poses = trajectory_poses(pose, moves, cfg, H, W)  # (T, rows, 2)
        percepts = perceive_rows(net, images, image_index.repeat(T), all_poses.reshape(T * rows, 2), f, decide, trains)
        walk = compiled_walk() if compile else _known_walk
        state, log_prob, taken, sent = walk(net, percepts.view(T, rows, -1), moves, state, mix, B, R, N, shared_first,
                                            decide, communicate, record_messages, trains)
        poses_out = all_poses.view(T, B, R, N, 2)
    else:
        seen = [pose]

        def percept_at(t: int) -> torch.Tensor:
            return perceive_rows(net, images, image_index, seen[-1], f, decide, trains)

        def act(t: int, logits: torch.Tensor):
            a, logp = (agent_step.sample_move(logits, t, generator, noise, recorded) if policy == "sample" else
                       agent_step.choose(logits, policy, generator, None, noise[t].reshape(rows) if noise is not None else None))
            seen.append(world.move(seen[-1], a, cfg.move, H, W, f))
            return a, logp

        state, log_prob, taken, sent = _time_loop(net, percept_at, act, state, mix, T, B, R, N, shared_first, decide,
                                                  communicate, record_messages, trains)
        poses_out = torch.stack(seen).view(T, B, R, N, 2)
    q = agent_step.predict(net, state).view(B, R, N, -1)
    acts = torch.stack(taken).view(T - 1, B, R, N) if taken else torch.zeros(0, B, R, N, dtype=torch.long, device=device)
    return Rollout(
        q=q,
        q_bar=q.mean(dim=2),
        log_prob=log_prob.view(B, R, N).sum(dim=2),
        actions=acts,
        poses=poses_out,
        messages=torch.stack(sent) if record_messages else None,
    )
