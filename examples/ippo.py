"""IPPO with parameter sharing on maic's PettingZoo task: a generic MARL baseline in plain torch.

Measured result (MNIST, N=2, f=4, T=7, complete graph, `inner` starts, reward "correct"; one
thread on a 2-core machine shared with other jobs; see docs/ENV.md for the full comparison):
    --minutes 5:   45.2% test accuracy (10,000 MNIST test images; 245 iterations, 125,440 episodes)
    --minutes 10:  62.7% (637 iterations, 326,144 episodes); chance is 10%
    maic's own trainer (the paper's generalized policy gradient) on the same task: 86.3% after
    5.0 min of training, 95.4% after 10.6 min (models/mnist-f4t7.pt); at an equal 49,152 episodes
    on 4,096 images IPPO 20.5% against maic train's 27.1%. Without the message channel
    (--message-size 0) 245 iterations give 50.5%: IPPO does not learn to use messages this soon.

This is the standard recipe a MARL library would apply to a new task, written out CleanRL-style in
one file so that nothing is hidden: independent PPO (each agent optimises its own clipped surrogate
on its own observations and value; no centralized critic), one network shared by all agents (agent
id one-hot in the input), a GRU for memory because the task is partially observable (the vote at the
last step must remember every window seen), a factored policy over the task's Dict action (move:
categorical, message: diagonal Gaussian, clipped into [-1, 1] by the env, vote: categorical), and GAE
on the shared end-of-episode reward. Heads that cannot affect the reward are masked out of the
log-probability and the entropy (the move and message of the last step, the vote before it), which
removes pure noise from the gradient.

It runs on agents/env.py's VectorImageClassificationTask (thousands of episodes per call, the same
dynamics as the PettingZoo env, tests/test_env.py checks they agree); swap in `parallel_env()` and a
PettingZoo vectorizer to drive it through the standard API, at the cost of speed.

    python examples/ippo.py --minutes 5 --threads 1          # train ~5 min, evaluate on the test set
    python examples/ippo.py --iterations 3 --eval-images 256 # smoke test (what tests/test_env.py runs)
"""
from __future__ import annotations

import argparse
import json
import sys
import time
from pathlib import Path

import torch
import torch.nn.functional as F
from torch import nn

sys.path.insert(0, str(Path(__file__).resolve().parents[1]))  # run from a checkout without installing

from agents.env import vector_env  # noqa: E402


class Agent(nn.Module):
    """Encoder -> GRU -> heads, shared by every agent."""

    def __init__(self, obs_size: int, hidden: int, message: int, classes: int):
        super().__init__()
        self.encode = nn.Sequential(nn.Linear(obs_size, hidden), nn.ReLU(), nn.Linear(hidden, hidden), nn.ReLU())
        self.gru = nn.GRUCell(hidden, hidden)
        self.move = nn.Linear(hidden, 4)
        self.message = nn.Linear(hidden, message) if message else None
        self.message_log_std = nn.Parameter(torch.full((message,), -0.5))
        self.vote = nn.Linear(hidden, classes)
        self.value = nn.Linear(hidden, 1)

    def forward(self, x: torch.Tensor, h: torch.Tensor):
        h = self.gru(self.encode(x), h)
        return h, self.move(h), (self.message(h) if self.message is not None else None), self.vote(h), self.value(h).squeeze(-1)


def flat_obs(obs: dict, t: int, horizon: int, agents: int, span: torch.Tensor) -> torch.Tensor:
    """Every part of an agent's observation as one float vector (B*N, D), plus its agent id."""
    B, N = obs["pose"].shape[:2]
    parts = [obs["window"].reshape(B, N, -1), obs["pose"].float() / span * 2 - 1]
    if "messages" in obs:
        parts.append(obs["messages"].reshape(B, N, -1))
    parts.append(F.one_hot(torch.full((B, N), t), horizon + 1).float())
    parts.append(torch.eye(agents).expand(B, N, N))
    return torch.cat(parts, -1).reshape(B * N, -1)


