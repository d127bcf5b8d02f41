"""A fault injector for lossy links: drops, duplicates or delays payloads per link, reproducibly.

Configured per run with a spec such as ``drop=0.1,dup=0.05,delay=2ms,seed=3`` (`--faults`). It
sits where a receiver's listener hands a decoded payload to its handler (bus/node.py), so a link
is (sender → receiver) and every receiver decides for itself what its links lose. Each decision
is a function of (seed, kind, sender, receiver, batch, step or round, copy): the same run loses
the same payloads whatever the order they arrive in. `copy` counts the arrivals of one
(kind, sender, batch, step/round) at this receiver, so a payload sent again (a consensus node's
final payload, republished) gets a fresh draw instead of being lost forever.

Only the kinds named in `kinds` (the per-step `msg` and `consensus`) are touched; the bus knows
their `batch` and `step`/`round` fields, nothing of the model.
"""
from __future__ import annotations

import hashlib
import heapq
import itertools
import re
import struct
import threading
import time
from dataclasses import dataclass
from typing import Any, Callable

from bus.wire import Drops

KINDS = ("msg", "consensus")
_UNITS = {"s": 1.0, "ms": 1e-3, "us": 1e-6}


class FaultSpecError(ValueError):
    """A --faults spec that does not parse: the message says which part and what is allowed."""


@dataclass(frozen=True)
class FaultSpec:
    drop: float = 0.0  # probability a payload is lost
    dup: float = 0.0  # probability a payload that gets through is delivered twice
    delay: float = 0.0  # seconds: a delivered payload is held for a uniform time in [0, delay]
    seed: int = 0

    @property
    def active(self) -> bool:
        return self.drop > 0 or self.dup > 0 or self.delay > 0

    def __str__(self) -> str:
        return f"drop={self.drop:g},dup={self.dup:g},delay={self.delay * 1e3:g}ms,seed={self.seed}"


def parse(spec: str) -> FaultSpec:
    """``drop=P,dup=P,delay=Dms,seed=S`` (any subset, any order; '' = no faults) → FaultSpec."""
    out: dict[str, Any] = {}
    for part in filter(None, (p.strip() for p in spec.split(","))):
        name, eq, value = part.partition("=")
        if not eq or name not in ("drop", "dup", "delay", "seed") or name in out:
            raise FaultSpecError(f"{part!r}: use drop=P, dup=P, delay=D[ms|us|s], seed=N, each once")
        try:
            if name == "seed":
                out[name] = int(value)
            elif name == "delay":
                m = re.fullmatch(r"([0-9.]+(?:e-?[0-9]+)?)(s|ms|us)?", value)
                if m is None:
                    raise ValueError(value)
                out[name] = float(m.group(1)) * _UNITS[m.group(2) or "s"]
            else:
                out[name] = float(value)
        except ValueError:
            raise FaultSpecError(f"{part!r}: {value!r} is not a number") from None
    for name in ("drop", "dup"):
        if not 0.0 <= out.get(name, 0.0) < 1.0:
            raise FaultSpecError(f"{name}={out[name]}: a probability in [0, 1)")
    if not 0.0 <= out.get("delay", 0.0) <= 10.0:
        raise FaultSpecError(f"delay={out['delay']:g}s: between 0 and 10 s")
    return FaultSpec(**out)


def _uniforms(*key: Any) -> tuple[float, float, float]:
    """Three uniforms in [0, 1) that depend only on `key` (blake2b, not Python's salted hash)."""
    digest = hashlib.blake2b(repr(key).encode(), digest_size=24).digest()
    return tuple(x / 2**64 for x in struct.unpack("<3Q", digest))  # type: ignore[return-value]


class Injector:
    """One receiver's side: `wrap(kind, sender, handler)` gives the handler its link's faults."""

    def __init__(self, spec: FaultSpec, receiver: int):
        self.spec, self.receiver = spec, receiver
        self.counts = {"dropped": 0, "duplicated": 0, "delayed": 0}
        self._copies: dict[tuple, int] = {}
        self._lock = threading.Lock()
        self._queue: list[tuple[float, int, Callable[[], None]]] = []
        self._order = itertools.count()
        self._wake = threading.Condition(self._lock)
        self._thread: threading.Thread | None = None
        self._closed = False

    def wrap(self, kind: str, sender: int, handler: Callable[[dict], None], drops: Drops) -> Callable[[dict], None]:
        """`handler` behind this link's faults; what a delayed call raises is a drop in `drops`, as in a listener."""
        if kind not in KINDS or not self.spec.active:
            return handler

        def guarded(msg: dict) -> None:
            try:
                handler(msg)
            except Exception as exc:
                drops.drop(kind, f"{type(exc).__name__}: {exc}")

        def faulty(msg: dict) -> None:
            self.deliver(kind, sender, msg, handler, guarded)

        return faulty

    def deliver(self, kind: str, sender: int, msg: dict, handler: Callable[[dict], None],
                later: Callable[[dict], None]) -> None:
        """Drop, pass, duplicate and/or delay one decoded payload on the link sender → receiver."""
        at = (kind, sender, msg.get("batch"), msg.get("step", msg.get("round")))
        with self._lock:
            copy = self._copies.get(at, 0)
            self._copies[at] = copy + 1
            if len(self._copies) > 200_000:  # old batches' counters: a new draw for a payload that old is harmless
                self._copies.clear()
        u_drop, u_dup, u_delay = _uniforms(self.spec.seed, kind, sender, self.receiver, at[2], at[3], copy)
        if u_drop < self.spec.drop:
            with self._lock:
                self.counts["dropped"] += 1
            return
        times = 2 if u_dup < self.spec.dup else 1
        with self._lock:
            self.counts["duplicated"] += times - 1
        hold = u_delay * self.spec.delay
        for _ in range(times):
            if hold > 0:
                self._later(hold, lambda: later(msg))
            else:
                handler(msg)

    def _later(self, seconds: float, call: Callable[[], None]) -> None:
        with self._lock:
            if self._closed:
                return
            self.counts["delayed"] += 1
            heapq.heappush(self._queue, (time.monotonic() + seconds, next(self._order), call))
            if self._thread is None:
                self._thread = threading.Thread(target=self._run, name="maic-faults", daemon=True)
                self._thread.start()
            self._wake.notify()

    def _run(self) -> None:
        while True:
            with self._lock:
                while not self._closed and (not self._queue or self._queue[0][0] > time.monotonic()):
                    self._wake.wait(max(0.0, self._queue[0][0] - time.monotonic()) if self._queue else None)
                if self._closed:
                    return
                _, _, call = heapq.heappop(self._queue)
            call()  # guarded: a handler's exception is a drop, never the end of this thread

    def close(self) -> None:
        with self._lock:
            self._closed = True
            self._queue.clear()
            self._wake.notify()

    def summary(self) -> str:
        with self._lock:
            c = dict(self.counts)
        return f"faults {self.spec}: dropped {c['dropped']}, duplicated {c['duplicated']}, delayed {c['delayed']}"
