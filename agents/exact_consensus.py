"""Exact consensus in finite time (issue 22, `--consensus exact`): one node's side, no bus.

Every node relays to its out-neighbours the (agent, q) records it has heard, so that on a strongly
connected digraph of diameter D every node holds all N vectors after at most D rounds and computes
q̄ itself with :func:`team_mean`: the records stacked in agent order into (G, N, M) and averaged over
dim 1, which is bit for bit what the vectorized evaluator's ``q.view(B, R, N, M).mean(dim=2)`` gives
for the same rows (tests/test_exact_consensus.py checks N = 1..256 and other G; a left-to-right
Python sum is not: torch sums over a dim in a cascade). So every node, and the evaluator, get the
same bits and the same class. Checked on the CPU (1 to 16 threads); a CUDA evaluator's reduction
need not give the CPU's bits, so compare with a q̄ computed on the CPU.

Records are idempotent: a record already held with the same bits changes nothing, so duplicates and
replays are harmless and a lost payload only delays. Two modes (the class docstring has the rules):

- plain (cumulative=False, reliable links): round k's payload carries the records learned in round
  k−1 (round 0: the node's own), so each record crosses each edge once. A node stops as soon as it
  holds all N (after e_j ≤ D rounds, e_j the longest shortest path *to* it) and publishes its last
  learned records once more, marked ``done``: that payload stands for all its later rounds. (Every
  node running D rounds ends at the same round, D; this needs no D: mean 8.1 vs 11, N = 256.)
- cumulative (lossy links): every payload carries every record held, rounds advance after the
  driver's wait with whatever came, and a node that holds all N lingers: it republishes until it
  knows that every node holds all N (``done_mask``, gossiped as a union along the same edges) and
  has said so LAST_COPIES times, or LINGER times; once its out-neighbours are known done its
  republishes carry the mask only.

Traffic stays on the node's own consensus key, heard by its out-neighbours only, so secure mode's
access control holds unchanged. Cost (msgpack, float32, :func:`payload_bytes`) at N = 256, G = 64,
M = 10: a record is 4·G·M = 2 560 B (+8 B of id), a payload's header 725 B (2·N of flags), and

- plain: a payload carries the records learned last round: 3.3 kB on a directed ring (one), at
  most 656 kB (255); over a consensus a node sends each record once, 0.66 MB on random digraphs of
  in-degree 3 and 0.84 MB on a directed ring (its 256 headers);
- cumulative: every payload carries every record held: 658 141 B once all 256 are, each round
  and each republish, until the node's out-neighbours are known done (then 725 B).

Ratio consensus sends 15.6 kB a round (float64 σ_y, max, min) for 60-72 rounds on those random
digraphs (~1 MB) and 154 785 on the directed ring of 256 (2.4 GB); benchmarks/exact_rounds.py.
"""
from __future__ import annotations

import math
from typing import Mapping, Sequence

import torch

from agents.consensus import check_value

LINGER = 20  # a done node's republishes at most (cumulative), as agents/agreement.py's ratio lingering
LAST_COPIES = 3  # publishes of the full done_mask before stopping (cumulative; each a fresh draw on a lossy link)
FLAGS = torch.uint8  # held / done_mask: one 0/1 byte per agent (2·N bytes a payload; N bits would save ~N·1.75)
FIELDS = ("round", "agents", "q", "held", "done_mask", "done", "last")
_BITS = {torch.float32: torch.int32, torch.float64: torch.int64}


def team_mean(stacked: torch.Tensor) -> torch.Tensor:
    """q̄ of records stacked in agent order, (G, N, M) -> (G, M): the evaluator's q.mean(dim=2) bits."""
    return stacked.mean(dim=1)


def stack_records(records: Mapping[int, torch.Tensor], agents: Sequence[int]) -> torch.Tensor:
    """The records of `agents`, in that order, as one contiguous (G, K, M) tensor for team_mean."""
    return torch.stack([records[a] for a in agents], dim=1)