def log_prob_entropy(net, move_logits, msg_mean, vote_logits, move, msg, vote, last: bool):
    """Masked joint log-prob and entropy: only the heads that matter at this step."""
    if last:
        d = torch.distributions.Categorical(logits=vote_logits)
        return d.log_prob(vote), d.entropy()
    d = torch.distributions.Categorical(logits=move_logits)
    lp, ent = d.log_prob(move), d.entropy()
    if msg_mean is not None:
        g = torch.distributions.Normal(msg_mean, net.message_log_std.exp())
        lp, ent = lp + g.log_prob(msg).sum(-1), ent + g.entropy().sum(-1)
    return lp, ent


def act(net, x, h, sample: bool):
    h, ml, mm, vl, v = net(x, h)
    if sample:
        move = torch.distributions.Categorical(logits=ml).sample()
        msg = None if mm is None else mm + net.message_log_std.exp() * torch.randn_like(mm)
        vote = torch.distributions.Categorical(logits=vl).sample()
    else:  # greedy: the mode of every head
        move, msg, vote = ml.argmax(-1), mm, vl.argmax(-1)
    return h, (ml, mm, vl, v), (move, msg, vote)


def evaluate(net, env, images: int, args) -> float:
    """Greedy accuracy on the first `images` images of `env` (reward "correct": ties earn 1/k)."""
    total, seen = 0.0, 0
    with torch.no_grad():
        for start in range(0, images, 2000):
            index = torch.arange(start, min(start + 2000, images))
            obs, _ = env.reset(index=index)
            B, N = len(index), args.agents
            h = torch.zeros(B * N, args.hidden)
            for t in range(args.horizon):
                x = flat_obs(obs, t, args.horizon, N, env.span)
                h, _, (move, msg, vote) = act(net, x, h, sample=False)
                obs, reward, done, _ = env.step(move.view(B, N), None if msg is None else msg.view(B, N, -1), vote.view(B, N))
            total, seen = total + float(reward.sum()), seen + B
    return total / seen


