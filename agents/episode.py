"""One agent's side of an episode batch: the per-step loop that an agent process drives.

It runs learner/rollout.py's operations in the same order on the rows of one agent, so that the
swarm computes exactly what the vectorized trainer and evaluator compute (tests/test_swarm.py):
observe → perceive → step → send the message → choose the action → move. The wait for the
in-neighbours' messages comes after the next observe and perceive (which need only the pose),
right before the step that reads them, so that compute hides the latency. How messages travel is
the caller's: `send` and `receive` (agents/node.py puts them on the bus).
"""
from __future__ import annotations

import time
from typing import Callable, NamedTuple

import torch

from agents import step as agent_step
from agents import world
from agents.alike import Alike
from agents.net import AgentNet
from agents.draws import agent_draws
from agents.perception import SeenPercepts, perceive_each


class Trajectory(NamedTuple):
    q: torch.Tensor  # (G, M) this agent's prediction per episode
    poses: torch.Tensor  # (T, G, 2) long
    actions: torch.Tensor  # (T−1, G) long
    log_prob: torch.Tensor  # (G,) Σ_t log π(a_t); zeros unless recorded
    exchange_seconds: float  # time spent waiting for in-neighbours' messages


@torch.inference_mode()
def run_episodes(
    net: AgentNet,
    ep: dict,
    agent: int,
    mix: torch.Tensor,
    senders: int,
    send: Callable[[int, torch.Tensor], None],
    receive: Callable[[int], torch.Tensor],
    record: bool,
    trace: Callable[[int, torch.Tensor, torch.Tensor | None, agent_step.AgentState], None] | None = None,
) -> Trajectory:
    """Agent `agent`'s B·R episodes of the world's `episodes` payload `ep` (docs/WIRE.md).

    mix (1, K) averages the K = `senders` in-neighbours' messages; `send(t, m)` publishes this
    agent's step-t message (G, n_m); `receive(t)` returns the in-neighbours' step-t messages
    (G, K, n_m); `record` keeps log π of the actions (only the learner needs it); `trace(t, pose,
    action, state)`, if given, sees every step's pose (G, 2), action (G,; None at the last step) and
    state after the step: it only reads them (agents/node.py publishes a few rows for maic watch).
    """
    # long because: the same loop, in the same order, as learner/rollout.py's; kept whole to compare
    images, poses0 = ep["images"], ep["poses0"]
    B, R = poses0.shape[0], poses0.shape[1]
    G, K = B * R, senders
    _, _, H, W = images.shape
    T, f = ep["horizon"], ep["window"]
    stride = ep["stride"] or f
    policy = ep["policy"]
    decide = policy != "uniform"
    communicate = ep["communicate"] and K > 0
    # the walk's moves or the policy's sampling uniforms, as the vectorized trainer draws this agent's (agents/draws.py)
    draws = agent_draws(policy, ep["seed"], ep["slot"], agent, T - 1, G, net.cfg.actions)
    image_index = torch.arange(B).repeat_interleave(R)
    pose = poses0[:, :, agent].reshape(G, 2)

    # a sampled or greedy policy's alike rollouts of an image, stepped once (agents/alike.py); random walks part at once
    alike = Alike(image_index * (H * W) + pose[:, 0] * W + pose[:, 1]) if decide and R > 1 else None
    state = agent_step.initial_state(G if alike is None else alike.count, net.cfg.hidden)
    inbox = agent_step.zero_inbox(G, K, net.cfg.message)
    log_prob = torch.zeros(G)
    poses, taken = [pose], []
    waited = 0.0

    # rollouts of one image revisit windows (all of them at step 0, and walks cross): each distinct one perceived
    # once over the batch's steps, and a blank window once per pose across the images (agents/perception.py)
    seen = SeenPercepts(net, images, f, T * G, decide) if R > 1 else None

    def perceive(pose: torch.Tensor) -> torch.Tensor:
        if seen is not None:
            return seen(image_index, pose)
        return perceive_each(net, images, image_index, pose, f, decide)

    percept = perceive(pose)
    for t in range(T):
        if t > 0 and communicate:  # the in-neighbours' step t−1 messages, the only input still missing
            w0 = time.perf_counter()
            inbox = receive(t - 1)
            waited += time.perf_counter() - w0
        last = t == T - 1  # as in learner/rollout.py: no decision and no message after the last observation
        if alike is not None and t > 0:
            alike.advance(pose[:, 0] * W + pose[:, 1], inbox if communicate else None)
            state = agent_step.AgentState(*map(alike.continued, state))
        rows = (lambda x: x) if alike is None else alike.groups_of
        out = agent_step.step(net, state, rows(percept), rows(inbox), mix, decide=decide and not last,
                              send=communicate and not last)
        state = out.state
        each = (lambda x: x) if alike is None else alike.episodes_of  # group rows -> every episode's
        if last:
            if trace is not None:
                trace(t, pose, None, agent_step.AgentState(*map(each, state)))
            break
        if communicate:
            send(t, each(out.message))
        if decide:
            a, logp = agent_step.choose(each(out.logits), policy, None, None, draws[t] if draws is not None else None)
            if record:
                log_prob = log_prob + logp
        else:
            a = draws[t]
        taken.append(a)
        if trace is not None:
            trace(t, pose, a, agent_step.AgentState(*map(each, state)))
        pose = world.move(pose, a, stride, H, W, f)
        poses.append(pose)
        # the next observation depends only on the pose: perceive it while the messages travel
        percept = perceive(pose)
    actions = torch.stack(taken) if taken else torch.zeros(0, G, dtype=torch.long)
    q = agent_step.predict(net, state)
    return Trajectory(q if alike is None else alike.episodes_of(q), torch.stack(poses), actions, log_prob, waited)
