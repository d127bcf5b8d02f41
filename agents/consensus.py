"""Distributed average consensus of the agents' class scores (ratio consensus / push-sum).

Every agent j holds a vector q_j (any shape, e.g. (rows, M) class scores for a batch of episodes)
and the agents must agree on q̄ = (1/N) Σ_i q_i by talking only to their neighbours on a strongly
connected directed graph (edge (src, dst): src sends to dst).

Algorithm (ratio consensus, Domínguez-García & Hadjicostis; push-sum, Kempe et al.)
-----------------------------------------------------------------------------------
Node j keeps y_j (starts at q_j, same shape) and a scalar weight z_j (starts at 1). With D⁺_j its
out-degree, one **round** is

    share_j = (y_j / (1 + D⁺_j), z_j / (1 + D⁺_j))          sent to each out-neighbour and kept
    y_j ← share_j.y + Σ_{i ∈ in(j), ascending i} share_i.y   (likewise z_j)
    r_j = y_j / z_j                                          the node's estimate of q̄

i.e. y(k+1) = W y(k) with the column-stochastic W[dst, src] = 1/(1 + D⁺_src) (and W[j, j] =
1/(1 + D⁺_j)); see :func:`mixing_matrix`. On a strongly connected digraph r_j(k) → q̄
geometrically, and r_j(k+1) is a convex combination of the r_i(k), so max_j r_j (entrywise) never
grows and min_j r_j never shrinks.

Stopping rule (Yadav & Salapaka, max/min consensus on the ratios)
-----------------------------------------------------------------
Each node also keeps M_j and m_j (shape of y_j), both set to r_j at round 0, and per round

    M_j ← max(M_j, M_i for i ∈ in(j))        m_j ← min(m_j, m_i for i ∈ in(j))   (entrywise)

using the M_i, m_i its in-neighbours held *before* the round (they travel with the shares).
At every **check round** k (k > 0 and k % window == 0, window = D ≥ the graph's diameter, default
D = n) node j computes spread_j = max over entries of (M_j − m_j). After D rounds every M_j is the
global entrywise max of the ratios at the previous reset (likewise m_j), so every node sees the
same spread, bit for bit, and they all decide alike: spread < tol → stop (converged); otherwise
reset M_j = m_j = r_j(k) and go on. Because ratios only contract, a node that stops at k holds r_j(k)
within [min, max] of the ratios at k − D, which also contain q̄: |r_j − q̄| ≤ spread < tol
(entrywise, up to float rounding). Independently, a node stops unconverged after `max_rounds`
rounds (the check of that round, if it is one, comes first).

Round semantics (what a distributed implementation must reproduce)
-------------------------------------------------------------------
* ``rounds`` counts completed rounds; the initial state is round 0 (y = q, z = 1, r = M = m = q).
* A node's payload of round k (``outgoing()["round"] == k``) is computed from its state after k
  rounds (shares of y(k), z(k); M, m after round k's check and reset, if any); its out-neighbours
  consume it in their (k+1)-th ``advance()``, after which their ``rounds`` is k + 1.
* The check happens inside the advance that completes round k, right after y, z, r, M, m are
  updated, when k % window == 0. So converged runs always end at a multiple of window, and at
  2·window at the earliest unless the q_j already agree within tol (the check at round window
  measures the spread of the q_j themselves).
* n == 1 (a node with no in- and no out-neighbours) is done at round 0 with its own value.

Incoming terms are added in ascending sender order starting from the node's own share, in both the
vectorized :func:`ratio_consensus` and :class:`RatioConsensusNode` (both call :func:`_mix`), so the
two give bit-identical floats and therefore identical round counts (``robust=False``: exactly;
``robust=True``: see below). Values are computed in the input dtype (float32 or float64).

Loss-robust form (Hadjicostis, Domínguez-García & Vaidya, IEEE TAC 2016)
-----------------------------------------------------------------------
With ``robust=True`` a node publishes running totals σ_y = Σ_{t ≤ k} share_j(t).y and σ_z of all it
has ever sent (the same to every out-neighbour). Receiver j keeps the last σ it saw from each
in-neighbour i (initially 0) and adds σ − σ_last, so what a lost payload carried arrives with the
next payload that gets through: no mass is lost, and the ratios still converge to the exact q̄.
Running totals are kept in float64 whatever the value dtype, and the difference is cast back to the
value dtype. Without loss this reproduces the plain shares: for float32 values the cast difference
equals the float32 share exactly unless |σ| ≳ 2^29 |share| (so in practice bit-identical); for
float64 values each received share carries an error ≤ 2^-53 |σ| ≈ k·2^-53 |share|, i.e. the result
differs from the plain form by about rounds²·1e-16 relative (≤ 1e-10 for a thousand rounds).
Under loss a node also must not stop on a max/min it never saw, nor while mass older than the
last reset is still on a link. So a payload carries ``complete``: the sender heard every
in-neighbour in every round since (and including) the last check round, and every payload it heard
was itself ``complete``. A node stops at a check only if its own flag holds; then every node's
ratio at the reset reached it and nothing was in flight at the reset, so the bound above holds
exactly as without loss. A node that stopped converged keeps publishing its final payload
(``done``); an out-neighbour that receives it stops converged at its next advance (its ratio lies
in the same shrinking hull, which includes what is still on the links). Without loss every flag
holds and nothing changes. Under persistent loss a check needs one window with every payload
delivered, so certification can take long on dense graphs (the ratios themselves still converge;
``max_rounds`` bounds the run).
"""
from __future__ import annotations

