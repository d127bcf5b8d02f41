"""Ratio consensus (agents/consensus.py): exact mean, stopping rule, node == all-nodes form, packet loss.

The all-nodes form and the lockstep simulator are agents/consensus_all.py.
"""
from __future__ import annotations

import random

import networkx as nx
import pytest
import torch
from hypothesis import HealthCheck, given, settings
from hypothesis import strategies as st

from agents.consensus import RatioConsensusNode, smallest_window
from agents.consensus_all import ConsensusResult, make_nodes, mixing_matrix, nodes_result, ratio_consensus, run_lockstep
from agents.graph import Graph, GraphError

TOL = 1e-6


# ------------------------------------------------------------------------------------ graphs


def G(n, edges):
    return Graph(n, tuple(edges), "test")


def complete(n):
    return G(n, [(i, j) for i in range(n) for j in range(n) if i != j])


def ring(n):  # undirected ring: both directions
    return G(n, {(i, (i + 1) % n) for i in range(n)} | {((i + 1) % n, i) for i in range(n)})


def directed_ring(n):
    return G(n, {(i, (i + 1) % n) for i in range(n)})


def star(n):  # hub 0, both directions
    return G(n, [(0, i) for i in range(1, n)] + [(i, 0) for i in range(1, n)])


GRAPHS = {"complete": complete, "ring": ring, "directed_ring": directed_ring, "star": star}


@st.composite
def digraphs(draw, max_n=12):
    """A random strongly connected digraph: a random Hamiltonian cycle plus random extra edges."""
    n = draw(st.integers(2, max_n))
    perm = draw(st.permutations(range(n)))
    edges = {(perm[i], perm[(i + 1) % n]) for i in range(n)}
    pairs = st.tuples(st.integers(0, n - 1), st.integers(0, n - 1)).filter(lambda e: e[0] != e[1])
    edges |= draw(st.sets(pairs, max_size=2 * n))
    seed = draw(st.integers(0, 2**31 - 1))
    return n, G(n, edges), seed


def scores(n, seed, rows=3, classes=5, dtype=torch.float64):
    """Class-score vectors q_i (softmax of random logits), shape (n, rows, classes)."""
    g = torch.Generator().manual_seed(seed)
    return torch.softmax(3 * torch.randn(n, rows, classes, generator=g, dtype=torch.float64), dim=-1).to(dtype)


def simulate(values, graph, robust=True, drop=None, **kw):
    nodes = make_nodes(values, graph, robust=robust, **kw)
    run_lockstep(nodes, drop)
    return nodes_result(nodes), nodes


def max_error(value, mean):
    return float((value.double() - mean.double()).abs().max())


# ------------------------------------------------------------------------- convergence


@pytest.mark.parametrize("dtype", [torch.float32, torch.float64])
@pytest.mark.parametrize("n", [2, 3, 5, 8])
@pytest.mark.parametrize("kind", list(GRAPHS))
def test_named_graphs_converge_to_exact_mean(kind, n, dtype):
    q = scores(n, seed=n, dtype=dtype)
    res = ratio_consensus(q, GRAPHS[kind](n), tol=TOL)
    assert isinstance(res, ConsensusResult)
    assert res.converged and 0 < res.rounds < 10_000
    assert res.rounds % n == 0  # checks happen every window = n rounds
    assert res.spread < TOL
    assert res.value.shape == q.shape and res.value.dtype == dtype
    slack = 1e-7 if dtype == torch.float32 else 1e-12  # float rounding on top of the tol guarantee
    assert max_error(res.value, q.double().mean(0)) <= TOL + slack


@settings(max_examples=60, deadline=None, suppress_health_check=[HealthCheck.too_slow])
@given(digraphs())
def test_random_strongly_connected_digraphs(graph):
    n, g, seed = graph
    q = scores(n, seed)
    mean = q.mean(0)
    res = ratio_consensus(q, g, tol=TOL)
    assert res.converged and res.rounds < 10_000
    assert max_error(res.value, mean) <= TOL + 1e-12
    # every node picks the class of the averaged scores wherever that choice is not a near tie
    top2 = mean.topk(2, dim=-1).values
    clear = (top2[..., 0] - top2[..., 1]) > 2 * TOL
    picks = res.value.argmax(-1)  # (n, rows)
    assert torch.equal(picks[:, clear], mean.argmax(-1)[clear].expand(n, -1))


def test_all_nodes_same_argmax():
    n = 8
    q = scores(n, seed=7, rows=64, classes=10)
    for kind, graph in GRAPHS.items():
        res = ratio_consensus(q, graph(n))
        picks = res.value.argmax(-1)
        assert (picks == picks[0]).all(), kind
        assert torch.equal(picks[0], q.mean(0).argmax(-1)), kind


