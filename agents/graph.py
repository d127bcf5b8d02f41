"""Communication graphs: who sends messages to whom.

An edge (src, dst) means agent src's message reaches agent dst, so agent i averages the decoded
messages of its in-neighbours: d̄_i = Σ_j W[i, j] d_j with W = mix_matrix(). Graphs come from a
built-in name ("ring", "random:seed=3") or a file (JSON or a networkx edge list); the formats and
rules are in docs/GRAPHS.md. Every problem is a one-line GraphError naming where the graph came
from, so a CLI can print it without a traceback.
"""
from __future__ import annotations

import json
import os
import random
import re
from dataclasses import dataclass
from functools import cached_property
from typing import TYPE_CHECKING, Any, Iterable

import networkx as nx

if TYPE_CHECKING:  # torch is imported where a matrix is made: a graph is read and checked without it
    import torch


class GraphError(ValueError):
    """A graph that cannot be used; the message is one line: "<source>: <problem>"."""


def _fail(source: str, problem: str) -> GraphError:
    return GraphError(f"{source}: {problem}".replace("\n", " "))


def _ids(nodes: Iterable[int], limit: int = 8) -> str:
    """'0, 1, 2' for short lists, elided for long ones so messages stay one readable line."""
    nodes = sorted(nodes)
    if len(nodes) <= limit:
        return ", ".join(map(str, nodes))
    return ", ".join(map(str, nodes[:limit])) + f", ... (+{len(nodes) - limit} more)"


def _nodes(nodes: Iterable[int]) -> str:
    """'node 2' or 'nodes 1, 2'."""
    nodes = list(nodes)
    return f"node{'' if len(nodes) == 1 else 's'} {_ids(nodes)}"


@dataclass(frozen=True)
class Graph:
    """A directed graph on agents 0..n-1; edges are normalised to sorted and unique."""

    n: int
    edges: tuple[tuple[int, int], ...]
    source: str

    def __post_init__(self) -> None:
        # One place for the structural rules, so a Graph can never hold a self-loop or a stray id.
        if isinstance(self.n, bool) or not isinstance(self.n, int):
            raise _fail(self.source, f"node count must be an integer, got {self.n!r}")
        if self.n < 1:
            raise _fail(self.source, f"empty graph: {self.n} nodes (need at least 1 agent)")
        seen: set[tuple[int, int]] = set()
        for edge in self.edges:
            s, d = edge
            for v in (s, d):
                if isinstance(v, bool) or not isinstance(v, int):
                    raise _fail(self.source, f"edge {s} -> {d}: node ids must be integers")
                if not 0 <= v < self.n:
                    problem = f"edge {s} -> {d} names unknown node {v} (nodes are 0..{self.n - 1})"
                    raise _fail(self.source, problem)
            if s == d:
                raise _fail(self.source, f"self-loop on node {s} (agents do not message themselves)")
            if (s, d) in seen:
                raise _fail(self.source, f"duplicate edge {s} -> {d}")
            seen.add((s, d))
        object.__setattr__(self, "edges", tuple(sorted((int(s), int(d)) for s, d in self.edges)))

    @cached_property
    def _ins(self) -> tuple[tuple[int, ...], ...]:
        ins: list[list[int]] = [[] for _ in range(self.n)]
        for s, d in self.edges:
            ins[d].append(s)
        return tuple(tuple(sorted(x)) for x in ins)

    @cached_property
    def _outs(self) -> tuple[tuple[int, ...], ...]:
        outs: list[list[int]] = [[] for _ in range(self.n)]
        for s, d in self.edges:
            outs[s].append(d)
        return tuple(tuple(sorted(x)) for x in outs)

    def _node(self, i: int) -> int:
        if not 0 <= i < self.n:
            raise IndexError(f"node {i} out of range 0..{self.n - 1}")
        return i

    def in_neighbours(self, i: int) -> list[int]:
        """The agents whose messages agent i receives, sorted (the order of its inbox)."""
        return list(self._ins[self._node(i)])

    def out_neighbours(self, i: int) -> list[int]:
        """The agents that receive agent i's message, sorted."""
        return list(self._outs[self._node(i)])

    def in_degree(self, i: int) -> int:
        return len(self._ins[self._node(i)])

    def out_degree(self, i: int) -> int:
        return len(self._outs[self._node(i)])

    def to_networkx(self) -> nx.DiGraph:
        g = nx.DiGraph()
        g.add_nodes_from(range(self.n))
        g.add_edges_from(self.edges)
        return g

    def is_strongly_connected(self) -> bool:
        """Every agent's information can reach every other agent (needed for consensus)."""
        return nx.is_strongly_connected(self.to_networkx())

    def diameter(self) -> int:
        """The longest shortest directed path (0 for one agent): consensus needs that many rounds
        before every agent can have heard of every other. GraphError when not strongly connected."""
        if not self.is_strongly_connected():
            raise _fail(self.source, _unreachable(self))
        return nx.diameter(self.to_networkx())

    def mix_matrix(self, dtype: torch.dtype | None = None) -> torch.Tensor:
        """(n, n) averaging matrix (float32 unless `dtype`): row i is 1/in_degree(i) at i's in-neighbours, so d̄ = W @ d."""
        import torch

        w = torch.zeros(self.n, self.n, dtype=dtype or torch.float32)
        for i, ins in enumerate(self._ins):
            if ins:
                w[i, list(ins)] = 1.0 / len(ins)
        return w

    def local_mix(self, i: int, dtype: torch.dtype | None = None) -> torch.Tensor:
        """(1, in_degree(i)) averaging row (float32 unless `dtype`) for a process that holds only agent i's inbox."""
        import torch

        k = self.in_degree(i)
        return torch.full((1, k), 1.0 / k if k else 0.0, dtype=dtype or torch.float32)

    def to_json(self) -> str:
        """The JSON file format of docs/GRAPHS.md, one edge per line so diffs stay readable."""
        edges = ",\n".join(f"    [{s}, {d}]" for s, d in self.edges)
        body = f"[\n{edges}\n  ]" if self.edges else "[]"
        return (
            "{\n"
            f"  \"name\": {json.dumps(self.source)},\n"
            f"  \"nodes\": {self.n},\n"
            "  \"directed\": true,\n"
            f"  \"edges\": {body}\n"
            "}\n"
        )