def team_of(rows: torch.Tensor) -> torch.Tensor:
    """Agent-major records (K, G, M) as team_mean's contiguous (G, K, M): stack_records's layout and bits."""
    return rows.transpose(0, 1).contiguous()


def same_bits(a: torch.Tensor, b: torch.Tensor) -> bool:
    """Bitwise equality (torch.equal calls 0.0 and -0.0 equal; a mean can tell them apart)."""
    return a.shape == b.shape and a.dtype == b.dtype and torch.equal(a.view(_BITS[a.dtype]), b.view(_BITS[b.dtype]))


def payload_bytes(records: int, rows: int, classes: int, n: int, itemsize: int = 4) -> int:
    """Bytes of one msgpack payload with `records` (K) records of (rows, classes), under bus/wire.py's
    header and tensor maps (a short run name, small ints): 4·K·G·M + 8·K + 2·N + ~200."""
    import msgpack

    from bus.wire import encode_tensor

    dtype = {4: torch.float32, 8: torch.float64}[itemsize]
    msg = {
        "kind": "consensus_exact", "v": 1, "run": "run", "sender": 0, "batch": 0, "round": 0,
        "agents": encode_tensor(torch.zeros(records, dtype=torch.int64)),
        "q": encode_tensor(torch.zeros(records, rows, classes, dtype=dtype)),
        "held": encode_tensor(torch.zeros(n, dtype=FLAGS)),
        "done_mask": encode_tensor(torch.zeros(n, dtype=FLAGS)),
        "done": False, "last": False,
    }
    return len(msgpack.packb(msg, use_bin_type=True))