def test_rounds_finite_and_directed_ring_slower_than_complete():
    n = 8
    q = scores(n, seed=3)
    r_complete = ratio_consensus(q, complete(n))
    r_dring = ratio_consensus(q, directed_ring(n))
    assert r_complete.converged and r_dring.converged
    assert r_complete.rounds < r_dring.rounds < 10_000
    # same with the tightest window (the diameter): 1 for complete, n - 1 for the directed ring
    t_complete = ratio_consensus(q, complete(n), window=smallest_window(complete(n)))
    t_dring = ratio_consensus(q, directed_ring(n), window=directed_ring(n).diameter())
    assert t_complete.rounds == 2  # exact after one round, certified by the check after the next
    assert t_complete.rounds < t_dring.rounds <= r_dring.rounds


def test_window_must_cover_the_diameter():
    n = 6
    q = scores(n, seed=1)
    assert directed_ring(n).diameter() == n - 1
    with pytest.raises(ValueError, match="diameter"):
        ratio_consensus(q, directed_ring(n), window=n - 2)
    res = ratio_consensus(q, directed_ring(n), window=n - 1)
    assert res.converged and res.rounds % (n - 1) == 0
    assert max_error(res.value, q.mean(0)) <= TOL


def test_one_round_is_the_column_stochastic_matrix():
    n = 5
    g = G(n, [(0, 1), (1, 2), (2, 0), (0, 3), (3, 4), (4, 0), (2, 4)])
    w = mixing_matrix(g)
    assert torch.allclose(w.sum(0), torch.ones(n, dtype=w.dtype))
    q = scores(n, seed=2, rows=1, classes=4)[:, 0]  # (n, 4)
    res = ratio_consensus(q, g, max_rounds=1)
    assert res.rounds == 1 and not res.converged
    expected = (w @ q) / (w @ torch.ones(n, 1, dtype=q.dtype))
    assert torch.allclose(res.value, expected, rtol=1e-14, atol=0)
    assert res.spread == pytest.approx(float((expected.amax(0) - expected.amin(0)).max()))


def test_max_rounds_cap_and_zero_rounds():
    n = 8
    q = scores(n, seed=4)
    res = ratio_consensus(q, directed_ring(n), max_rounds=5)
    assert res.rounds == 5 and not res.converged
    assert res.spread == pytest.approx(float((res.value.amax(0) - res.value.amin(0)).max()))
    zero = ratio_consensus(q, directed_ring(n), max_rounds=0)
    assert zero.rounds == 0 and not zero.converged and torch.equal(zero.value, q)
    nodes = make_nodes(q, directed_ring(n), max_rounds=5, robust=False)
    run_lockstep(nodes)
    assert [node.rounds for node in nodes] == [5] * n and not any(node.converged for node in nodes)
    assert torch.equal(torch.stack([node.value for node in nodes]), res.value)


def test_single_node_returns_its_value_in_zero_rounds():
    q = scores(1, seed=0)
    res = ratio_consensus(q, G(1, []))
    assert res.rounds == 0 and res.converged and res.spread == 0.0
    assert torch.equal(res.value, q)
    node = RatioConsensusNode(0, q[0], out_degree=0, in_neighbours=[], n=1)
    assert node.done and node.converged and node.rounds == 0 and node.advance()
    assert torch.equal(node.value, q[0])


@pytest.mark.parametrize("shape", [(), (7,), (2, 3, 4)])
def test_any_value_shape(shape):
    n = 4
    g = torch.Generator().manual_seed(0)
    q = torch.randn((n,) + shape, generator=g, dtype=torch.float64)
    res = ratio_consensus(q, ring(n))
    assert res.converged and res.value.shape == q.shape
    assert max_error(res.value, q.mean(0)) <= TOL
    sim, _ = simulate(q, ring(n))
    assert sim.rounds == res.rounds and torch.allclose(sim.value, res.value, rtol=1e-12, atol=1e-14)


# ------------------------------------------------------------------- vectorized == nodes


@settings(max_examples=25, deadline=None, suppress_health_check=[HealthCheck.too_slow])
@given(digraphs(max_n=10))
def test_vectorized_equals_node_simulation_float64(graph):
    n, g, seed = graph
    q = scores(n, seed)
    res = ratio_consensus(q, g)
    plain, plain_nodes = simulate(q, g, robust=False)
    assert [node.rounds for node in plain_nodes] == [res.rounds] * n
    assert torch.equal(plain.value, res.value)  # same float operations in the same order
    robust, robust_nodes = simulate(q, g, robust=True)
    assert [node.rounds for node in robust_nodes] == [res.rounds] * n
    assert all(node.converged for node in robust_nodes)
    assert torch.allclose(robust.value, res.value, rtol=1e-10, atol=1e-13)


