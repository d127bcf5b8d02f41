"""The paper's stage 2 (the decision LSTM and the policy train, moves sampled from π) in two passes.

Only the decision chain can carry a gradient there, and the policy's sampled moves make the
episode run step by step. So:

  pass A  the episode under torch.no_grad(): every step's perception, both cells (their gate
          arithmetic fused: one sigmoid over all four gates, tanh as 2σ(2x) − 1), the policy and
          the draws; it records what the decision cell's backward needs (its inputs [b, λ] and d̄,
          its gates, cell states and outputs);
  pass B  the decision chain as one autograd node (_DecisionChain: its forward is pass A's record,
          its backward a hand-written backpropagation through time whose weight gradients are one
          matmul each over all steps), and the policy on all T−1 steps' rows in one batch.

Both passes run one row per agent of each group of episodes that have not parted (learner/branches.py:
an image's rollouts that have stood at the same poses so far hold the same state), so the records are
flat (rows of all steps, ·) and the backpropagation through time follows a tree: where a group split,
its parts' gradients add into the row they continued. With a trained policy that is a quarter of the
rows at N_r = 4.

No graph is recorded step by step, and nothing that cannot train is differentiated. The result
is rollout(policy="sample")'s: the same episodes, log p and q, and the same gradients
(tests/test_sampled.py checks them against the per-step autograd path).
"""
from __future__ import annotations

import torch

from agents import step as agent_step
from agents import world
from agents.config import WorldConfig
from agents.net import AgentNet, GatedCell
from agents.perception import WindowSlots
from learner.branches import Branches


def applies(net: AgentNet, policy: str, trains: bool, record_messages: bool) -> bool:
    """Whether learner.rollout.rollout takes this path: sampled moves, a gradient wanted, and only the
    decision modules train (`trains`: agents/step.perception_trains)."""
    return (policy == "sample" and torch.is_grad_enabled() and not trains and not record_messages
            and any(p.requires_grad for p in net.parameters_of(("decision", "policy"))))


def fused_cell(cell: GatedCell, gates: torch.Tensor, dbar: torch.Tensor, h: torch.Tensor, c: torch.Tensor,
               out: tuple[torch.Tensor, torch.Tensor, torch.Tensor] | None = None):
    """GatedCell.forward without autograd, its gate arithmetic fused: (h', c', gates, tanh c').

    `gates` (rows, 4n) holds the percept projection and is overwritten in place with the activated
    gates (i, f, o, g). One sigmoid covers the four, g's pre-activation doubled first so that
    tanh(x) = 2σ(2x) − 1 (doubling is exact; eager tanh costs 2-3x a sigmoid here). `out`: buffers
    for (c', tanh c', h')."""
    n = h.shape[1]
    gates.addmm_(torch.cat([dbar, h], dim=1), cell.recurrent_weight.t())
    gates[:, 3 * n:].mul_(2)
    gates.sigmoid_()
    g = gates[:, 3 * n:].mul_(2).sub_(1)
    c_new, tc, h_new = out if out is not None else (torch.empty_like(c) for _ in range(3))
    torch.mul(gates[:, n:2 * n], c, out=c_new).addcmul_(gates[:, :n], g)
    torch.mul(c_new, 2, out=tc).sigmoid_().mul_(2).sub_(1)
    torch.mul(gates[:, 2 * n:3 * n], tc, out=h_new)
    return h_new, c_new, gates, tc


def backward_factors(gates: torch.Tensor, c_prev: torch.Tensor, tc: torch.Tensor, right: torch.Tensor, o_dtc: torch.Tensor):
    """What one decision step's backward multiplies by, computed in pass A while its tensors are hot:
    d gates = [dc, dc, dh, dc] ⊙ right, right = [g·σ'(i), c(t−1)·σ'(f), tanh c·σ'(o), i·tanh'(g)],
    and dc(t) gets dh(t) ⊙ o_dtc, o_dtc = o·(1 − tanh² c); σ'(s) = s(1 − s), tanh'(g) = 1 − g²."""
    n = tc.shape[1]
    i, o, g = gates[:, :n], gates[:, 2 * n:3 * n], gates[:, 3 * n:]
    slope = torch.addcmul(gates[:, :3 * n], gates[:, :3 * n], gates[:, :3 * n], value=-1)
    torch.mul(slope[:, :n], g, out=right[:, :n])
    torch.mul(slope[:, n:2 * n], c_prev, out=right[:, n:2 * n])
    torch.mul(slope[:, 2 * n:], tc, out=right[:, 2 * n:3 * n])
    torch.addcmul(i, i * g, g, value=-1, out=right[:, 3 * n:])
    torch.addcmul(o, o * tc, tc, value=-1, out=o_dtc)