class ExactConsensusNode:
    """One node's side of exact consensus, driven like RatioConsensusNode.

    What the driver does (both modes)::

        while True:
            publish(node.outgoing())          # to the node's own key; out-neighbours hear it
            if node.finished:
                break
            wait: plain, until node.missing() == [] (every in-neighbour's payload of this round);
                  cumulative, until missing() == [] or the round wait W has passed
            node.advance()                    # receive(sender, payload) is called as payloads arrive
        report node.value / node.classes / node.rounds / node.converged / node.spread

    A receive() ValueError (conflicting bits, a bad id or shape, a sender that is no in-neighbour) is
    the driver's counted drop. Rules:

    - plain (cumulative=False): payload k carries the records learned in advance k (k = 0: the own
      one). ``done`` once all N are held (converged), or at ``rounds_needed`` advances (unconverged;
      cannot happen without loss when rounds_needed >= the diameter). Then ``finished``: the driver
      publishes the final payload once, marked done; an out-neighbour counts it as this node's payload
      for that round and every later one. At rounds == rounds_needed nobody reads it, so it has no records.
    - cumulative=True: every payload carries all records held and the ``done_mask`` of nodes known to
      hold all N (an idempotent union, gossiped along the edges). receive() keeps each sender's newest
      payload, whatever its round (any one brings everything the sender held); advance() merges them.
      ``done`` once all N are held (or unconverged at max_rounds); then the node lingers: each further
      advance() is a republish, and it is ``finished`` once it has published a full done_mask
      (every node holds all N) ``copies`` times, or after ``linger`` republishes. Why the full mask
      and not "my out-neighbours are done": a finished node stops relaying masks, so an
      out-neighbour's bit might never come round to a node that waits for it; a node that stops on
      the full mask has published it, so its out-neighbours get it, and no node stops (short of the
      cap) while another still needs records. (copies: measured, 3 ends the lingering soonest at 10-30% loss.) Once every out-neighbour is in done_mask (out_neighbours given) the payloads carry no
      records: they only relay the mask. missing() leaves out in-neighbours whose ``last`` came.

    Arguments: value (G, M) float32/float64, finite (kept on the CPU: records go on the wire, and the
    evaluator's bits are the CPU's); in_neighbours, n: the graph as this node sees it; rounds_needed:
    the plain round cap, the same at every node and >= the diameter (default n − 1, always enough);
    cumulative; out_neighbours (optional, cumulative: lets a done node stop sending records to
    known-done out-neighbours); linger, copies (the lingering rule above); max_rounds: the cumulative
    round cap.

    Payload fields (one msgpack schema for both modes): "round": int (advances so far), "agents":
    int64 (K,) ascending, "q": value dtype (K, G, M), "held": uint8 (n,) 0/1 records the sender holds,
    "done_mask": uint8 (n,) 0/1 nodes known to hold all N, "done": bool (the sender's value is final),
    "last": bool (the sender publishes nothing after this one: it is finished). Payload tensors must
    be treated as read-only.
    """

    def __init__(
        self,
        node: int,
        value: torch.Tensor,
        in_neighbours: Sequence[int],
        n: int,
        rounds_needed: int | None = None,
        cumulative: bool = False,
        *,
        out_neighbours: Sequence[int] | None = None,
        linger: int = LINGER,
        max_rounds: int = 10_000,
        copies: int = LAST_COPIES,
    ) -> None:
        check_value(value)
        if value.dim() != 2:
            raise ValueError(f"value must be (G, M), got shape {tuple(value.shape)}")
        ins = [int(i) for i in in_neighbours]
        n, node = int(n), int(node)
        if n < 1 or not 0 <= node < n:
            raise ValueError(f"node {node} is not one of n={n} agents")
        if len(set(ins)) != len(ins) or node in ins or not all(0 <= i < n for i in ins):
            raise ValueError(f"in-neighbours {ins} of node {node}: duplicates, itself, or outside 0..{n - 1}")
        if (n > 1) != bool(ins):
            raise ValueError("a node of a strongly connected digraph with n > 1 has in-neighbours (and only then)")
        rounds_needed = n - 1 if rounds_needed is None else int(rounds_needed)
        if rounds_needed < 0 or linger < 0 or max_rounds < 0 or copies < 1:
            raise ValueError(f"rounds_needed {rounds_needed}, linger {linger}, max_rounds {max_rounds} must be >= 0, "
                             f"copies {copies} >= 1")
        self.node, self.n, self.cumulative = node, n, bool(cumulative)
        self.in_neighbours: tuple[int, ...] = tuple(sorted(ins))
        self._ins = frozenset(ins)
        self.out_neighbours = None if out_neighbours is None else tuple(sorted(int(o) for o in out_neighbours))
        self.rounds_needed, self.linger, self.copies = rounds_needed, int(linger), int(copies)
        self.max_rounds = int(max_rounds) if self.cumulative else rounds_needed
        self._shape, self._dtype = tuple(value.shape), value.dtype
        # Every record accepted (its bits checked) in one (n, G, M) CPU tensor: the records go on the wire,
        # and the evaluator's bits are the CPU's. held: merged by an advance, at[a] = which (-1: not held).
        self._store = torch.zeros((n,) + self._shape, dtype=self._dtype)
        self._store[node] = value.detach().cpu()
        self._have = torch.zeros(n, dtype=torch.bool)
        self._have[node] = True
        self._at = torch.full((n,), -1, dtype=torch.int64)
        self._at[node] = 0
        self._done_mask = torch.zeros(n, dtype=FLAGS)
        self._ticks = 0  # advance() calls
        self._rounds = 0  # advances until done
        self._lingered = 0
        self._full_at: int | None = None  # the advance after which done_mask was full
        self._done = self._converged = False
        self._value: torch.Tensor | None = None
        self._inbox: dict[int, dict[int, dict]] = {}  # plain: round -> sender -> payload
        self._final: dict[int, int] = {}  # sender -> round of its last payload (plain: its done one)
        self._pending: dict[int, dict] = {}  # cumulative: sender -> newest payload not merged
        self._seen: dict[int, int] = {}  # cumulative: sender -> newest round received
        self._cache: tuple[int, dict] | None = None
        self._check_done()

    # -- state
    @property
    def value(self) -> torch.Tensor:
        """team_mean of all N records once converged; before (or unconverged), of the records held."""
        if self._value is not None:
            return self._value
        return team_mean(team_of(self._store[self._held_ids()]))

    @property
    def classes(self) -> torch.Tensor:
        return self.value.argmax(-1)

    @property
    def rounds(self) -> int:
        """Advances until done (linger republishes not counted)."""
        return self._rounds

    @property
    def done(self) -> bool:
        """The value is final (all N held, or the round cap was reached)."""
        return self._done

    @property
    def finished(self) -> bool:
        """Done, and the driver may stop publishing (the final payload was due once more, see the class doc)."""
        if not self._done:
            return False
        if not self.cumulative or not self._converged or self._lingered >= self.linger or self.n == 1:
            return True
        return self._full_at is not None and self._ticks - self._full_at >= self.copies - 1

    @property
    def converged(self) -> bool:
        return self._converged

    @property
    def spread(self) -> float:
        """0.0 once all N are held (the mean is exact), inf otherwise: the driver's result field."""
        return 0.0 if self._converged else math.inf

    @property
    def held(self) -> int:
        return int((self._at >= 0).sum())

    @property
    def lingered(self) -> int:
        return self._lingered

    @property
    def done_mask(self) -> torch.Tensor:
        return self._done_mask.clone()

    # -- protocol
    def outgoing(self) -> dict:
        """This round's payload, the same for every out-neighbour (fields: the class docstring)."""
        if self._cache is not None and self._cache[0] == self._ticks:
            return self._cache[1]
        none = torch.zeros(0, dtype=torch.int64)
        if self.cumulative:
            outs_done = self._done and self.out_neighbours is not None and all(
                int(self._done_mask[o]) for o in self.out_neighbours)
            agents = none if outs_done else self._held_ids()  # known done: nobody downstream needs them
        elif self._done and self._rounds >= self.rounds_needed:
            agents = none  # every node stops by rounds_needed: nobody reads this payload's records
        else:
            agents = (self._at == self._rounds).nonzero().squeeze(1)
        payload = {
            "round": self._ticks,
            "agents": agents,
            "q": self._store[agents],
            "held": (self._at >= 0).to(FLAGS),
            "done_mask": self._done_mask.clone(),
            "done": self._done,
            "last": self.finished,
        }
        self._cache = (self._ticks, payload)
        return payload

    def receive(self, sender: int, payload: dict) -> None:
        """Check and store an in-neighbour's payload. ValueError: a sender that is not an in-neighbour,
        a malformed payload, a record whose bits differ from one already accepted. Plain: stale rounds
        and duplicates ignored, later rounds kept; cumulative: each sender's newest payload kept."""
        sender = int(sender)
        if sender not in self._ins:
            raise ValueError(f"node {self.node} has no in-neighbour {sender}")
        k = self._check(sender, payload)
        if self.cumulative:
            if k > self._seen.get(sender, -1):
                self._seen[sender] = k
                self._pending[sender] = payload
                if payload["last"]:
                    self._final[sender] = k
            return
        if self._done:
            return
        if payload["last"] and sender not in self._final:
            self._final[sender] = k  # even when stale: it stands for the sender's later rounds
        if k < self._ticks or k > self._final.get(sender, k):
            return
        self._inbox.setdefault(k, {}).setdefault(sender, payload)

    def missing(self) -> list[int]:
        """In-neighbours still due this round (ascending); cumulative: not heard since the last
        advance() and still publishing (their ``last`` payload has not come)."""
        if self.cumulative:
            if self.finished:
                return []
            return [i for i in self.in_neighbours if i not in self._pending and i not in self._final]
        if self._done:
            return []
        box = self._inbox.get(self._ticks, {})
        return [i for i in self.in_neighbours if i not in box and self._final.get(i, self._ticks + 1) > self._ticks]

    def advance(self) -> bool:
        """Complete the round with what was received (plain: what is missing is lost for this round);
        returns done. Once done, a cumulative node's advance() counts a linger republish."""
        if self._done:
            if self.cumulative:
                self._ticks += 1
                self._lingered += 1
                self._merge(list(self._pending.values()))
                self._pending.clear()
            return True
        if self.cumulative:
            incoming = [self._pending[i] for i in sorted(self._pending)]
            self._pending.clear()
        else:
            box = self._inbox.pop(self._ticks, {})
            incoming = [box[i] for i in sorted(box)]
            for k in [k for k in self._inbox if k <= self._ticks]:
                del self._inbox[k]
        self._ticks += 1
        self._rounds = self._ticks
        self._merge(incoming)
        self._check_done()
        return self._done

    # -- internals
    def _held_ids(self) -> torch.Tensor:
        return (self._at >= 0).nonzero().squeeze(1)

    def _merge(self, payloads: list[dict]) -> None:
        """Hold the payloads' records (their bits were checked on arrival) and union their done masks."""
        for p in payloads:
            a = p["agents"]
            if a.numel():
                a = a[self._at[a] < 0]
                self._at[a] = self._ticks
            self._done_mask |= p["done_mask"]
        if self._full_at is None and bool(self._done_mask.all()):
            self._full_at = self._ticks

    def _check_done(self) -> None:
        """All N held: converged, the value computed once; else the round cap: done, unconverged."""
        if self._done:
            return
        if bool((self._at >= 0).all()):
            self._done = self._converged = True
            self._done_mask[self.node] = 1
            self._merge([])  # the own bit may fill the mask
            self._value = team_mean(team_of(self._store))
        elif self._ticks >= self.max_rounds:
            self._done = True

    def _check(self, sender: int, p: dict) -> int:
        """A payload's round after checking its fields, ids and shapes, and accepting its records
        (ValueError on any fault, before anything is accepted)."""
        try:
            k, agents, q, held, mask, done, last = (p[f] for f in FIELDS)
        except (KeyError, TypeError):
            raise ValueError(f"payload from {sender} lacks a field of {'/'.join(FIELDS)}") from None
        if not isinstance(k, int) or isinstance(k, bool) or k < 0:
            raise ValueError(f"payload from {sender}: round {k!r}")
        if not isinstance(done, bool) or not isinstance(last, bool):
            raise ValueError(f"payload from {sender}: done and last must be bools")
        for name, t in (("held", held), ("done_mask", mask)):
            if not isinstance(t, torch.Tensor) or t.dtype != FLAGS or tuple(t.shape) != (self.n,) or int(t.max()) > 1:
                raise ValueError(f"payload from {sender}: {name} must be uint8 0/1 flags of shape ({self.n},)")
        if not isinstance(agents, torch.Tensor) or agents.dtype != torch.int64 or agents.dim() != 1:
            raise ValueError(f"payload from {sender}: agents must be an int64 (K,) tensor")
        K = agents.numel()
        if K and (int(agents.min()) < 0 or int(agents.max()) >= self.n or agents.unique().numel() != K):
            raise ValueError(f"payload from {sender}: agent ids {agents[:8].tolist()} repeat or fall outside 0..{self.n - 1}")
        if not isinstance(q, torch.Tensor) or q.dtype != self._dtype or tuple(q.shape) != (K,) + self._shape:
            raise ValueError(f"payload from {sender}: q must be {self._dtype} of shape ({K}, *{self._shape})")
        if K and (not bool(held[agents].all()) or not bool(torch.isfinite(q).all())):
            raise ValueError(f"payload from {sender}: records it does not hold, or non-finite scores")
        q = q.cpu()
        known = self._have[agents]
        if bool(known.any()):
            bits = _BITS[self._dtype]
            a = agents[known]
            same = (self._store[a].view(bits) == q[known].view(bits)).flatten(1).all(1)
            if not bool(same.all()):
                raise ValueError(f"payload from {sender}: agent {int(a[~same][0])}'s record conflicts with the one held")
        fresh = agents[~known]
        self._store[fresh] = q[~known]
        self._have[fresh] = True
        return k