@pytest.mark.parametrize("n", [2, 5, 8, 12])
@pytest.mark.parametrize("kind", list(GRAPHS))
def test_vectorized_equals_node_simulation_float32(kind, n):
    q = scores(n, seed=10 + n, rows=4, classes=10, dtype=torch.float32)
    g = GRAPHS[kind](n)
    res = ratio_consensus(q, g)
    assert res.converged
    for robust in (False, True):
        sim, nodes = simulate(q, g, robust=robust)
        assert [node.rounds for node in nodes] == [res.rounds] * n
        assert sim.value.dtype == torch.float32
        assert torch.allclose(sim.value, res.value, rtol=1e-6, atol=0)
        if not robust:
            assert torch.equal(sim.value, res.value)


def test_asynchronous_bus_order_gives_the_same_floats():
    """Nodes that wait for all in-neighbours but see payloads in random order, some a round early."""
    n = 7
    g = G(n, set(directed_ring(n).edges) | {(0, 3), (4, 1), (2, 6), (5, 0)})
    q = scores(n, seed=5)
    res = ratio_consensus(q, g)
    nodes = make_nodes(q, g)
    outs = {j: [] for j in range(n)}
    for src, dst in g.edges:
        outs[src].append(dst)
    rng = random.Random(0)
    queue = [(j, nodes[j].outgoing()) for j in range(n)]  # round-0 payloads
    early = 0
    while not all(node.done for node in nodes):
        if queue:
            src, payload = queue.pop(rng.randrange(len(queue)))
            for dst in outs[src]:
                early += payload["round"] > nodes[dst].rounds
                nodes[dst].receive(src, payload)
        ready = [node for node in nodes if not node.done and not node.missing()]
        rng.shuffle(ready)
        for node in ready[:1]:
            if not node.advance():
                queue.append((node.node, node.outgoing()))
    assert early > 0  # the test did exercise payloads from a round ahead
    assert [node.rounds for node in nodes] == [res.rounds] * n
    assert torch.allclose(torch.stack([node.value for node in nodes]), res.value, rtol=1e-10, atol=1e-13)


# ------------------------------------------------------------------------------ packet loss


def lossy(p, seed, until=None):
    """drop(src, dst, round): lose each payload with probability p (only rounds < until if given)."""
    rng = random.Random(seed)
    stats = {"dropped": 0}

    def drop(src, dst, k):
        if until is not None and k >= until:
            return False
        lost = rng.random() < p
        stats["dropped"] += lost
        return lost

    return drop, stats


LOSS_GRAPHS = [("complete", 5), ("ring", 6), ("directed_ring", 6), ("star", 7), ("ring", 10), ("directed_ring", 4)]


@pytest.mark.parametrize("kind,n", LOSS_GRAPHS)
def test_robust_form_recovers_lost_packets(kind, n):
    q = scores(n, seed=20 + n)
    mean = q.mean(0)
    g = GRAPHS[kind](n)
    drop, stats = lossy(0.3, seed=n, until=5 * n)  # 30 % loss for the first 5n rounds, then none
    res, nodes = simulate(q, g, robust=True, drop=drop)
    assert stats["dropped"] > 0
    assert all(node.converged for node in nodes)
    assert max_error(res.value, mean) <= TOL + 1e-12
    # the plain form loses the mass of every dropped payload: it agrees, but not on the mean
    drop, _ = lossy(0.3, seed=n, until=5 * n)
    plain, _ = simulate(q, g, robust=False, drop=drop)
    assert max_error(plain.value, mean) > 1e-3


@pytest.mark.parametrize("kind", list(GRAPHS))
def test_robust_form_under_permanent_loss_small_graph(kind):
    n = 3
    q = scores(n, seed=30)
    drop, stats = lossy(0.3, seed=1)
    res, nodes = simulate(q, GRAPHS[kind](n), robust=True, drop=drop)
    assert stats["dropped"] > 0
    assert all(node.converged for node in nodes)  # certified in a window without loss
    assert max_error(res.value, q.mean(0)) <= TOL + 1e-12


@settings(max_examples=15, deadline=None, suppress_health_check=[HealthCheck.too_slow])
@given(digraphs(max_n=8), st.integers(0, 2**31 - 1))
def test_loss_never_causes_a_wrong_stop(graph, loss_seed):
    """Whatever is lost, a node that stops converged holds the mean within tol."""
    n, g, seed = graph
    q = scores(n, seed)
    drop, _ = lossy(0.3, seed=loss_seed, until=6 * n)
    res, nodes = simulate(q, g, robust=True, drop=drop, max_rounds=3000)
    for node in nodes:
        if node.converged:
            assert max_error(node.value, q.mean(0)) <= TOL + 1e-12
    assert all(node.converged for node in nodes)