class Steps:
    """Where each decision step's rows lie in pass A's flat records, and how they hang together: step t's
    rows are `offset[t]:offset[t] + count[t]` (its groups' rows, learner/branches.py), `parents[t]` the
    local row at step t − 1 that each row continues (None: the same rows), `previous` the flat row of
    each later step's row at the step before, and `rows` (steps, episode rows) the flat row that each
    episode row reads at each step (None: the flat rows are the episodes' own, step after step)."""

    def __init__(self) -> None:
        self.offset: list[int] = []
        self.count: list[int] = []
        self.parents: list[torch.Tensor | None] = []
        self.rows: torch.Tensor | None = None
        self.previous: torch.Tensor | None = None

    @property
    def total(self) -> int:
        return self.offset[-1] + self.count[-1] if self.offset else 0

    def add(self, count: int, parents: torch.Tensor | None) -> slice:
        start = self.total
        self.offset.append(start)
        self.count.append(count)
        self.parents.append(parents)
        return slice(start, start + count)

    def finish(self, episode_rows: list[torch.Tensor | None], episodes: int, device: torch.device) -> None:
        """Index the episodes' rows and each row's predecessor, once the steps are known."""
        if any(r is not None for r in episode_rows) or len(set(self.count)) > 1:
            own = torch.arange(episodes, device=device)
            self.rows = torch.stack([o + (own if r is None else r) for o, r in zip(self.offset, episode_rows)])
        if any(p is not None for p in self.parents[1:]):
            self.previous = torch.cat([self.offset[t - 1] + (torch.arange(self.count[t], device=device) if p is None else p)
                                       for t, p in enumerate(self.parents) if t > 0])


class _DecisionChain(torch.autograd.Function):
    """The decision LSTM's outputs hd (rows of all T' steps, n) over inputs known after pass A, as one node.

    forward returns pass A's recorded hd; backward runs BPTT with the factors pass A recorded
    (backward_factors; the forget gate f from the activated gates) along the steps' rows, which form a
    tree where groups of episodes parted (`steps`: Steps; a part's gradient is added into the row it
    continued), then each weight's gradient is one matmul over all rows. The [b, λ] input of a row is
    row `slot` of `b_lam` (one row per distinct window)."""

    @staticmethod
    def forward(ctx, percept_weight, recurrent_weight, bias, b_lam, slot, dbar, gates, right, o_dtc, hd, steps):
        ctx.save_for_backward(recurrent_weight, b_lam, slot, dbar, gates, right, o_dtc, hd)
        ctx.steps = steps
        return hd.clone()

    @staticmethod
    def backward(ctx, d_hd):
        recurrent_weight, b_lam, slot, dbar, gates, right, o_dtc, hd = ctx.saved_tensors
        steps: Steps = ctx.steps
        n = hd.shape[1]
        w_h = recurrent_weight[:, n:]  # acts on the previous hd
        f = gates[:, n:2 * n]
        d_gates = torch.empty_like(gates)
        dh = dc = None
        for t in reversed(range(len(steps.count))):
            here = slice(steps.offset[t], steps.offset[t] + steps.count[t])
            if dh is None:
                dh = d_hd[here]
                dc = dh * o_dtc[here]
            else:
                later = slice(steps.offset[t + 1], steps.offset[t + 1] + steps.count[t + 1])
                parents = steps.parents[t + 1]
                if parents is None:
                    dh = torch.addmm(d_hd[here], d_gates[later], w_h)
                    dc = torch.addcmul(dc * f[later], dh, o_dtc[here])
                else:  # the parts' gradients add into the rows they continued
                    dh = d_hd[here].index_add(0, parents, d_gates[later] @ w_h)
                    dc = dc.new_zeros(steps.count[t], n).index_add_(0, parents, dc * f[later]).addcmul_(dh, o_dtc[here])
            # one product over the four gates (i, f, o, g): a broadcast (rows, 4, n) product and a second one for o
            # took 46 µs per (256, 256), this 25 (one thread, hot)
            torch.mul(right[here], torch.cat([dc, dc, dh, dc], dim=1), out=d_gates[here])
        per_window = d_gates.new_zeros(len(b_lam), 4 * n).index_add_(0, slot, d_gates)
        d_percept = per_window.t() @ b_lam
        first = steps.count[0]
        if len(steps.count) < 2:
            d_h = torch.zeros_like(w_h)
        else:  # each later row's input is the hd of the row it continued
            before = hd[: len(hd) - steps.count[-1]] if steps.previous is None else hd.index_select(0, steps.previous)
            d_h = d_gates[first:].t() @ before
        d_recurrent = torch.cat([d_gates.t() @ dbar, d_h], dim=1)
        return d_percept, d_recurrent, d_gates.sum(0), None, None, None, None, None, None, None, None