import math
from collections import deque
from dataclasses import dataclass
from typing import Callable, Iterable, Sequence

import torch

Edges = Iterable[tuple[int, int]]
_DTYPES = (torch.float32, torch.float64)
_SIGMA_DTYPE = torch.float64  # running totals of the robust form


@dataclass
class ConsensusResult:
    """Outcome of :func:`ratio_consensus`.

    value: (n, *shape), each node's final ratio estimate r_j.
    rounds: rounds run (0 for n == 1).
    spread: when converged, the spread every node saw at the last check (< tol); otherwise the actual
        max over nodes and entries of r_j − min over nodes of r_j at the final round.
    converged: the stopping rule fired (False: stopped by max_rounds).
    """

    value: torch.Tensor
    rounds: int
    spread: float
    converged: bool


# ----------------------------------------------------------------------------- graph helpers


def _edge_list(n: int, edges: Edges) -> list[tuple[int, int]]:
    if n < 1:
        raise ValueError(f"need n >= 1 nodes, got {n}")
    out: list[tuple[int, int]] = []
    seen: set[tuple[int, int]] = set()
    for e in edges:
        src, dst = (int(v) for v in e)
        if not (0 <= src < n and 0 <= dst < n):
            raise ValueError(f"edge {(src, dst)} has a node outside 0..{n - 1}")
        if src == dst:
            raise ValueError(f"self-loop {(src, dst)}: a node always keeps its own share, do not list it")
        if (src, dst) in seen:
            raise ValueError(f"duplicate edge {(src, dst)}")
        seen.add((src, dst))
        out.append((src, dst))
    return out


def _bfs_eccentricities(n: int, edges: list[tuple[int, int]]) -> list[int | None]:
    """Longest shortest-path distance from each node, None where some node is unreachable."""
    succ: list[list[int]] = [[] for _ in range(n)]
    for src, dst in edges:
        succ[src].append(dst)
    ecc: list[int | None] = []
    for s in range(n):
        dist = [-1] * n
        dist[s] = 0
        queue = deque([s])
        while queue:
            u = queue.popleft()
            for v in succ[u]:
                if dist[v] < 0:
                    dist[v] = dist[u] + 1
                    queue.append(v)
        ecc.append(None if min(dist) < 0 else max(dist))
    return ecc


