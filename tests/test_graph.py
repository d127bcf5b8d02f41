"""Communication graphs: built-ins, both file formats, every validation rule, the mixing matrices."""
from __future__ import annotations

import json
from pathlib import Path

import networkx as nx
import pytest
import torch
from hypothesis import given, settings
from hypothesis import strategies as st

from agents.graph import BUILTINS, Graph, GraphError, builtin_graph, load_graph

EXAMPLES = Path(__file__).resolve().parents[1] / "deploy" / "graphs"


def both(*pairs):
    return tuple(sorted({e for s, d in pairs for e in ((s, d), (d, s))}))


def write(tmp_path: Path, name: str, text: str) -> str:
    p = tmp_path / name
    p.write_text(text)
    return str(p)


def wjson(tmp_path: Path, data, name: str = "g.json") -> str:
    return write(tmp_path, name, data if isinstance(data, str) else json.dumps(data))


def error(spec: str, *words: str, **kw) -> str:
    """Load spec expecting a GraphError; check it is one line naming the spec and every word."""
    with pytest.raises(GraphError) as info:
        load_graph(spec, **kw)
    msg = str(info.value)
    assert "\n" not in msg
    assert msg.startswith(spec + ": "), msg
    for w in words:
        assert w in msg, msg
    return msg


# ---------------------------------------------------------------------------------------------
# Built-ins


def test_complete():
    assert builtin_graph("complete", 3).edges == ((0, 1), (0, 2), (1, 0), (1, 2), (2, 0), (2, 1))


def test_ring():
    assert builtin_graph("ring", 4).edges == both((0, 1), (1, 2), (2, 3), (3, 0))
    assert builtin_graph("ring", 3).edges == both((0, 1), (1, 2), (2, 0))


def test_directed_ring():
    assert builtin_graph("directed-ring", 4).edges == ((0, 1), (1, 2), (2, 3), (3, 0))


def test_star():
    assert builtin_graph("star", 4).edges == both((0, 1), (0, 2), (0, 3))


def test_line():
    assert builtin_graph("line", 4).edges == both((0, 1), (1, 2), (2, 3))


@pytest.mark.parametrize("name", BUILTINS)
def test_two_agents_talk_both_ways(name):
    assert builtin_graph(name, 2).edges == ((0, 1), (1, 0))


@pytest.mark.parametrize("name", BUILTINS)
def test_lone_agent(name):
    g = load_graph(name, agents=1)
    assert (g.n, g.edges) == (1, ())
    assert g.is_strongly_connected()
    assert g.mix_matrix().tolist() == [[0.0]]
    assert g.local_mix(0).shape == (1, 0)


@pytest.mark.parametrize("name", BUILTINS)
@pytest.mark.parametrize("n", [2, 3, 5, 8])
def test_builtins_strongly_connected(name, n):
    g = load_graph(name, agents=n)
    assert g.n == n and g.is_strongly_connected()


def test_random_strong_and_deterministic():
    for seed in range(200):
        for n in (3, 6):
            g = builtin_graph("random", n, seed=seed, p=0.1)
            assert g.is_strongly_connected(), (seed, n)
            assert g == builtin_graph("random", n, seed=seed, p=0.1)
    assert len({builtin_graph("random", 6, seed=s).edges for s in range(20)}) > 1


def test_random_p_extremes():
    assert builtin_graph("random", 5, seed=1, p=1.0).edges == builtin_graph("complete", 5).edges
    assert len(builtin_graph("random", 5, seed=1, p=0.0).edges) == 5  # just the cycle


def test_random_spec_parameters():
    g = load_graph("random:p=0.5,seed=3", agents=6)
    assert g == builtin_graph("random", 6, seed=3, p=0.5)
    assert g.source == "random:p=0.5,seed=3"
    assert load_graph(g.source, agents=6) == g
    assert load_graph("random:seed=3", agents=6) == builtin_graph("random", 6, seed=3)
    assert load_graph("random", agents=6) == builtin_graph("random", 6)


@pytest.mark.parametrize(
    "spec, words",
    [
        ("random:seed=x", ["seed", "integer"]),
        ("random:p=2", ["p", "[0, 1]"]),
        ("random:p=nan", ["p", "[0, 1]"]),
        ("random:q=1", ["unknown parameter", "'q'"]),
        ("random:seed", ["bad parameter"]),
        ("random:seed=1,seed=2", ["twice"]),
        ("ring:seed=1", ["takes no parameters"]),
    ],
)
def test_bad_builtin_spec(spec, words):
    error(spec, *words, agents=4)