def mixer(mix: torch.Tensor):
    """agents/step.mix_messages as a lookup: d̄ of local agent l is Σ_k mix[l, k]·decoded[k] over its
    in-neighbours k, so for rows (G, L) it gathers them instead of permuting the inbox for a matmul;
    with one in-neighbour each of weight 1 (a directed ring, two agents on a complete graph) it is
    one gather, exactly the matmul's values."""
    L, K = mix.shape
    ins = [row.nonzero().flatten().tolist() for row in mix]
    width = max(1, max(len(k) for k in ins))
    index = torch.tensor([k + [0] * (width - len(k)) for k in ins], dtype=torch.long, device=mix.device)  # (L, width)
    weight = torch.stack([torch.cat([mix[l, k], mix.new_zeros(width - len(k))]) if k else mix.new_zeros(width)
                          for l, k in enumerate(ins)])
    single = width == 1 and all(len(k) == 1 for k in ins) and bool((weight == 1).all())

    def apply(net: AgentNet, inbox: torch.Tensor) -> torch.Tensor:
        decoded = net.decoder(inbox)  # (G, K, n)
        if single:
            return decoded[:, index[:, 0]].reshape(-1, decoded.shape[-1])
        return (decoded[:, index] * weight[None, :, :, None]).sum(2).reshape(-1, decoded.shape[-1])

    return apply


class Percepts(WindowSlots):
    """Perception without autograd, once per distinct (image, pose) of an episode batch (WindowSlots:
    a window seen at an earlier step, by any rollout of the image, is looked up, not perceived again).

    The pose embedding λ of every position and every position's four moves are tables made once per
    batch, so λ and a move are one lookup each. Called with a step's keys (image · P + position),
    returns their slots: [b, λ] of slot s is b_lam[s], the belief and decision cells' percept
    projections pre[0][s] and pre[1][s]."""

    def __init__(self, net: AgentNet, images: torch.Tensor, window: int, stride: int, capacity: int):
        super().__init__(images, window)
        self.net = net
        H, W, n, device, f = self.height, self.width, net.cfg.hidden, images.device, window
        yx = torch.stack(torch.meshgrid(torch.arange(H - f + 1, device=device), torch.arange(self.wide, device=device),
                                        indexing="ij"), dim=2).view(-1, 2)  # the pose of each position
        self.lam = net.pose(world.normalise_pose(yx, H, W, f))  # λ of every position
        moved = world.move(yx.repeat_interleave(4, dim=0), torch.arange(4, device=device).repeat(self.positions), stride, H, W, f)
        self.next = (moved[:, 0] * self.wide + moved[:, 1]).view(self.positions, 4)  # position after each action
        self.table = torch.empty(capacity, 2 * n, device=device)  # [b, λ] per slot
        self.pre = [torch.empty(capacity, 4 * n, device=device) for _ in range(2)]  # belief, decision projections

    @property
    def b_lam(self) -> torch.Tensor:
        return self.table[: self.size]

    def __call__(self, key: torch.Tensor) -> torch.Tensor:
        net = self.net
        start = self.size
        slot, fresh = self.lookup(key)
        if fresh is not None:
            rows = slice(start, self.size)
            b_lam = self.table[rows]
            obs, position = self.observe(fresh)
            torch.cat([net.features(obs), self.lam[position]], dim=1, out=b_lam)
            for cell, pre in zip((net.belief, net.decision), self.pre):
                torch.addmm(cell.bias, b_lam, cell.percept_weight.t(), out=pre[rows])
        return slot