def strongly_connected(n: int, edges: Edges) -> bool:
    """Whether the digraph on nodes 0..n-1 is strongly connected (every node reaches every node)."""
    return all(e is not None for e in _bfs_eccentricities(n, _edge_list(n, edges)))


def diameter(n: int, edges: Edges) -> int:
    """The digraph's diameter (max over ordered pairs of the shortest directed path length).

    This is the smallest valid ``window``. Raises ValueError when not strongly connected.
    """
    ecc = _bfs_eccentricities(n, _edge_list(n, edges))
    if any(e is None for e in ecc):
        raise ValueError("the digraph is not strongly connected")
    return max(e for e in ecc if e is not None)


def out_degrees(n: int, edges: Edges) -> list[int]:
    deg = [0] * n
    for src, _ in _edge_list(n, edges):
        deg[src] += 1
    return deg


def in_neighbours(n: int, edges: Edges) -> list[list[int]]:
    """Each node's in-neighbours, ascending."""
    ins: list[list[int]] = [[] for _ in range(n)]
    for src, dst in _edge_list(n, edges):
        ins[dst].append(src)
    return [sorted(v) for v in ins]


def mixing_matrix(n: int, edges: Edges, dtype: torch.dtype = torch.float64) -> torch.Tensor:
    """The column-stochastic W of one round: y(k+1) = W y(k), W[dst, src] = 1/(1 + D⁺_src)."""
    el = _edge_list(n, edges)
    deg = out_degrees(n, el)
    w = torch.zeros(n, n, dtype=dtype)
    for j in range(n):
        w[j, j] = 1.0 / (1 + deg[j])
    for src, dst in el:
        w[dst, src] = 1.0 / (1 + deg[src])
    return w


# ------------------------------------------------------------------- the shared node update
# Both the vectorized form (tensors with a leading node dimension) and RatioConsensusNode (one
# node's tensors) call exactly these functions, so they perform the same float operations.


def _shares(y: torch.Tensor, z: torch.Tensor, denom) -> tuple[torch.Tensor, torch.Tensor]:
    """What a node sends to each out-neighbour and keeps: y/(1+D⁺), z/(1+D⁺)."""
    return y / denom, z / denom


def _mix(own: torch.Tensor, incoming: Sequence[torch.Tensor]) -> torch.Tensor:
    """own + incoming[0] + incoming[1] + ..., left to right (the fixed order makes floats reproducible)."""
    acc = own
    for term in incoming:
        acc = acc + term
    return acc


def _track(M: torch.Tensor, m: torch.Tensor, in_max: Sequence[torch.Tensor], in_min: Sequence[torch.Tensor]):
    """One round of max- and min-consensus: M ← max(M, in-neighbours' M), m likewise with min."""
    for t in in_max:
        M = torch.maximum(M, t)
    for t in in_min:
        m = torch.minimum(m, t)
    return M, m


def _update(ys, zs, in_y, in_z, M, m, in_max, in_min):
    """Finish a round: new y, z, r = y/z, M, m from the own shares and what came in."""
    y = _mix(ys, in_y)
    z = _mix(zs, in_z)
    M, m = _track(M, m, in_max, in_min)
    return y, z, y / z, M, m


def _spread(M: torch.Tensor, m: torch.Tensor, nodes: int | None) -> torch.Tensor:
    """max over entries of M − m: per node, shape (nodes,), or a 0-d tensor for one node (nodes=None)."""
    d = M - m
    d = d.reshape(-1) if nodes is None else d.reshape(nodes, -1)
    if d.shape[-1] == 0:
        return torch.zeros(d.shape[:-1], dtype=d.dtype, device=d.device)
    return d.amax(dim=-1)


