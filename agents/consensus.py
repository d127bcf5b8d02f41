"""Distributed average consensus of the agents' class scores: one agent's side of ratio consensus
(push-sum) with the max/min stopping rule and its loss-robust form.

docs/CONSENSUS.md is the specification: the algorithm, the stopping rule, the round semantics an
agent process must reproduce, and why the robust form cannot stop on a lost max/min. The per-round
update is split into small functions so that tests/consensus_reference.py, which runs every node at
once, performs the very same float operations in the same order and can be compared bit for bit.
"""
from __future__ import annotations

import math
from typing import Sequence

import torch

from agents.graph import Graph

_DTYPES = (torch.float32, torch.float64)
SIGMA_DTYPE = torch.float64  # running totals of the robust form


def smallest_window(graph: Graph) -> int:
    """The smallest valid check period D: the graph's diameter, and 1 for a lone agent (a window
    is a number of rounds). GraphError when the graph is not strongly connected."""
    return max(1, graph.diameter())


# ------------------------------------------------------------------- the shared node update
# RatioConsensusNode (one node's tensors) and tests/consensus_reference.py (tensors with a leading
# node dimension) call exactly these functions, so they perform the same float operations.

Tensors = Sequence[torch.Tensor]


def shares(y: torch.Tensor, z: torch.Tensor, denom: torch.Tensor) -> tuple[torch.Tensor, torch.Tensor]:
    """What a node sends to each out-neighbour and keeps: y/(1+D⁺), z/(1+D⁺)."""
    return y / denom, z / denom


def mix(own: torch.Tensor, incoming: Tensors) -> torch.Tensor:
    """own + incoming[0] + incoming[1] + ..., left to right (the fixed order makes floats reproducible)."""
    acc = own
    for term in incoming:
        acc = acc + term
    return acc


def track(M: torch.Tensor, m: torch.Tensor, in_max: Tensors, in_min: Tensors) -> tuple[torch.Tensor, torch.Tensor]:
    """One round of max- and min-consensus: M ← max(M, in-neighbours' M), m likewise with min."""
    for t in in_max:
        M = torch.maximum(M, t)
    for t in in_min:
        m = torch.minimum(m, t)
    return M, m


def update(
    ys: torch.Tensor, zs: torch.Tensor, in_y: Tensors, in_z: Tensors,
    M: torch.Tensor, m: torch.Tensor, in_max: Tensors, in_min: Tensors,
) -> tuple[torch.Tensor, torch.Tensor, torch.Tensor, torch.Tensor, torch.Tensor]:
    """Finish a round: new y, z, r = y/z, M, m from the own shares and what came in."""
    y = mix(ys, in_y)
    z = mix(zs, in_z)
    M, m = track(M, m, in_max, in_min)
    return y, z, y / z, M, m


def spread_of(M: torch.Tensor, m: torch.Tensor, nodes: int | None) -> torch.Tensor:
    """max over entries of M − m: per node, shape (nodes,), or a 0-d tensor for one node (nodes=None)."""
    d = M - m
    d = d.reshape(-1) if nodes is None else d.reshape(nodes, -1)
    if d.shape[-1] == 0:
        return torch.zeros(d.shape[:-1], dtype=d.dtype, device=d.device)
    return d.amax(dim=-1)


def stop_rule(
    k: int, window: int, max_rounds: int, tol: float, r: torch.Tensor, M: torch.Tensor, m: torch.Tensor,
    nodes: int | None, complete: bool = True,
) -> tuple[torch.Tensor, torch.Tensor, bool, bool, torch.Tensor | None]:
    """The stopping rule after round k completed. Returns (M, m, done, converged, spread or None).

    At a check round (k % window == 0) stop iff spread < tol (and, for a node under loss, its window
    was complete), else reset M = m = r; then stop unconverged if k >= max_rounds.
    """
    spread = None
    if k % window == 0:
        spread = spread_of(M, m, nodes)
        stop = (spread < tol) & complete
        if bool(stop.all()):
            return M, m, True, True, spread
        if bool(stop.any()):  # impossible when window >= diameter: all nodes hold the same M, m
            raise RuntimeError("nodes disagree at a check round; window is smaller than the diameter")
        M, m = r, r
    if k >= max_rounds:
        return M, m, True, False, spread
    return M, m, False, False, spread


def check_value(value: torch.Tensor) -> None:
    """Reject what would make the ratios meaningless (non-float, non-finite) before any round runs."""
    if not isinstance(value, torch.Tensor):
        raise TypeError(f"values must be a torch.Tensor, got {type(value).__name__}")
    if value.dtype not in _DTYPES:
        raise TypeError(f"values must be float32 or float64, got {value.dtype}")
    if not bool(torch.isfinite(value).all()):
        raise ValueError("values must be finite")


def check_params(tol: float, max_rounds: int, window: int) -> None:
    """Reject parameters under which the stopping rule cannot work."""
    if not tol >= 0:
        raise ValueError(f"tol must be >= 0, got {tol}")
    if max_rounds < 0:
        raise ValueError(f"max_rounds must be >= 0, got {max_rounds}")
    if window < 1:
        raise ValueError(f"window must be >= 1, got {window}")