def test_builtin_needs_agents():
    error("ring", "--agents")


def test_builtin_zero_agents():
    error("ring", "at least 1", agents=0)
    error("random:seed=3", "at least 1", agents=0)


def test_unknown_builtin_name():
    with pytest.raises(GraphError, match="^hexagon: unknown built-in"):
        builtin_graph("hexagon", 4)


# ---------------------------------------------------------------------------------------------
# Files


def test_json_count(tmp_path):
    g = load_graph(wjson(tmp_path, {"nodes": 3, "edges": [[0, 1], [1, 2], [2, 0]]}))
    assert (g.n, g.edges) == (3, ((0, 1), (1, 2), (2, 0)))
    assert g.source == str(tmp_path / "g.json")


def test_json_node_list_name_undirected(tmp_path):
    spec = wjson(tmp_path, {"name": "p3", "nodes": [2, 0, 1], "directed": False, "edges": [[0, 1], [1, 2]]})
    assert load_graph(spec).edges == both((0, 1), (1, 2))


def test_json_lone_agent(tmp_path):
    g = load_graph(wjson(tmp_path, {"nodes": 1, "edges": []}), agents=1)
    assert (g.n, g.edges) == (1, ())


def test_json_by_content(tmp_path):
    assert load_graph(write(tmp_path, "g.graph", '{"nodes": 2, "edges": [[0, 1], [1, 0]]}')).n == 2


def test_edgelist(tmp_path):
    text = "# a comment\n\n0 1\n1 2 {}\n2 0 {'weight': 2.5}  # trailing comment\n  2 1 7\n"
    g = load_graph(write(tmp_path, "g.edgelist", text))
    assert (g.n, g.edges) == (3, ((0, 1), (1, 2), (2, 0), (2, 1)))


def test_edgelist_networkx_roundtrip(tmp_path):
    h = nx.gnp_random_graph(7, 0.5, seed=2, directed=True)
    h.add_edges_from((i, (i + 1) % 7) for i in range(7))
    p = tmp_path / "nx.txt"
    nx.write_edgelist(h, p)
    assert load_graph(str(p)).edges == tuple(sorted(h.edges))


def test_to_json_roundtrip(tmp_path):
    g = builtin_graph("random", 6, seed=5)
    back = load_graph(wjson(tmp_path, g.to_json()))
    assert (back.n, back.edges) == (g.n, g.edges)
    json.loads(builtin_graph("ring", 1).to_json())


@pytest.mark.parametrize("path", sorted(EXAMPLES.iterdir()), ids=lambda p: p.name)
def test_example_files_load(path):
    g = load_graph(str(path))
    assert g.is_strongly_connected()


def test_example_files_present():
    names = {p.name for p in EXAMPLES.iterdir()}
    assert {"ring4.json", "directed_ring8.json", "complete3.edgelist", "star5.json", "irregular6.edgelist"} <= names
    assert load_graph(str(EXAMPLES / "ring4.json"), agents=4).edges == builtin_graph("ring", 4).edges
    assert load_graph(str(EXAMPLES / "directed_ring8.json"), agents=8).edges == builtin_graph("directed-ring", 8).edges
    assert load_graph(str(EXAMPLES / "complete3.edgelist"), agents=3).edges == builtin_graph("complete", 3).edges
    assert load_graph(str(EXAMPLES / "star5.json"), agents=5).edges == builtin_graph("star", 5).edges
    g = load_graph(str(EXAMPLES / "irregular6.edgelist"), agents=6)
    assert len({g.in_degree(i) for i in range(6)}) > 1 and len({g.out_degree(i) for i in range(6)}) > 1


# ---------------------------------------------------------------------------------------------
# Validation: every message names the file and the problem


def test_file_not_found(tmp_path):
    error(str(tmp_path / "nope.json"), "file not found")


def test_directory(tmp_path):
    error(str(tmp_path), "directory")


def test_not_utf8(tmp_path):
    p = tmp_path / "g.edgelist"
    p.write_bytes(b"\xff\xfe\x00 1\n")
    error(str(p), "cannot read")