# ---------------------------------------------------------------------------------------------
# Built-in graphs

BUILTINS = ("complete", "ring", "directed-ring", "star", "line", "random")


def _both(pairs: Iterable[tuple[int, int]]) -> set[tuple[int, int]]:
    return {e for s, d in pairs for e in ((s, d), (d, s))}


def builtin_graph(name: str, n: int, seed: int = 0, p: float = 0.3) -> Graph:
    """A named graph on n agents; `seed` and `p` only matter for "random"."""
    source = f"random:p={p},seed={seed}" if name == "random" else name
    if name not in BUILTINS:
        raise _fail(name, f"unknown built-in graph (built-ins: {', '.join(BUILTINS)})")
    if isinstance(n, bool) or not isinstance(n, int) or n < 1:
        raise _fail(source, f"need at least 1 agent, got {n!r}")
    if name == "random" and not (isinstance(p, (int, float)) and 0.0 <= p <= 1.0):
        raise _fail(source, f"p must be a probability in [0, 1], got {p!r}")
    edges: set[tuple[int, int]] = set()
    if n > 1:
        if name == "complete":
            edges = {(i, j) for i in range(n) for j in range(n) if i != j}
        elif name == "ring":
            edges = _both((i, (i + 1) % n) for i in range(n))
        elif name == "directed-ring":
            edges = {(i, (i + 1) % n) for i in range(n)}
        elif name == "star":
            edges = _both((0, i) for i in range(1, n))
        elif name == "line":
            edges = _both((i, i + 1) for i in range(n - 1))
        else:  # random: a Hamiltonian cycle makes it strongly connected; the rest is noise
            rng = random.Random(seed)
            order = list(range(n))
            rng.shuffle(order)
            edges = {(order[k], order[(k + 1) % n]) for k in range(n)}
            for i in range(n):
                for j in range(n):
                    if i != j and (i, j) not in edges and rng.random() < p:
                        edges.add((i, j))
    return Graph(n, tuple(sorted(edges)), source)