# ------------------------------------------------------------------------------ one node's side


class RatioConsensusNode:
    """One node's side, for an agent process: knows only its own out-degree and its in-neighbour ids.

    Per round: publish ``outgoing()`` to every out-neighbour, feed what arrives from in-neighbours to
    ``receive(sender, payload)`` (``missing()`` lists who is still to be heard from this round), then
    call ``advance()``. Payloads are matched to rounds by ``payload["round"]``: stale ones (an earlier
    round) and duplicates are ignored, ones for a later round are kept until that round (a faster
    neighbour may already be a round ahead on a bus). Run in lockstep without loss, n such nodes
    reproduce the all-nodes form of tests/consensus_reference.py round for round (same rounds; same
    floats: bit-identical with robust=False, see docs/CONSENSUS.md for robust=True).

    Loss handling (only matters when payloads go missing): a payload also carries ``complete``, the
    sender's flag "I and, transitively, everyone I heard from got every payload since the last check
    round, that one included"; a node only stops at a check if its own flag is set, so a lost max/min
    never makes it stop early. A node that stopped converged keeps answering ``outgoing()`` with its
    final payload, marked ``done``; a node that receives it (whatever its round) stops converged at
    its next ``advance()`` — its ratio is then as close to q̄ as the stopped node's. An agent process
    should therefore keep publishing its final payload while its out-neighbours may still run.

    window: D >= the graph's diameter (all nodes must use the same D; :func:`smallest_window`); if
    not given, ``n`` (the number of nodes, always valid) must be. Payload tensors must be treated as read-only.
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
        check_value(value)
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
        check_params(tol, max_rounds, int(window))
        self.node = int(node)
        self.out_degree = int(out_degree)
        self.in_neighbours: tuple[int, ...] = tuple(sorted(ins))
        self._known = frozenset(ins)
        self.tol, self.window, self.max_rounds, self.robust = float(tol), int(window), int(max_rounds), bool(robust)
        self._y = value.clone()
        self._z = torch.ones((), dtype=value.dtype, device=value.device)
        # A tensor, not a Python float: CUDA turns division by a CPU scalar into a multiplication by
        # its reciprocal, which would break bit-equality with the all-nodes form.
        self._denom = torch.tensor(1.0 + self.out_degree, dtype=value.dtype, device=value.device)
        self._r = self._y / self._z
        self._M, self._m = self._r, self._r
        self._rounds = 0
        self._done, self._converged = False, False
        self._spread = math.inf
        self._complete = True  # nothing is in flight at round 0
        self._told_to_stop: float | None = None  # spread reported by a stopped in-neighbour
        self._told_bounds: tuple[torch.Tensor, torch.Tensor] | None = None  # and its final max, min
        self._inbox: dict[int, dict[int, dict]] = {}
        if self.robust:
            self._sigma_y = torch.zeros(value.shape, dtype=SIGMA_DTYPE, device=value.device)
            self._sigma_z = torch.zeros((), dtype=SIGMA_DTYPE, device=value.device)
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

    @property
    def told(self) -> bool:
        """A stopped in-neighbour's final payload came: the next advance() stops (no need to wait for more)."""
        return self._told_to_stop is not None

    def _prepare(self) -> None:
        """Compute this round's shares (and, robust, add them to the running totals) once per round."""
        self._ys, self._zs = shares(self._y, self._z, self._denom)
        if self.robust:
            self._sigma_y = self._sigma_y + self._ys.to(SIGMA_DTYPE)
            self._sigma_z = self._sigma_z + self._zs.to(SIGMA_DTYPE)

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
                self._told_bounds = (payload["max"].to(self._M.dtype), payload["min"].to(self._m.dtype))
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
        for i in self.in_neighbours:  # ascending, as in the all-nodes form
            p = box.get(i)
            if p is None:
                heard_all = False
                continue
            if self.robust:
                sy = p["sigma_y"].to(SIGMA_DTYPE)
                sz = p["sigma_z"].to(SIGMA_DTYPE)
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
        self._y, self._z, self._r, M, m = update(self._ys, self._zs, in_y, in_z, self._M, self._m, in_max, in_min)
        self._rounds += 1
        for k in [k for k in self._inbox if k < self._rounds]:
            del self._inbox[k]
        complete = self._complete and heard_all and flags
        self._M, self._m, self._done, self._converged, spread = stop_rule(
            self._rounds, self.window, self.max_rounds, self.tol, self._r, M, m, None, complete
        )
        if spread is not None:
            self._spread = float(spread)
            complete = heard_all  # a new window starts with this round's deliveries
        self._complete = complete
        if self._told_to_stop is not None and not self._converged:
            self._done, self._converged, self._spread = True, True, self._told_to_stop
            self._M, self._m = self._told_bounds  # the stopped node's max/min: every node ends with its class
        if not self._done:
            self._prepare()
        return self._done
