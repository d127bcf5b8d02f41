"""Exact consensus (agents/exact_consensus.py): the evaluator's bits, rounds within the diameter,
faults that change nothing, lossy links, the receive() checks, the payload's size.

The all-nodes drivers and the fault injector are agents/exact_all.py.
"""
from __future__ import annotations

import math

import msgpack
import pytest
import torch
from hypothesis import HealthCheck, given, settings
from hypothesis import strategies as st

from agents.exact_consensus import FLAGS, ExactConsensusNode, payload_bytes, same_bits, stack_records, team_mean, team_of
from agents.graph import Graph, load_graph
from bus.wire import encode_tensor
from agents.exact_all import Faults, in_eccentricity, make_exact_nodes, run_exact


def G(n, edges):
    return Graph(n, tuple(sorted(set(edges))), "test")


def directed_ring(n):
    return G(n, {(i, (i + 1) % n) for i in range(n)})


@st.composite
def digraphs(draw, max_n=12):
    """A random strongly connected digraph: a random Hamiltonian cycle plus random extra edges."""
    n = draw(st.integers(1, max_n))
    perm = draw(st.permutations(range(n)))
    edges = {(perm[i], perm[(i + 1) % n]) for i in range(n) if n > 1}
    pairs = st.tuples(st.integers(0, n - 1), st.integers(0, n - 1)).filter(lambda e: e[0] != e[1])
    edges |= draw(st.sets(pairs, max_size=2 * n)) if n > 1 else set()
    return G(n, edges), draw(st.integers(0, 2**31 - 1))


def batch(n, seed, B=4, R=2, M=10, dtype=torch.float32):
    """The evaluator's q (B, R, N, M) and the nodes' values (N, B·R, M), each row its own copy."""
    g = torch.Generator().manual_seed(seed)
    q = torch.softmax(3 * torch.randn(B, R, n, M, generator=g, dtype=torch.float64), -1).to(dtype)
    values = torch.stack([q[:, :, i].reshape(B * R, M).clone() for i in range(n)])
    return q, values


def evaluator(q):
    """learner/rollout.py's q̄, as (B·R, M)."""
    B, R, _, M = q.shape
    return q.mean(dim=2).reshape(B * R, M)


def assert_all_exact(nodes, q):
    want = evaluator(q)
    for node in nodes:
        assert node.done and node.converged and node.spread == 0.0 and node.held == len(nodes)
        assert same_bits(node.value, want), node.node
        assert torch.equal(node.classes, want.argmax(-1))


# ------------------------------------------------------------------- team_mean == evaluator


@pytest.mark.parametrize("dtype", [torch.float32, torch.float64])
@pytest.mark.parametrize("n", list(range(1, 18)) + [31, 32, 33, 64, 100, 127, 128, 129, 255, 256])
def test_team_mean_has_the_evaluators_bits(n, dtype):
    for (B, R, M), rows in (((64, 1, 10), slice(None)), ((32, 4, 10), slice(5, 70)), ((3, 7, 17), [0, 20, 9]),
                            ((1, 1, 3), slice(None))):
        g = torch.Generator().manual_seed(n * 100 + B)
        q = torch.softmax(torch.randn(B, R, n, M, generator=g), -1).to(dtype)
        want = evaluator(q)[rows]
        flat = q.reshape(B * R, n, M)
        records = {i: flat[rows, i].clone() for i in range(n)}  # each agent's own rows, in its own tensor
        assert same_bits(team_mean(stack_records(records, range(n))), want), (B, R, M, rows)
        agent_major = torch.stack([records[i] for i in range(n)])  # (N, G, M), as a node stores them
        assert same_bits(team_mean(team_of(agent_major)), want), (B, R, M, rows)


def test_a_left_to_right_sum_is_not_the_evaluators_mean():
    q = torch.softmax(torch.randn(64, 1, 8, 10, generator=torch.Generator().manual_seed(0)), -1)
    acc = q[:, 0, 0]
    for i in range(1, 8):
        acc = acc + q[:, 0, i]
    assert not same_bits(acc / 8, q.mean(dim=2)[:, 0])  # why team_mean stacks and reduces over a dim