def _parse_builtin(spec: str) -> tuple[str, dict[str, Any]]:
    """'random:p=0.5,seed=3' -> ('random', {'p': 0.5, 'seed': 3})."""
    name, _, rest = spec.partition(":")
    if not _:
        return name, {}
    if name != "random":
        raise _fail(spec, f"built-in {name!r} takes no parameters")
    params: dict[str, Any] = {}
    for item in rest.split(","):
        key, eq, value = (t.strip() for t in item.partition("="))
        if not eq or not key:
            raise _fail(spec, f"bad parameter {item!r} (expected key=value: random:p=0.5,seed=3)")
        if key in params:
            raise _fail(spec, f"parameter {key!r} given twice")
        if key == "seed":
            try:
                params[key] = int(value)
            except ValueError:
                raise _fail(spec, f"seed must be an integer, got {value!r}") from None
        elif key == "p":
            try:
                params[key] = float(value)
            except ValueError:
                raise _fail(spec, f"p must be a number, got {value!r}") from None
            if not 0.0 <= params[key] <= 1.0:  # also catches nan
                raise _fail(spec, f"p must be a probability in [0, 1], got {value}")
        else:
            raise _fail(spec, f"unknown parameter {key!r} (random takes seed and p)")
    return name, params


# ---------------------------------------------------------------------------------------------
# Files

_JSON_KEYS = {"nodes", "edges", "name", "directed"}


def _is_int(x: Any) -> bool:
    return isinstance(x, int) and not isinstance(x, bool)


def _parse_json(text: str, source: str) -> Graph:
    # long because: one check per field of the JSON graph format, each with its own one-line error
    try:
        data = json.loads(text)
    except json.JSONDecodeError as e:
        raise _fail(source, f"malformed JSON: {e}") from None
    if not isinstance(data, dict):
        raise _fail(source, f"malformed: top level must be an object, got {type(data).__name__}")
    unknown = sorted(set(data) - _JSON_KEYS)
    if unknown:
        keys = ", ".join(map(repr, unknown))
        raise _fail(source, f"malformed: unknown key(s) {keys} (allowed: directed, edges, name, nodes)")
    for key in ("nodes", "edges"):
        if key not in data:
            raise _fail(source, f"malformed: missing key {key!r}")
    if "name" in data and not isinstance(data["name"], str):
        raise _fail(source, "malformed: 'name' must be a string")
    directed = data.get("directed", True)
    if not isinstance(directed, bool):
        raise _fail(source, f"malformed: 'directed' must be true or false, got {directed!r}")

    nodes = data["nodes"]
    if _is_int(nodes):
        if nodes < 0:
            raise _fail(source, f"malformed: negative node count {nodes}")
        n = nodes
    elif isinstance(nodes, list):
        if not all(_is_int(v) for v in nodes):
            raise _fail(source, "malformed: 'nodes' must be a count or a list of integer ids")
        negative = [v for v in nodes if v < 0]
        if negative:
            raise _fail(source, f"malformed: negative node id {negative[0]}")
        dup = sorted({v for v in nodes if nodes.count(v) > 1})
        if dup:
            raise _fail(source, f"node {dup[0]} listed twice in 'nodes'")
        n = len(nodes)
        missing, extra = set(range(n)) - set(nodes), set(nodes) - set(range(n))
        if missing:
            problem = f"missing {_nodes(missing)}: ids must be exactly 0..{n - 1}, got unexpected {_ids(extra)}"
            raise _fail(source, problem)
    else:
        raise _fail(source, "malformed: 'nodes' must be a count or a list of integer ids")

    raw = data["edges"]
    if not isinstance(raw, list):
        raise _fail(source, "malformed: 'edges' must be a list of [src, dst] pairs")
    edges: list[tuple[int, int]] = []
    for e in raw:
        if not (isinstance(e, list) and len(e) == 2 and all(_is_int(v) for v in e)):
            raise _fail(source, f"malformed edge {json.dumps(e)}: expected [src, dst], integer ids")
        if e[0] < 0 or e[1] < 0:
            raise _fail(source, f"malformed edge {json.dumps(e)}: negative node id")
        edges.append((e[0], e[1]))
    if n == 0:
        raise _fail(source, "empty graph: 0 nodes (need at least 1 agent)")
    if not directed:
        seen: set[tuple[int, int]] = set()
        for s, d in edges:
            for pair in ((s, d), (d, s)):
                if pair in seen and s != d:
                    problem = f"duplicate edge {pair[0]} -> {pair[1]} ('directed': false adds both directions)"
                    raise _fail(source, problem)
                seen.add(pair)
        edges = edges + [(d, s) for s, d in edges]
    return Graph(n, tuple(edges), source)