def _stop_rule(k: int, window: int, max_rounds: int, tol: float, r, M, m, nodes: int | None, complete: bool = True):
    """The stopping rule after round k completed. Returns (M, m, done, converged, spread or None).

    At a check round (k % window == 0) stop iff spread < tol (and, for a node under loss, its window
    was complete), else reset M = m = r; then stop unconverged if k >= max_rounds.
    """
    spread = None
    if k % window == 0:
        spread = _spread(M, m, nodes)
        stop = (spread < tol) & complete
        if bool(stop.all()):
            return M, m, True, True, spread
        if bool(stop.any()):  # impossible when window >= diameter: all nodes hold the same M, m
            raise RuntimeError("nodes disagree at a check round; window is smaller than the diameter")
        M, m = r, r
    if k >= max_rounds:
        return M, m, True, False, spread
    return M, m, False, False, spread


def _check_value(value: torch.Tensor) -> None:
    if not isinstance(value, torch.Tensor):
        raise TypeError(f"values must be a torch.Tensor, got {type(value).__name__}")
    if value.dtype not in _DTYPES:
        raise TypeError(f"values must be float32 or float64, got {value.dtype}")
    if not bool(torch.isfinite(value).all()):
        raise ValueError("values must be finite")


def _check_params(tol: float, max_rounds: int, window: int) -> None:
    if not tol >= 0:
        raise ValueError(f"tol must be >= 0, got {tol}")
    if max_rounds < 0:
        raise ValueError(f"max_rounds must be >= 0, got {max_rounds}")
    if window < 1:
        raise ValueError(f"window must be >= 1, got {window}")


# ---------------------------------------------------------------------------- vectorized form


def ratio_consensus(
    values: torch.Tensor,
    n: int,
    edges: Edges,
    tol: float = 1e-6,
    max_rounds: int = 10_000,
    window: int | None = None,
) -> ConsensusResult:
    """Run ratio consensus with the max/min stopping rule for all n nodes at once.

    values: (n, *shape), float32 or float64; node j starts from values[j]. Computed in that dtype on
    its device; y(k+1) = W y(k) (:func:`mixing_matrix`) evaluated as an ordered sum of gathered
    shares, so that each node's floats equal those of :class:`RatioConsensusNode` (loop over rounds
    only, none over nodes). edges: directed (src, dst) pairs, no self-loops or duplicates; the
    digraph must be strongly connected (ValueError otherwise). window: D, the check period, must be
    >= :func:`diameter` (ValueError otherwise); default n. See the module docstring for the exact
    round semantics.
    """
    _check_value(values)
    if values.dim() < 1 or values.shape[0] != n:
        raise ValueError(f"values must have shape (n={n}, ...), got {tuple(values.shape)}")
    el = _edge_list(n, edges)
    window = n if window is None else int(window)
    _check_params(tol, max_rounds, window)
    diam = diameter(n, el)  # raises when not strongly connected
    if window < diam:
        raise ValueError(f"window={window} is smaller than the diameter {diam}; nodes could not agree")
    if n == 1:
        return ConsensusResult(values.clone(), 0, 0.0, True)

    dev, dt = values.device, values.dtype
    ins = in_neighbours(n, el)
    slots = max(len(v) for v in ins)
    # Slot s of node j: its s-th in-neighbour (ascending); padding gathers a zero row (index n) for the
    # sums and the node itself for max/min, both of which leave the result unchanged.
    sum_idx = torch.tensor([v + [n] * (slots - len(v)) for v in ins], dtype=torch.long, device=dev)
    ext_idx = torch.tensor([v + [j] * (slots - len(v)) for j, v in enumerate(ins)], dtype=torch.long, device=dev)
    bshape = (n,) + (1,) * (values.dim() - 1)
    denom = torch.tensor([1.0 + d for d in out_degrees(n, el)], dtype=dt, device=dev).reshape(bshape)

    y = values.clone()
    z = torch.ones(bshape, dtype=dt, device=dev)
    r = y / z
    M, m = r, r
    k, converged, spread = 0, False, None
    done = max_rounds == 0
    while not done:
        ys, zs = _shares(y, z, denom)
        ys_pad = torch.cat([ys, ys.new_zeros((1,) + ys.shape[1:])])
        zs_pad = torch.cat([zs, zs.new_zeros((1,) + zs.shape[1:])])
        gy, gz = ys_pad[sum_idx], zs_pad[sum_idx]  # (n, slots, ...)
        gM, gm = M[ext_idx], m[ext_idx]
        y, z, r, M, m = _update(
            ys, zs,
            [gy[:, s] for s in range(slots)], [gz[:, s] for s in range(slots)],
            M, m,
            [gM[:, s] for s in range(slots)], [gm[:, s] for s in range(slots)],
        )
        k += 1
        M, m, done, converged, spread = _stop_rule(k, window, max_rounds, tol, r, M, m, n)

    if converged:
        final_spread = float(spread.max())
    else:  # the actual spread of the ratios across nodes (r == values when no round ran)
        final_spread = float(_spread(r.amax(dim=0, keepdim=True), r.amin(dim=0, keepdim=True), 1).max())
    return ConsensusResult(r, k, final_spread, converged)