def test_same_bits_tells_signed_zeros_apart():
    assert torch.equal(torch.tensor([0.0]), torch.tensor([-0.0]))
    assert not same_bits(torch.tensor([0.0]), torch.tensor([-0.0]))


# ------------------------------------------------------------------------ plain lockstep


def test_directed_ring_of_16_in_15_rounds():
    q, values = batch(16, seed=1)
    graph = directed_ring(16)
    nodes = make_exact_nodes(values, graph)
    run = run_exact(nodes, graph)
    assert [node.rounds for node in nodes] == [15] * 16  # ratio consensus: 688 (docs/CONSENSUS.md)
    assert run.rejected == 0 and run.records == 16 * 15  # each record once per edge; nobody reads round 15's
    assert_all_exact(nodes, q)


@pytest.mark.parametrize("seed", [1, 2, 3])
def test_random_digraph_of_64_within_its_diameter(seed):
    graph = load_graph(f"random:p=0.05,seed={seed}", 64)
    q, values = batch(64, seed=seed)
    nodes = make_exact_nodes(values, graph)
    run_exact(nodes, graph)
    assert [node.rounds for node in nodes] == [in_eccentricity(graph, j) for j in range(64)]
    assert max(node.rounds for node in nodes) == graph.diameter()  # <= diameter + 1
    assert_all_exact(nodes, q)


@settings(max_examples=40, deadline=None, suppress_health_check=[HealthCheck.too_slow])
@given(digraphs(), st.sampled_from([torch.float32, torch.float64]))
def test_random_digraphs_each_node_stops_at_its_in_eccentricity(drawn, dtype):
    graph, seed = drawn
    q, values = batch(graph.n, seed, B=3, R=1, M=4, dtype=dtype)
    nodes = make_exact_nodes(values, graph)
    run = run_exact(nodes, graph)
    assert [node.rounds for node in nodes] == [in_eccentricity(graph, j) for j in range(graph.n)]
    assert run.records <= graph.n**2 and run.rejected == 0  # each node sends each record at most once
    assert_all_exact(nodes, q)


@settings(max_examples=30, deadline=None, suppress_health_check=[HealthCheck.too_slow])
@given(digraphs(max_n=10), st.integers(0, 2**31 - 1))
def test_duplicates_replays_delays_change_nothing(drawn, fault_seed):
    graph, seed = drawn
    q, values = batch(graph.n, seed, B=2, R=2, M=3)
    faults = Faults(duplicate=0.3, replay=0.3, delay=3, seed=fault_seed)
    nodes = make_exact_nodes(values, graph)
    run = run_exact(nodes, graph, faults)
    assert [node.rounds for node in nodes] == [in_eccentricity(graph, j) for j in range(graph.n)]
    assert run.rejected == 0
    assert_all_exact(nodes, q)


def test_fixed_rounds_rule_would_take_the_diameter_everywhere():
    """The choice of docs: stopping once all N are held is never later than running D rounds."""
    graph = load_graph("random:p=0.05,seed=4", 64)
    ecc = [in_eccentricity(graph, j) for j in range(64)]
    assert max(ecc) == graph.diameter() and sum(ecc) < 64 * graph.diameter()


# ----------------------------------------------------------------------------- lossy links


def test_cumulative_without_loss_takes_the_plain_rounds():
    graph = load_graph("random:p=0.05,seed=1", 64)
    q, values = batch(64, seed=5)
    nodes = make_exact_nodes(values, graph, cumulative=True)
    run_exact(nodes, graph)
    assert [node.rounds for node in nodes] == [in_eccentricity(graph, j) for j in range(64)]
    assert_all_exact(nodes, q)