def main(argv=None):
    p = argparse.ArgumentParser(description=__doc__.split("\n")[0])
    p.add_argument("--agents", type=int, default=2)
    p.add_argument("--window", type=int, default=4)
    p.add_argument("--horizon", type=int, default=7)
    p.add_argument("--graph", default="complete")
    p.add_argument("--message-size", type=int, default=12)
    p.add_argument("--layout", default="inner")
    p.add_argument("--num-envs", type=int, default=512, help="episodes per rollout")
    p.add_argument("--iterations", type=int, default=0, help="rollout+update iterations (0 = until --minutes)")
    p.add_argument("--minutes", type=float, default=5.0, help="training wall-clock budget when --iterations is 0")
    p.add_argument("--hidden", type=int, default=128)
    p.add_argument("--lr", type=float, default=1e-3)
    p.add_argument("--update-epochs", type=int, default=4)
    p.add_argument("--minibatches", type=int, default=4)
    p.add_argument("--clip", type=float, default=0.2)
    p.add_argument("--ent-coef", type=float, default=0.01)
    p.add_argument("--vf-coef", type=float, default=0.5)
    p.add_argument("--gae-lambda", type=float, default=0.95)
    p.add_argument("--train-subset", type=int, default=0)
    p.add_argument("--eval-images", type=int, default=10000)
    p.add_argument("--seed", type=int, default=0)
    p.add_argument("--threads", type=int, default=1)
    p.add_argument("--data-dir", default=None)
    p.add_argument("--json", default="", help="write the result as JSON here")
    args = p.parse_args(argv)
    # long because: CleanRL style, the whole algorithm (rollout, GAE, PPO update) reads top to bottom here
    torch.set_num_threads(args.threads)
    torch.manual_seed(args.seed)

    kw = dict(agents=args.agents, window=args.window, horizon=args.horizon, graph=args.graph,
              message_size=args.message_size, layout=args.layout, reward="correct", data_dir=args.data_dir)
    env = vector_env(args.num_envs, split="train", subset=args.train_subset, **kw)
    test = vector_env(1, split="test", **kw)
    env.reset(seed=args.seed)
    c = env.core
    for e in (env, test):
        e.span = torch.tensor([max(c.height - c.window, 1), max(c.width - c.window, 1)], dtype=torch.float32)
    N, T, B = args.agents, args.horizon, args.num_envs
    obs, _ = env.reset()
    obs_size = flat_obs(obs, 0, T, N, env.span).shape[1]
    net = Agent(obs_size, args.hidden, args.message_size, env.classes)
    opt = torch.optim.Adam(net.parameters(), lr=args.lr, eps=1e-5)

    started, it, episodes, log = time.time(), 0, 0, []
    while (args.iterations and it < args.iterations) or (not args.iterations and time.time() - started < args.minutes * 60):
        # ---- rollout: B episodes of T steps, every agent acting from the shared network
        xs, acts, logps, values = [], [], [], []
        obs, _ = env.reset()
        h = torch.zeros(B * N, args.hidden)
        with torch.no_grad():
            for t in range(T):
                x = flat_obs(obs, t, T, N, env.span)
                h, (ml, mm, vl, v), (move, msg, vote) = act(net, x, h, sample=True)
                lp, _ = log_prob_entropy(net, ml, mm, vl, move, msg, vote, last=t == T - 1)
                xs.append(x), acts.append((move, msg, vote)), logps.append(lp), values.append(v)
                obs, reward, done, _ = env.step(move.view(B, N), None if msg is None else msg.view(B, N, -1), vote.view(B, N))
        episodes += B
        # ---- GAE (gamma = 1: the task has a fixed length and one reward, at its end)
        values_t = torch.stack(values)  # (T, B*N)
        rewards = torch.zeros(T, B * N)
        rewards[-1] = reward.repeat_interleave(N)  # shared reward: every agent gets the team's
        adv, last_gae = torch.zeros(T, B * N), torch.zeros(B * N)
        for t in reversed(range(T)):
            next_v = values_t[t + 1] if t + 1 < T else torch.zeros(B * N)
            delta = rewards[t] + next_v - values_t[t]
            last_gae = delta + args.gae_lambda * last_gae
            adv[t] = last_gae
        returns = adv + values_t
        old_lp = torch.stack(logps)
        # ---- PPO update on whole episodes (the GRU is re-run from h = 0 over the stored inputs)
        X = torch.stack(xs).view(T, B, N, -1)
        for _ in range(args.update_epochs):
            for mb in torch.randperm(B).chunk(args.minibatches):
                rows = (mb[:, None] * N + torch.arange(N)).reshape(-1)
                h = torch.zeros(len(rows), args.hidden)
                loss = 0.0
                for t in range(T):
                    h, ml, mm, vl, v = net(X[t, mb].reshape(len(rows), -1), h)
                    move, msg, vote = (a if a is None else a[rows] for a in acts[t])
                    lp, ent = log_prob_entropy(net, ml, mm, vl, move, msg, vote, last=t == T - 1)
                    a = adv[t, rows]
                    a = (a - a.mean()) / (a.std() + 1e-8)
                    ratio = (lp - old_lp[t, rows]).exp()
                    pg = -torch.min(ratio * a, ratio.clamp(1 - args.clip, 1 + args.clip) * a).mean()
                    vloss = 0.5 * (v - returns[t, rows]).pow(2).mean()
                    loss = loss + (pg + args.vf_coef * vloss - args.ent_coef * ent.mean()) / T
                opt.zero_grad()
                loss.backward()
                nn.utils.clip_grad_norm_(net.parameters(), 0.5)
                opt.step()
        it += 1
        if it % 20 == 0 or it == 1:
            row = {"iteration": it, "episodes": episodes, "minutes": round((time.time() - started) / 60, 2),
                   "train_reward": round(float(reward.mean()), 4)}
            log.append(row)
            print(json.dumps(row), flush=True)
    train_minutes = (time.time() - started) / 60
    accuracy = evaluate(net, test, min(args.eval_images, len(test.images)), args)
    result = {"test_accuracy": accuracy, "eval_images": min(args.eval_images, len(test.images)),
              "iterations": it, "episodes": episodes, "train_minutes": round(train_minutes, 2),
              "agents": N, "window": args.window, "horizon": T, "threads": args.threads}
    print(json.dumps(result), flush=True)
    if args.json:
        Path(args.json).write_text(json.dumps({"args": vars(args), "result": result, "log": log}, indent=1))
    return result


if __name__ == "__main__":
    main()