# ------------------------------------------------------------------------------ one node's side


class RatioConsensusNode:
    """One node's side, for an agent process: knows only its own out-degree and its in-neighbour ids.

    Per round: publish ``outgoing()`` to every out-neighbour, feed what arrives from in-neighbours to
    ``receive(sender, payload)`` (``missing()`` lists who is still to be heard from this round), then
    call ``advance()``. Payloads are matched to rounds by ``payload["round"]``: stale ones (an earlier
    round) and duplicates are ignored, ones for a later round are kept until that round (a faster
    neighbour may already be a round ahead on a bus). Run in lockstep without loss, n such nodes
    reproduce :func:`ratio_consensus` round for round (same rounds; same floats: bit-identical with
    robust=False, see the module docstring for robust=True).

    Loss handling (only matters when payloads go missing): a payload also carries ``complete``, the
    sender's flag "I and, transitively, everyone I heard from got every payload since the last check
    round, that one included"; a node only stops at a check if its own flag is set, so a lost max/min
    never makes it stop early. A node that stopped converged keeps answering ``outgoing()`` with its
    final payload, marked ``done``; a node that receives it (whatever its round) stops converged at
    its next ``advance()`` — its ratio is then as close to q̄ as the stopped node's. An agent process
    should therefore keep publishing its final payload while its out-neighbours may still run.

    window: D >= the graph's diameter (all nodes must use the same D); if not given, ``n`` (the
    number of nodes, always valid) must be. Payload tensors must be treated as read-only.
    """

    def __init__(
        self,
        node: int,
        value: torch.Tensor,
        out_degree: int,
        in_neighbours: Sequence[int],
        tol: float = 1e-6,
        window: int | None = None,
        max_rounds: int = 10_000,
        robust: bool = True,
        *,
        n: int | None = None,
    ) -> None:
        _check_value(value)
        ins = [int(i) for i in in_neighbours]
        if len(set(ins)) != len(ins):
            raise ValueError(f"duplicate in-neighbours {ins}")
        if int(node) in ins:
            raise ValueError("a node is not its own in-neighbour")
        if out_degree < 0:
            raise ValueError(f"out_degree must be >= 0, got {out_degree}")
        if (out_degree == 0) != (len(ins) == 0):
            raise ValueError("a node of a strongly connected digraph with n > 1 has in- and out-neighbours")
        if window is None:
            if n is None:
                raise ValueError("give window (>= the diameter) or n (then window = n)")
            window = int(n)
        _check_params(tol, max_rounds, int(window))
        self.node = int(node)
        self.out_degree = int(out_degree)
        self.in_neighbours: tuple[int, ...] = tuple(sorted(ins))
        self._known = frozenset(ins)
        self.tol, self.window, self.max_rounds, self.robust = float(tol), int(window), int(max_rounds), bool(robust)
        self._y = value.clone()
        self._z = torch.ones((), dtype=value.dtype, device=value.device)
        # A tensor, not a Python float: CUDA turns division by a CPU scalar into a multiplication by
        # its reciprocal, which would break bit-equality with the vectorized form.
        self._denom = torch.tensor(1.0 + self.out_degree, dtype=value.dtype, device=value.device)
        self._r = self._y / self._z
        self._M, self._m = self._r, self._r
        self._rounds = 0
        self._done, self._converged = False, False
        self._spread = math.inf
        self._complete = True  # nothing is in flight at round 0
        self._told_to_stop: float | None = None  # spread reported by a stopped in-neighbour
        self._inbox: dict[int, dict[int, dict]] = {}
        if self.robust:
            self._sigma_y = torch.zeros(value.shape, dtype=_SIGMA_DTYPE, device=value.device)
            self._sigma_z = torch.zeros((), dtype=_SIGMA_DTYPE, device=value.device)
            self._last = {
                i: (torch.zeros_like(self._sigma_y), torch.zeros_like(self._sigma_z)) for i in self.in_neighbours
            }
        self._prepare()
        if not ins:  # n == 1: alone, nothing to agree on
            self._done, self._converged, self._spread = True, True, 0.0
        elif self.max_rounds == 0:
            self._done = True

    # -- state
    @property
    def value(self) -> torch.Tensor:
        """The current ratio estimate r = y / z (the final one once done)."""
        return self._r

    @property
    def rounds(self) -> int:
        """Completed rounds."""
        return self._rounds

    @property
    def done(self) -> bool:
        return self._done

    @property
    def converged(self) -> bool:
        return self._converged

    @property
    def spread(self) -> float:
        """The spread this node saw at its last check (inf before the first)."""
        return self._spread

    def _prepare(self) -> None:
        """Compute this round's shares (and, robust, add them to the running totals) once per round."""
        self._ys, self._zs = _shares(self._y, self._z, self._denom)
        if self.robust:
            self._sigma_y = self._sigma_y + self._ys.to(_SIGMA_DTYPE)
            self._sigma_z = self._sigma_z + self._zs.to(_SIGMA_DTYPE)

    # -- protocol
    def outgoing(self) -> dict:
        """This round's payload, the same for every out-neighbour.

        {"round": k (completed rounds), "sigma_y", "sigma_z": running totals of every share sent so
        far, this round's included (float64, shapes value.shape and ()) when robust, else this round's
        shares (value dtype), "max", "min": M and m (value dtype), "complete": bool (see the class
        docstring), "done": bool, "converged": bool, "spread": float (last check, inf before)}.
        Once the node is done it returns its final payload (done=True) every time.
        """
        if self.robust:
            sy, sz = self._sigma_y, self._sigma_z
        else:
            sy, sz = self._ys, self._zs
        return {
            "round": self._rounds,
            "sigma_y": sy,
            "sigma_z": sz,
            "max": self._M,
            "min": self._m,
            "complete": self._complete,
            "done": self._done,
            "converged": self._converged,
            "spread": self._spread,
        }

    def receive(self, sender: int, payload: dict) -> None:
        """Store an in-neighbour's payload. ValueError for a sender that is not an in-neighbour or a
        payload of the wrong shape; stale rounds and duplicates are ignored; later rounds are kept; a
        converged neighbour's final payload (done) tells this node to stop, whatever its round."""
        sender = int(sender)
        if sender not in self._known:
            raise ValueError(f"node {self.node} has no in-neighbour {sender}")
        if tuple(payload["sigma_y"].shape) != tuple(self._y.shape) or tuple(payload["max"].shape) != tuple(self._y.shape):
            raise ValueError(f"payload from {sender} does not have the value shape {tuple(self._y.shape)}")
        if self._done:
            return
        if payload.get("done", False):
            if payload.get("converged", False) and self._told_to_stop is None:
                self._told_to_stop = float(payload.get("spread", math.inf))
            return
        k = int(payload["round"])
        if k < self._rounds:
            return
        box = self._inbox.setdefault(k, {})
        if sender not in box:
            box[sender] = payload

    def missing(self) -> list[int]:
        """In-neighbours not yet heard from this round (ascending)."""
        if self._done:
            return []
        box = self._inbox.get(self._rounds, {})
        return [i for i in self.in_neighbours if i not in box]

    def advance(self) -> bool:
        """Complete the round with what was received; returns True once the node has stopped.

        A missing in-neighbour contributes nothing (robust: what it sent is counted when its next
        payload arrives; plain: it is lost for good) and its max/min are not seen this round.
        """
        if self._done:
            return True
        box = self._inbox.pop(self._rounds, {})
        in_y, in_z, in_max, in_min = [], [], [], []
        heard_all = True
        flags = True
        for i in self.in_neighbours:  # ascending, as in the vectorized form
            p = box.get(i)
            if p is None:
                heard_all = False
                continue
            if self.robust:
                sy = p["sigma_y"].to(_SIGMA_DTYPE)
                sz = p["sigma_z"].to(_SIGMA_DTYPE)
                ly, lz = self._last[i]
                in_y.append((sy - ly).to(self._y.dtype))
                in_z.append((sz - lz).to(self._z.dtype))
                self._last[i] = (sy, sz)
            else:
                in_y.append(p["sigma_y"].to(self._y.dtype))
                in_z.append(p["sigma_z"].to(self._z.dtype))
            in_max.append(p["max"])
            in_min.append(p["min"])
            flags = flags and bool(p.get("complete", True))
        self._y, self._z, self._r, M, m = _update(self._ys, self._zs, in_y, in_z, self._M, self._m, in_max, in_min)
        self._rounds += 1
        for k in [k for k in self._inbox if k < self._rounds]:
            del self._inbox[k]
        complete = self._complete and heard_all and flags
        self._M, self._m, self._done, self._converged, spread = _stop_rule(
            self._rounds, self.window, self.max_rounds, self.tol, self._r, M, m, None, complete
        )
        if spread is not None:
            self._spread = float(spread)
            complete = heard_all  # a new window starts with this round's deliveries
        self._complete = complete
        if self._told_to_stop is not None and not self._converged:
            self._done, self._converged, self._spread = True, True, self._told_to_stop
        if not self._done:
            self._prepare()
        return self._done