@pytest.mark.parametrize(
    "data, words",
    [
        ('{"nodes": 3, "edges": [[0, 1]', ["malformed JSON"]),
        ("[[0, 1]]", ["top level must be an object"]),
        ({"edges": []}, ["missing key 'nodes'"]),
        ({"nodes": 2}, ["missing key 'edges'"]),
        ({"nodes": 2, "edge": [], "edges": []}, ["unknown key", "'edge'"]),
        ({"nodes": "3", "edges": []}, ["'nodes' must be"]),
        ({"nodes": 2.0, "edges": []}, ["'nodes' must be"]),
        ({"nodes": [0, "1"], "edges": []}, ["'nodes' must be"]),
        ({"nodes": -1, "edges": []}, ["negative node count"]),
        ({"nodes": [0, -1], "edges": []}, ["negative node id"]),
        ({"nodes": [0, 1, 1], "edges": []}, ["node 1 listed twice"]),
        ({"nodes": 2, "edges": {"0": 1}}, ["'edges' must be a list"]),
        ({"nodes": 2, "edges": [[0, 1, 2]]}, ["malformed edge [0, 1, 2]"]),
        ({"nodes": 2, "edges": [[0, 1.0]]}, ["malformed edge [0, 1.0]"]),
        ({"nodes": 2, "edges": [[0, True]]}, ["malformed edge [0, true]"]),
        ({"nodes": 2, "edges": [[0, -1]]}, ["negative node id"]),
        ({"nodes": 2, "directed": "no", "edges": []}, ["'directed' must be"]),
        ({"nodes": 2, "name": 7, "edges": []}, ["'name' must be a string"]),
    ],
)
def test_json_malformed(tmp_path, data, words):
    error(wjson(tmp_path, data), *words)


@pytest.mark.parametrize(
    "text, words",
    [
        ("0 1\n1\n", ["line 2", "two integer ids"]),
        ("0 1\n1 x\n", ["line 2", "'1 x'"]),
        ("0 1\n1 0.5\n", ["line 2", "two integer ids"]),
        ("0 1\n1 -2\n", ["line 2", "negative node id -2"]),
    ],
)
def test_edgelist_malformed(tmp_path, text, words):
    error(write(tmp_path, "g.edgelist", text), *words)


def test_self_loop_json(tmp_path):
    error(wjson(tmp_path, {"nodes": 2, "edges": [[0, 1], [1, 1], [1, 0]]}), "self-loop on node 1")


def test_self_loop_edgelist(tmp_path):
    error(write(tmp_path, "g.txt", "0 1\n1 0\n0 0\n"), "self-loop on node 0")


def test_unknown_node(tmp_path):
    error(wjson(tmp_path, {"nodes": 3, "edges": [[0, 1], [1, 5]]}), "unknown node 5", "0..2")


def test_missing_nodes_json_list(tmp_path):
    error(wjson(tmp_path, {"nodes": [0, 1, 3], "edges": []}), "missing node 2", "unexpected 3")


def test_missing_nodes_edgelist(tmp_path):
    error(write(tmp_path, "g.edgelist", "0 3\n3 0\n0 4\n4 0\n"), "missing nodes 1, 2", "0..4")


def test_duplicate_edge_json(tmp_path):
    error(wjson(tmp_path, {"nodes": 2, "edges": [[0, 1], [1, 0], [0, 1]]}), "duplicate edge 0 -> 1")


def test_duplicate_edge_undirected(tmp_path):
    error(wjson(tmp_path, {"nodes": 2, "directed": False, "edges": [[0, 1], [1, 0]]}), "duplicate edge 1 -> 0", "directed")


def test_duplicate_edge_edgelist(tmp_path):
    error(write(tmp_path, "g.edgelist", "0 1\n1 0\n1 0 {}\n"), "duplicate edge 1 -> 0")


def test_agents_mismatch(tmp_path):
    spec = wjson(tmp_path, {"nodes": 3, "edges": [[0, 1], [1, 2], [2, 0]]})
    error(spec, "graph has 3 nodes but --agents is 4", agents=4)
    assert load_graph(spec, agents=3).n == 3


def test_not_strongly_connected(tmp_path):
    # {0,1} <-> each other, {2,3} <-> each other, only 1 -> 2 between them: 2, 3 cannot reach 0, 1.
    spec = wjson(tmp_path, {"nodes": 4, "edges": [[0, 1], [1, 0], [2, 3], [3, 2], [1, 2]]})
    error(spec, "not strongly connected", "nodes 2, 3 cannot reach nodes 0, 1")
    g = load_graph(spec, need_strong=False)
    assert not g.is_strongly_connected()


