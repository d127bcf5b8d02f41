"""learner/loss.py: rewards and the generalized policy gradient, checked against hand computations."""
from __future__ import annotations

import math

import pytest
import torch

from learner.loss import REWARDS, generalized_pg_loss, reward


def _softmax(q):
    z = [math.exp(v) for v in q]
    s = sum(z)
    return [v / s for v in z]


def _hand_reward(q, label, kind):
    """r and dr/dq for one score vector q (a list), by the formulas."""
    M = len(q)
    e = [1.0 if m == label else 0.0 for m in range(M)]
    if kind == "l2":
        return -sum((q[m] - e[m]) ** 2 for m in range(M)), [-2 * (q[m] - e[m]) for m in range(M)]
    p = _softmax(q)
    if kind == "l2-softmax":
        r = -sum((p[m] - e[m]) ** 2 for m in range(M))
        # d p_m / d q_j = p_m (δ_mj − p_j)
        g = [sum(-2 * (p[m] - e[m]) * p[m] * ((m == j) - p[j]) for m in range(M)) for j in range(M)]
        return r, g
    if kind == "ce":
        return q[label] - math.log(sum(math.exp(v) for v in q)), [e[j] - p[j] for j in range(M)]
    raise AssertionError(kind)


@pytest.mark.parametrize("kind", REWARDS)
def test_reward_values_match_the_formulas(kind):
    g = torch.Generator().manual_seed(0)
    q = torch.randn(3, 4, 5, generator=g, dtype=torch.float64)
    labels = torch.tensor([0, 4, 2])
    r = reward(q, labels, kind)
    assert r.shape == (3, 4)
    for b in range(3):
        for k in range(4):
            want, _ = _hand_reward(q[b, k].tolist(), int(labels[b]), kind)
            assert r[b, k].item() == pytest.approx(want, rel=1e-12, abs=1e-12)


def test_reward_values_by_hand():
    q = torch.tensor([[[0.5, -1.0, 2.0]]], dtype=torch.float64)
    label = torch.tensor([2])
    assert reward(q, label, "l2").item() == pytest.approx(-(0.25 + 1.0 + 1.0))
    assert reward(q, label, "ce").item() == pytest.approx(2.0 - math.log(math.exp(0.5) + math.exp(-1.0) + math.exp(2.0)))
    perfect = torch.tensor([[[0.0, 0.0, 1.0]]])
    assert reward(perfect, label, "l2").item() == 0.0
    with pytest.raises(ValueError, match="unknown reward"):
        reward(q, label, "l1")


@pytest.mark.parametrize("kind", REWARDS)
@pytest.mark.parametrize("baseline", [False, True])
@pytest.mark.parametrize("B,R", [(1, 2), (2, 3)])
def test_generalized_pg_gradient_by_hand(kind, baseline, B, R):
    """log p_k = w·x_k; q_k = v ⊙ a_k + (w·z_k) c, so r depends on both leaves (w also through q):
    ∇(−Ĵ) = −1/(B·R) Σ_{b,k} (∇log p_k · adv_k + ∇r_k), adv_k = r_k (− mean_k r_k with the baseline)."""
    D, M = 3, 4
    g = torch.Generator().manual_seed(B * 10 + R)
    kw = dict(generator=g, dtype=torch.float64)
    x, z = torch.randn(B, R, D, **kw), torch.randn(B, R, D, **kw)
    a, c = torch.randn(B, R, M, **kw), torch.randn(M, **kw)
    w = torch.randn(D, **kw).requires_grad_()
    v = torch.randn(M, **kw).requires_grad_()
    labels = torch.randint(0, M, (B,), generator=g)

    log_prob = (x * w).sum(-1)
    q = v * a + (z @ w)[..., None] * c
    r = reward(q, labels, kind)
    loss = generalized_pg_loss(log_prob, r, baseline)
    gw, gv = torch.autograd.grad(loss, (w, v))

    wl, vl, cl = w.tolist(), v.tolist(), c.tolist()
    want_w, want_v, want_loss = [0.0] * D, [0.0] * M, 0.0
    for b in range(B):
        qs = [[vl[m] * a[b, k, m].item() + sum(wl[d] * z[b, k, d].item() for d in range(D)) * cl[m] for m in range(M)]
              for k in range(R)]
        rs, gs = zip(*(_hand_reward(qk, int(labels[b]), kind) for qk in qs))
        mean_r = sum(rs) / R
        for k in range(R):
            adv = rs[k] - mean_r if baseline else rs[k]
            logp = sum(wl[d] * x[b, k, d].item() for d in range(D))
            want_loss += -(logp * adv + rs[k]) / (B * R)
            cg = sum(cl[m] * gs[k][m] for m in range(M))  # c · dr/dq
            for d in range(D):
                want_w[d] += -(x[b, k, d].item() * adv + z[b, k, d].item() * cg) / (B * R)
            for m in range(M):
                want_v[m] += -(a[b, k, m].item() * gs[k][m]) / (B * R)
    assert loss.item() == pytest.approx(want_loss, rel=1e-10, abs=1e-12)
    assert gw.tolist() == pytest.approx(want_w, rel=1e-9, abs=1e-12)
    assert gv.tolist() == pytest.approx(want_v, rel=1e-9, abs=1e-12)


def test_baseline_with_one_rollout_leaves_only_the_reward_term():
    w = torch.tensor([0.7], dtype=torch.float64, requires_grad=True)

    def grad(baseline):
        log_prob = (w * 3.0).view(1, 1)
        r = -(w * 2.0 - 1.0).pow(2).view(1, 1)  # r = −(2w − 1)², dr/dw = −4(2w − 1)
        return torch.autograd.grad(generalized_pg_loss(log_prob, r, baseline), w)[0]

    assert grad(True).item() == pytest.approx(4 * (2 * 0.7 - 1))
    gw = grad(False)
    r0 = -(2 * 0.7 - 1) ** 2
    assert gw.item() == pytest.approx(-(3.0 * r0 - 4 * (2 * 0.7 - 1)))