# --------------------------------------------------------------------- connectivity, errors


def test_not_strongly_connected_raises():
    n = 4
    g = G(n, [(0, 1), (1, 0), (2, 3), (3, 2), (1, 2)])  # {0,1} -> {2,3}, nothing back
    assert not g.is_strongly_connected()
    q = scores(n, seed=0)
    with pytest.raises(ValueError, match="strongly connected"):
        ratio_consensus(q, g)
    with pytest.raises(ValueError):
        g.diameter()
    with pytest.raises(GraphError, match="strongly connected"):
        smallest_window(g)
    # nodes cannot check connectivity themselves: run anyway, they do not all reach the mean
    res, _ = simulate(q, g, max_rounds=2000)
    errors = (res.value - q.mean(0)).abs().flatten(1).amax(1)
    assert (errors > 1e-3).any()


@settings(max_examples=60, deadline=None)
@given(st.integers(1, 8), st.sets(st.tuples(st.integers(0, 7), st.integers(0, 7)), max_size=30))
def test_connectivity_and_diameter_match_networkx(n, pairs):
    edges = sorted((a, b) for a, b in pairs if a != b and a < n and b < n)
    g = nx.DiGraph()
    g.add_nodes_from(range(n))
    g.add_edges_from(edges)
    assert G(n, edges).is_strongly_connected() == nx.is_strongly_connected(g)
    if nx.is_strongly_connected(g):
        assert G(n, edges).diameter() == nx.diameter(g)
        assert smallest_window(G(n, edges)) == max(1, nx.diameter(g))


def test_input_validation():
    q = scores(3, seed=0)
    e = list(directed_ring(3).edges)
    with pytest.raises(TypeError):
        ratio_consensus(q.to(torch.int64), G(3, e))
    with pytest.raises(ValueError):
        ratio_consensus(q, directed_ring(4))  # values.shape[0] != n
    with pytest.raises(ValueError, match="self-loop"):  # the Graph refuses the edges
        ratio_consensus(q, G(3, e + [(1, 1)]))
    with pytest.raises(ValueError, match="duplicate"):
        ratio_consensus(q, G(3, e + [(0, 1)]))
    with pytest.raises(ValueError):
        ratio_consensus(q, G(3, [(0, 1), (1, 2), (2, 3)]))
    bad = q.clone()
    bad[1, 0, 0] = float("nan")
    with pytest.raises(ValueError, match="finite"):
        ratio_consensus(bad, G(3, e))
    with pytest.raises(ValueError):
        RatioConsensusNode(0, q[0], out_degree=1, in_neighbours=[2])  # neither window nor n
    with pytest.raises(ValueError):
        RatioConsensusNode(0, q[0], out_degree=0, in_neighbours=[2], n=3)


def test_node_receive_protocol():
    n = 3
    q = scores(n, seed=0)
    nodes = make_nodes(q, complete(n))
    a, b, c = nodes
    assert a.in_neighbours == (1, 2) and a.missing() == [1, 2]
    with pytest.raises(ValueError):
        a.receive(0, a.outgoing())  # not its own in-neighbour
    with pytest.raises(ValueError):
        a.receive(7, b.outgoing())
    with pytest.raises(ValueError):
        a.receive(1, {**b.outgoing(), "sigma_y": torch.zeros(2)})
    round0 = [node.outgoing() for node in nodes]
    pb = round0[1]
    a.receive(1, pb)
    a.receive(1, c.outgoing())  # a duplicate for round 0 from sender 1: ignored, the first one stays
    assert a.missing() == [2]
    a.receive(2, c.outgoing())
    assert a.missing() == []
    for node in (b, c):  # b and c hear everyone for round 0 and move on to round 1
        for src in node.in_neighbours:
            node.receive(src, round0[src])
        node.advance()
    b_next = b.outgoing()
    assert b_next["round"] == 1
    a.receive(1, b_next)  # a round early: kept for round 1
    a.advance()
    assert a.rounds == 1 and a.missing() == [2]
    a.receive(1, pb)  # stale round-0 payload: ignored
    assert a.missing() == [2]
    # the result of this hand-driven run matches the vectorized one after one round
    one = ratio_consensus(q, complete(n), max_rounds=1)
    assert torch.allclose(torch.stack([x.value for x in nodes]), one.value, rtol=1e-14, atol=0)