_INT = re.compile(r"[+-]?\d+")


def _parse_edgelist(text: str, source: str) -> Graph:
    edges: list[tuple[int, int]] = []
    for lineno, line in enumerate(text.splitlines(), 1):
        tokens = line.split("#", 1)[0].split()
        if not tokens:
            continue
        if len(tokens) < 2 or not all(_INT.fullmatch(t) for t in tokens[:2]):
            problem = f"line {lineno}: expected 'src dst' (two integer ids), got {line.strip()!r}"
            raise _fail(source, problem)
        s, d = int(tokens[0]), int(tokens[1])
        if s < 0 or d < 0:
            raise _fail(source, f"line {lineno}: negative node id {min(s, d)}")
        edges.append((s, d))
    ids = {v for e in edges for v in e}
    if not ids:
        raise _fail(source, "empty graph: no edges, so no nodes (write a lone agent in JSON)")
    n = max(ids) + 1
    missing = set(range(n)) - ids
    if missing:
        problem = f"missing {_nodes(missing)}: ids must be exactly 0..{n - 1} (an edge list's nodes are its edges' ids)"
        raise _fail(source, problem)
    return Graph(n, tuple(edges), source)


def _read(path: str) -> str:
    try:
        with open(os.path.expanduser(path), encoding="utf-8") as f:
            return f.read()
    except FileNotFoundError:
        raise _fail(path, f"file not found (nor a built-in: {', '.join(BUILTINS)})") from None
    except IsADirectoryError:
        raise _fail(path, "is a directory, not a graph file") from None
    except UnicodeDecodeError:
        raise _fail(path, "cannot read: not UTF-8 text") from None
    except OSError as e:
        raise _fail(path, f"cannot read: {e.strerror or e}") from None


# ---------------------------------------------------------------------------------------------
# Loading and the usability rules


def _unreachable(g: Graph) -> str:
    """'nodes 3, 4 cannot reach nodes 0, 1, 2': a sink component and everything outside it."""
    nxg = g.to_networkx()
    cond = nx.condensation(nxg)
    sinks = [c for c in cond.nodes if cond.out_degree(c) == 0]
    sink = min((cond.nodes[c]["members"] for c in sinks), key=min)
    rest = set(range(g.n)) - sink
    parts = cond.number_of_nodes()
    return f"not strongly connected ({parts} components): {_nodes(sink)} cannot reach {_nodes(rest)}"


def check_graph(g: Graph, agents: int | None = None, need_strong: bool = True) -> Graph:
    """The rules a graph must meet to drive `agents` agents; returns g or raises GraphError."""
    if agents is not None and g.n != agents:
        raise _fail(g.source, f"graph has {g.n} nodes but --agents is {agents}")
    if g.n > 1:
        deaf = [i for i in range(g.n) if g.in_degree(i) == 0]
        if deaf:
            one = len(deaf) == 1
            who = f"agent {deaf[0]} has" if one else f"agents {_ids(deaf)} have"
            raise _fail(g.source, f"{who} no in-neighbour (nobody sends to {'it' if one else 'them'})")
    if need_strong and not g.is_strongly_connected():
        raise _fail(g.source, _unreachable(g))
    return g


def is_builtin(spec: str) -> bool:
    """Whether `spec` names a built-in graph (built for any N), not a graph file (one fixed N)."""
    return spec.partition(":")[0] in BUILTINS


def load_graph(spec: str, agents: int | None = None, need_strong: bool = True) -> Graph:
    """A built-in spec ("ring", "random:p=0.5,seed=3") or a graph file, validated for `agents`."""
    if is_builtin(spec):
        parsed, params = _parse_builtin(spec)
        if agents is None:
            raise _fail(spec, "a built-in graph needs the number of agents (--agents)")
        if isinstance(agents, bool) or not isinstance(agents, int) or agents < 1:
            raise _fail(spec, f"need at least 1 agent, got --agents {agents!r}")
        g = builtin_graph(parsed, agents, **params)
    else:
        text = _read(spec)
        if spec.lower().endswith(".json") or text.lstrip().startswith("{"):
            g = _parse_json(text, spec)
        else:
            g = _parse_edgelist(text, spec)
    return check_graph(g, agents, need_strong)