# ------------------------------------------------------------------------- lockstep simulation


def make_nodes(
    values: torch.Tensor,
    n: int,
    edges: Edges,
    tol: float = 1e-6,
    max_rounds: int = 10_000,
    window: int | None = None,
    robust: bool = True,
) -> list[RatioConsensusNode]:
    """One RatioConsensusNode per node of the graph (node j starts from values[j]); no connectivity check."""
    el = _edge_list(n, edges)
    deg, ins = out_degrees(n, el), in_neighbours(n, el)
    return [
        RatioConsensusNode(j, values[j], deg[j], ins[j], tol=tol, window=window, max_rounds=max_rounds, robust=robust, n=n)
        for j in range(n)
    ]


def run_lockstep(
    nodes: Sequence[RatioConsensusNode],
    drop: Callable[[int, int, int], bool] | None = None,
) -> None:
    """Exchange payloads among ``nodes`` (node j at index j) round by round until all are done.

    drop(src, dst, round) -> True loses that payload (round: the payload's "round"). Nodes that have
    stopped keep sending their final payload while any node runs.
    """
    while not all(node.done for node in nodes):
        sent = {node.node: node.outgoing() for node in nodes}
        for dst in nodes:
            if dst.done:
                continue
            for src in dst.in_neighbours:
                payload = sent.get(src)
                if payload is None or (drop is not None and drop(src, dst.node, payload["round"])):
                    continue
                dst.receive(src, payload)
        for node in list(nodes):
            if not node.done:
                node.advance()


def nodes_result(nodes: Sequence[RatioConsensusNode]) -> ConsensusResult:
    """Gather nodes into a ConsensusResult (rounds: the most any node ran; spread: the largest seen)."""
    return ConsensusResult(
        torch.stack([node.value for node in nodes]),
        max(node.rounds for node in nodes),
        max(node.spread for node in nodes),
        all(node.converged for node in nodes),
    )