@pytest.mark.parametrize("drop", [0.1, 0.3])
@pytest.mark.parametrize("name", ["ring16", "random64"])
def test_drops_delay_but_every_node_ends_exact(name, drop):
    graph = directed_ring(16) if name == "ring16" else load_graph("random:p=0.05,seed=2", 64)
    q, values = batch(graph.n, seed=7)
    for seed in range(3):
        nodes = make_exact_nodes(values, graph, cumulative=True, max_rounds=2_000)
        faults = Faults(drop=drop, duplicate=0.1, replay=0.1, delay=1, seed=seed)
        run = run_exact(nodes, graph, faults)
        assert run.rejected == 0
        assert_all_exact(nodes, q)
        assert max(node.rounds for node in nodes) >= graph.diameter()
        for node in nodes:  # lingering stops on the out-neighbours' done bits, or at LINGER
            assert node.finished and (node.lingered <= node.linger)


@pytest.mark.parametrize("copies", [1, 3])
def test_lingering_ends_when_every_node_is_known_done(copies):
    graph = directed_ring(4)
    _, values = batch(4, seed=0)
    nodes = make_exact_nodes(values, graph, cumulative=True, copies=copies)
    run_exact(nodes, graph)
    # every node is done after 3 rounds; the done bits then travel 3 hops to fill every mask, which
    # each node then publishes `copies` times
    assert [(node.rounds, node.lingered, node.finished) for node in nodes] == [(3, 2 + copies, True)] * 4
    assert all(bool(node.done_mask.all()) and node.outgoing()["last"] for node in nodes)
    capped = make_exact_nodes(values, graph, cumulative=True, linger=1)
    run_exact(capped, graph)
    assert [node.lingered for node in capped] == [1] * 4 and all(node.converged for node in capped)


@pytest.mark.parametrize("outs", [True, False])
def test_known_done_out_neighbours_get_the_mask_only(outs):
    graph = load_graph("random:p=0.05,seed=3", 64)
    q, values = batch(64, seed=1, B=1, R=1, M=2)
    nodes = make_exact_nodes(values, graph, cumulative=True, outs=outs)
    run_exact(nodes, graph)
    assert_all_exact(nodes, q)
    assert all(node.finished and bool(node.done_mask.all()) for node in nodes)  # the mask, not the cap
    for node in nodes:
        assert len(node.outgoing()["agents"]) == (0 if outs else 64)


def test_a_finished_node_is_not_waited_for():
    graph = directed_ring(3)
    _, values = batch(3, seed=5, B=1, R=1, M=2)
    n1 = make_exact_nodes(values, graph, cumulative=True)[1]
    last = {"round": 7, "agents": torch.arange(3), "q": values.clone(), "held": torch.ones(3, dtype=FLAGS),
            "done_mask": torch.ones(3, dtype=FLAGS), "done": True, "last": True}
    assert n1.missing() == [0]
    n1.receive(0, last)
    assert n1.missing() == [] and n1.advance()
    for _ in range(n1.copies - 1):  # the full mask goes out `copies` times, no waiting for the stopped 0
        assert n1.missing() == [] and not n1.finished and not n1.outgoing()["last"]
        n1.advance()
    assert n1.finished and n1.outgoing()["last"] and n1.missing() == []


def test_a_cut_off_node_stops_unconverged_at_max_rounds():
    graph = directed_ring(4)
    _, values = batch(4, seed=0)
    nodes = make_exact_nodes(values, graph, cumulative=True, max_rounds=30)
    for _ in range(40):  # node 2 never hears node 1
        for node in nodes:
            if node.node != 1:
                nodes[(node.node + 1) % 4].receive(node.node, node.outgoing())
            node.advance()
    assert not nodes[2].converged and nodes[2].done and nodes[2].rounds == 30 and nodes[2].spread == math.inf
    assert nodes[2].held == 1 and same_bits(nodes[2].value, values[2])
    assert nodes[3].held == 2 and nodes[3].done and not nodes[3].converged


def test_plain_round_cap_below_the_diameter():
    graph = directed_ring(6)
    _, values = batch(6, seed=2)
    nodes = make_exact_nodes(values, graph, rounds_needed=3)
    run_exact(nodes, graph)
    for node in nodes:
        assert node.done and not node.converged and node.rounds == 3 and node.held == 4
        held = [(node.node - d) % 6 for d in range(4)]
        assert same_bits(node.value, team_mean(stack_records(dict(enumerate(values)), sorted(held))))