def test_no_in_neighbour(tmp_path):
    spec = write(tmp_path, "g.edgelist", "0 1\n1 2\n2 1\n")
    error(spec, "agent 0 has no in-neighbour")
    error(spec, "agent 0 has no in-neighbour", need_strong=False)


def test_empty_json(tmp_path):
    error(wjson(tmp_path, {"nodes": 0, "edges": []}), "empty graph")
    error(wjson(tmp_path, {"nodes": [], "edges": []}), "empty graph")


def test_empty_edgelist(tmp_path):
    error(write(tmp_path, "g.edgelist", "# nothing here\n\n"), "empty graph")


def test_graph_error_is_value_error():
    assert issubclass(GraphError, ValueError)


def test_graph_normalises_and_checks():
    g = Graph(3, ((2, 0), (0, 1), (1, 2)), "test")
    assert g.edges == ((0, 1), (1, 2), (2, 0))
    with pytest.raises(GraphError, match="^test: duplicate edge 0 -> 1"):
        Graph(2, ((0, 1), (0, 1)), "test")
    with pytest.raises(GraphError, match="^test: empty graph"):
        Graph(0, (), "test")


# ---------------------------------------------------------------------------------------------
# Neighbours and mixing


def test_neighbours():
    g = load_graph(str(EXAMPLES / "irregular6.edgelist"))
    assert g.in_neighbours(3) == [0, 2, 5]
    assert g.out_neighbours(0) == [1, 3, 5]
    assert (g.in_degree(3), g.out_degree(4)) == (3, 1)
    with pytest.raises(IndexError):
        g.in_neighbours(6)


@pytest.mark.parametrize("spec", sorted(str(p) for p in EXAMPLES.iterdir()) + ["random:seed=4"])
def test_mix_matrix_and_local_mix(spec):
    g = load_graph(spec, agents=None if spec.startswith("/") else 7)
    w = g.mix_matrix(torch.float64)
    assert w.shape == (g.n, g.n) and w.dtype == torch.float64
    assert torch.allclose(w.sum(1), torch.ones(g.n, dtype=torch.float64))
    for i in range(g.n):
        ins = g.in_neighbours(i)
        assert torch.nonzero(w[i]).flatten().tolist() == ins
        assert torch.allclose(w[i, ins], torch.full((len(ins),), 1 / len(ins), dtype=torch.float64))
        local = g.local_mix(i)
        assert local.shape == (1, g.in_degree(i)) and local.dtype == torch.float32
        assert torch.equal(local[0], g.mix_matrix()[i, ins])
    # d̄ = W d: agent i's mix is the mean of its in-neighbours' messages
    d = torch.randn(g.n, 5, dtype=torch.float64)
    for i in range(g.n):
        assert torch.allclose((w @ d)[i], d[g.in_neighbours(i)].mean(0))


# ---------------------------------------------------------------------------------------------
# Property: strong connectivity and the file round trip agree with networkx


@st.composite
def digraphs(draw):
    n = draw(st.integers(1, 7))
    pairs = [(i, j) for i in range(n) for j in range(n) if i != j]
    edges = draw(st.lists(st.sampled_from(pairs), unique=True)) if pairs else []
    return n, edges


@settings(max_examples=150, deadline=None)
@given(digraphs())
def test_strong_connectivity_matches_networkx(nd):
    n, edges = nd
    g = Graph(n, tuple(edges), "hyp")
    h = nx.DiGraph()
    h.add_nodes_from(range(n))
    h.add_edges_from(edges)
    assert g.is_strongly_connected() == nx.is_strongly_connected(h)
    assert sorted(g.edges) == sorted(h.edges) == list(g.edges)
    for i in range(n):
        assert g.in_neighbours(i) == sorted(h.predecessors(i))
        assert g.out_neighbours(i) == sorted(h.successors(i))


@settings(max_examples=60, deadline=None)
@given(digraphs())
def test_loader_accepts_exactly_the_usable_graphs(tmp_path_factory, nd):
    n, edges = nd
    g = Graph(n, tuple(edges), "hyp")
    spec = str(tmp_path_factory.mktemp("h") / "g.json")
    Path(spec).write_text(g.to_json())
    strong = g.is_strongly_connected()
    if strong:
        back = load_graph(spec, agents=n)
        assert (back.n, back.edges) == (g.n, g.edges)
    else:
        with pytest.raises(GraphError, match="in-neighbour|not strongly connected"):
            load_graph(spec, agents=n)