def pass_a(net: AgentNet, images: torch.Tensor, poses0: torch.Tensor, mix: torch.Tensor, cfg: WorldConfig,
           generator: torch.Generator | None = None, communicate: bool = True, noise: torch.Tensor | None = None,
           recorded: torch.Tensor | None = None):
    """Pass A: the sampled episodes without autograd (taking the `recorded` moves where given, as the
    swarm's learner does: agents/step.sample_move), one row per agent of each group of episodes that
    have not parted (learner/branches.py). (q (B, R, N, M), actions (T−1, rows), poses (T, B, R, N, 2),
    what the decision chain's backward needs: a dict of flat records (rows of all decision steps, ·),
    their Steps, and the Percepts)."""
    # long because: the step loop and what it records for pass B read best in one piece
    B, R, N, _ = poses0.shape
    T, f = cfg.horizon, cfg.window
    rows, E, n = B * R * N, B * R, net.cfg.hidden
    device = images.device
    steps = max(T - 1, 0)  # decision steps: the last observation is not followed by a move
    rec = {k: torch.empty(steps * rows, w, device=device)
           for k, w in (("dbar", n), ("gates", 4 * n), ("right", 4 * n), ("o_dtc", n), ("hd", n))}
    rec["slot"] = torch.empty(steps * rows, dtype=torch.long, device=device)
    layout, episode_rows = Steps(), []
    with torch.no_grad():
        perceive = Percepts(net, images, f, cfg.move, T * rows)
        offset = torch.arange(B, device=device).repeat_interleave(R * N) * perceive.positions  # image · P per row
        position = perceive.position(poses0.reshape(rows, 2))
        positions, taken = [position], []
        groups = Branches(torch.arange(B, device=device).repeat_interleave(R), position.view(E, N), perceive.positions)
        h = c = hd = cd = torch.zeros(groups.rows, n, device=device)
        inbox = agent_step.zero_inbox(groups.count, N, net.cfg.message, device)
        mix_messages = mixer(mix)
        for t in range(T):
            last = t == T - 1
            parents = None
            if t > 0:
                groups.advance(position.view(E, N))
                parents = groups.parent_rows()
                if parents is not None:  # split groups hand their state and inbox to their parts
                    h, c, hd, cd = (x.index_select(0, parents) for x in (h, c, hd, cd))
                    inbox = inbox.index_select(0, groups.parent)
            at = groups.rep_rows()
            slot = perceive((offset + position) if at is None else (offset + position).index_select(0, at))
            dbar = mix_messages(net, inbox)
            h, c, _, _ = fused_cell(net.belief, perceive.pre[0].index_select(0, slot), dbar, h, c)
            if last:
                break
            into = layout.add(groups.rows, parents)
            rec["dbar"][into] = dbar
            torch.index_select(perceive.pre[1], 0, slot, out=rec["gates"][into])
            rec["slot"][into] = slot
            c_prev = cd
            hd, cd, gates, tc = fused_cell(net.decision, rec["gates"][into], dbar, hd, cd,
                                           out=(torch.empty_like(c), torch.empty_like(c), rec["hd"][into]))
            backward_factors(gates, c_prev, tc, rec["right"][into], rec["o_dtc"][into])
            if communicate:
                inbox = net.message(h).view(groups.count, N, -1)
            spread = groups.episode_rows()
            episode_rows.append(spread)
            if recorded is not None:
                a = recorded[t].reshape(rows)
            else:
                logits = net.policy(hd)
                a = agent_step.sample_move(logits if spread is None else logits.index_select(0, spread), t, generator, noise, None)[0]
            position = perceive.next[position, a]
            positions.append(position)
            taken.append(a)
        spread = groups.episode_rows()
        q = agent_step.predict(net, agent_step.AgentState(h, c, hd, cd))
        q = (q if spread is None else q.index_select(0, spread)).view(B, R, N, -1)
    layout.finish(episode_rows, rows, device)
    used = layout.total
    rec = {k: v[:used] for k, v in rec.items()}
    actions = torch.stack(taken) if taken else torch.zeros(0, rows, dtype=torch.long, device=device)
    return q, actions, perceive.pose(torch.stack(positions)).view(T, B, R, N, 2), rec, layout, perceive


def rollout(net: AgentNet, images: torch.Tensor, poses0: torch.Tensor, mix: torch.Tensor, cfg: WorldConfig,
            generator: torch.Generator | None = None, communicate: bool = True, noise: torch.Tensor | None = None,
            recorded: torch.Tensor | None = None):
    """learner.rollout.rollout(policy="sample") for the paper's stage 2: (q, log p (B, R), actions, poses)."""
    B, R, N, _ = poses0.shape
    T, rows = cfg.horizon, B * R * N
    q, actions, poses, rec, layout, perceive = pass_a(net, images, poses0, mix, cfg, generator, communicate, noise, recorded)
    log_prob = torch.zeros(rows, device=images.device)
    if len(actions):
        cell = net.decision
        hds = _DecisionChain.apply(cell.percept_weight, cell.recurrent_weight, cell.bias, perceive.b_lam, rec["slot"],
                                   rec["dbar"], rec["gates"], rec["right"], rec["o_dtc"], rec["hd"], layout)
        logp_all = torch.log_softmax(net.policy(hds), dim=1)
        if layout.rows is not None:  # each episode row reads its group's row
            logp_all = logp_all.index_select(0, layout.rows.view(-1))
        log_prob = logp_all.gather(1, actions.view(-1, 1)).view(T - 1, rows).sum(0)
    return q, log_prob.view(B, R, N).sum(2), actions.view(T - 1, B, R, N), poses