# --------------------------------------------------------------------------- one node's rules


def three():
    """0 -> 1 -> 2 -> 0 plus 2 -> 1: node 1 hears 0 and 2."""
    graph = G(3, [(0, 1), (1, 2), (2, 0), (2, 1)])
    q, values = batch(3, seed=3, B=2, R=1, M=4)
    return graph, values, make_exact_nodes(values, graph)


def test_a_single_node_is_done_in_zero_rounds():
    value = torch.rand(5, 3)
    for cumulative in (False, True):
        node = ExactConsensusNode(0, value, [], 1, cumulative=cumulative)
        assert node.done and node.finished and node.converged and node.rounds == 0 and node.advance()
        assert same_bits(node.value, value) and node.missing() == []


def test_receive_waits_for_each_in_neighbour_and_keeps_later_rounds():
    graph = G(4, [(0, 1), (1, 2), (2, 3), (3, 0), (3, 1)])  # node 1 hears 0 and 3; 2 is two hops away
    q, values = batch(4, seed=3, B=2, R=1, M=4)
    nodes = make_exact_nodes(values, graph)
    n1, p0, p3 = nodes[1], nodes[0].outgoing(), nodes[3].outgoing()
    assert n1.missing() == [0, 3]
    n1.receive(0, p0)
    n1.receive(0, p0)  # a duplicate
    assert n1.missing() == [3]
    nodes[3].receive(2, nodes[2].outgoing())
    nodes[3].advance()
    n1.receive(3, nodes[3].outgoing())  # round 1, a round early: kept
    assert n1.missing() == [3]
    n1.receive(3, p3)
    assert n1.missing() == [] and not n1.advance() and n1.held == 3
    assert n1.missing() == [0]  # 3's round 1 is there
    n1.receive(0, p0)  # stale
    assert n1.missing() == [0]
    nodes[0].receive(3, p3)
    nodes[0].advance()
    n1.receive(0, nodes[0].outgoing())
    assert n1.missing() == [] and n1.advance() and n1.rounds == 2
    assert same_bits(n1.value, evaluator(q))


@pytest.mark.parametrize("fault", ["sender", "ids", "repeat", "shape", "dtype", "nan", "conflict", "zero",
                                   "field", "flags", "held", "round"])
def test_receive_rejects_bad_payloads(fault):
    _, values, nodes = three()
    n1, good = nodes[1], nodes[0].outgoing()
    sender, p = 0, dict(good)
    if fault == "sender":
        sender = 1
    elif fault == "ids":
        p["agents"] = torch.tensor([3])
    elif fault == "repeat":
        p.update(agents=torch.tensor([0, 0]), q=values[0].expand(2, -1, -1))
    elif fault == "shape":
        p["q"] = values[0][None, :, :3]
    elif fault == "dtype":
        p["q"] = p["q"].double()
    elif fault == "nan":
        p["q"] = torch.full_like(p["q"], math.nan)
    elif fault == "conflict":  # agent 1's own record, other bits
        p.update(agents=torch.tensor([1]), q=values[1][None] + 1e-7, held=torch.ones(3, dtype=FLAGS))
    elif fault == "zero":
        n1 = ExactConsensusNode(1, torch.zeros(2, 2), [0], 2)
        p = {**good, "q": -torch.zeros(1, 2, 2), "held": torch.tensor([1, 1], dtype=FLAGS),
             "done_mask": torch.zeros(2, dtype=FLAGS), "agents": torch.tensor([1])}
    elif fault == "field":
        del p["held"]
    elif fault == "flags":
        p["done_mask"] = torch.full((3,), 2, dtype=FLAGS)
    elif fault == "held":
        p["held"] = torch.zeros(3, dtype=FLAGS)
    elif fault == "round":
        p["round"] = -1
    with pytest.raises(ValueError):
        n1.receive(sender, p)
    if fault == "zero":
        return
    n1.receive(0, good)  # nothing of the bad one was kept
    assert n1.missing() == [2]


def test_a_conflict_with_a_record_not_yet_merged_is_also_rejected():
    _, values, nodes = three()
    n1 = nodes[1]
    n1.receive(0, nodes[0].outgoing())
    bad = {**nodes[0].outgoing(), "q": values[0][None] * 0.5}
    with pytest.raises(ValueError, match="conflicts"):
        n1.receive(2, {**bad, "held": torch.tensor([1, 0, 1], dtype=FLAGS)})


def test_done_payload_stands_for_the_senders_later_rounds():
    graph = G(3, [(0, 1), (1, 0), (1, 2), (2, 1), (0, 2)])  # node 2 hears 0 and 1
    q, values = batch(3, seed=4, B=1, R=2, M=3)
    nodes = make_exact_nodes(values, graph)
    run = run_exact(nodes, graph)
    assert [node.rounds for node in nodes] == [2, 1, 1] and run.rejected == 0
    assert_all_exact(nodes, q)
    final = nodes[2].outgoing()  # published once after round 1: what it learned in round 1
    assert final["done"] and final["round"] == 1 and final["agents"].tolist() == [0, 1]
    # a done payload of round 0 satisfies the wait for that sender in round 1, 2, ...
    n1 = ExactConsensusNode(1, values[1], [0, 2], 3, rounds_needed=5)
    done0 = {**nodes[0].outgoing(), "round": 0, "done": True, "last": True, "agents": torch.tensor([0]),
             "q": values[0][None]}
    n1.receive(0, done0)
    n1.receive(2, {**done0, "done": False, "last": False, "agents": torch.tensor([], dtype=torch.int64), "q": values[0][None][:0]})
    assert n1.missing() == [] and not n1.advance() and n1.missing() == [2]


def test_cumulative_keeps_each_senders_newest_payload():
    graph = directed_ring(3)
    _, values = batch(3, seed=5, B=1, R=1, M=2)
    nodes = make_exact_nodes(values, graph, cumulative=True)
    old = nodes[0].outgoing()
    nodes[0].receive(2, nodes[2].outgoing())
    nodes[0].advance()
    newer = nodes[0].outgoing()
    assert newer["agents"].tolist() == [0, 2] and newer["round"] == 1
    nodes[1].receive(0, newer)
    nodes[1].receive(0, old)  # stale after a newer one: ignored
    assert nodes[1].missing() == [] and nodes[1].advance()  # 0's newer payload brought 2's record
    assert nodes[1].converged and nodes[1].outgoing()["done"] and int(nodes[1].done_mask[1]) == 1


# ------------------------------------------------------------------------------- payload size


@pytest.mark.parametrize("cumulative", [False, True])
def test_payload_bytes_is_the_encoded_size(cumulative):
    graph = directed_ring(5)
    _, values = batch(5, seed=6, B=3, R=2, M=7)
    nodes = make_exact_nodes(values, graph, cumulative=cumulative)
    for _ in range(3):
        for j, node in enumerate(nodes):
            nodes[(j + 1) % 5].receive(j, node.outgoing())
        for node in nodes:
            node.advance()
    p = nodes[0].outgoing()
    wire = {"kind": "consensus_exact", "v": 1, "run": "run", "sender": 0, "batch": 0, "round": 0,
            **{k: encode_tensor(v) if isinstance(v, torch.Tensor) else v for k, v in p.items() if k != "round"}}
    assert len(msgpack.packb(wire, use_bin_type=True)) == payload_bytes(len(p["agents"]), 6, 7, 5)


def test_payload_bytes_at_256_agents():
    assert payload_bytes(1, 64, 10, 256) == 3_294
    assert payload_bytes(256, 64, 10, 256) == 658_141
    grown = payload_bytes(256, 64, 10, 256) - payload_bytes(0, 64, 10, 256) - 256 * (4 * 64 * 10 + 8)
    assert 0 <= grown <= 16  # msgpack's longer length headers for the bigger bins
