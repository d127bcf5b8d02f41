"""What every maic process does on the bus the same way: one session, publishers and subscribers
declared from a table, a liveliness token that comes last, a mailbox that callbacks fill and the
process's thread waits on, and one `wait` that ends the wait when the run says stop.

The world, the agents and the learner subclass BusNode; it knows keys, payload kinds and Zenoh,
nothing of the model.
"""
from __future__ import annotations

import logging
from dataclasses import dataclass, replace
from typing import Any, Callable, Hashable, TypeVar

from bus import keys, wire
from bus.faults import FaultSpec, Injector
from bus.mailbox import Mailbox
from bus.session import BusConfig, close_session, identity_of, open_session

log = logging.getLogger("maic.bus")

T = TypeVar("T")


class Stop(Exception):
    """The world said the run is over (a `control` stop); raised out of every wait."""


class BusTimeout(RuntimeError):
    """A wait ran out; the message names what did not arrive and the key it was expected on."""


@dataclass(frozen=True)
class Pub:
    """A publisher on `key` (BusNode.open names it by its payload kind). Everything is BLOCK (nothing dropped under load;
    weights exceed 64 KB and are fragmented); `express` sends at once instead of batching, for the
    per-step messages on the critical path; `drop` uses congestion control DROP instead, for what
    only watchers read (a slow watcher must never hold a sender back)."""

    key: str
    express: bool = False
    drop: bool = False


@dataclass(frozen=True)
class Sub:
    """A subscriber decoding payloads of `kind` on `key` (a key expression) into `handler`;
    `sender` is the agent id the key names, or a function of the key that finds it."""

    key: str
    kind: str | tuple[str, ...]  # several kinds may share a key (a consensus key carries `consensus` or `records`)
    handler: Callable[[dict], None]
    sender: int | Callable[[str], int | None] = 0


class BusNode:
    def __init__(self, run: str, bus: BusConfig, role: str, index: int = 0, owner: str = "",
                 faults: FaultSpec | None = None):
        self.run = keys.check_run(run)
        self.bus = replace(bus, identity=identity_of(role, index)) if bus.tls and not bus.identity else bus  # secure mode
        self.role, self.index = role, index
        self.box = Mailbox()
        self.drops = wire.Drops(owner or role)
        self.session = None
        self.pubs: dict[str, Any] = {}
        self._subs: list[Any] = []
        self._token = None
        self.injector = Injector(faults, index) if faults is not None and faults.active else None  # lossy links (--faults)

    # ------------------------------------------------------------------------------- opening

    def open(self, pubs: dict[str, Pub], subs: list[Sub], queryables: dict[str, Callable] | None = None,
             alive_history: bool = True, session: Any = None, token: bool = True) -> None:
        """Open the session (or use `session`, several nodes in one process) and declare everything;
        the liveliness token comes last, so whoever sees it also sees the subscribers before it
        (`token=False`: none, for a process that only listens, like the observer of `maic watch`)."""
        import zenoh

        self.session = s = session if session is not None else open_session(self.bus)
        cc = zenoh.CongestionControl
        self.pubs = {kind: s.declare_publisher(p.key, congestion_control=cc.DROP if p.drop else cc.BLOCK, express=p.express)
                     for kind, p in pubs.items()}
        self._subs = [s.declare_subscriber(x.key, wire.listener(x.kind, self.run, self.drops, self._faulty(x), x.sender))
                      for x in subs]
        self._subs += [s.declare_queryable(key, cb) for key, cb in (queryables or {}).items()]
        self._subs.append(s.liveliness().declare_subscriber(keys.alive_all(self.run), self._on_alive, history=alive_history))
        if token:
            self._token = s.liveliness().declare_token(keys.alive(self.run, self.role, self.index))

    def _faulty(self, sub: Sub) -> Callable[[dict], None]:
        """The handler of `sub` behind the injected faults of its link (sender → this node), if any."""
        if self.injector is None or callable(sub.sender):
            return sub.handler
        kind = sub.kind if isinstance(sub.kind, str) else sub.kind[0]  # a link's faults are its key's
        return self.injector.wrap(kind, sub.sender, sub.handler, self.drops)

    def close(self) -> None:
        if self.injector is not None:
            self.injector.close()
            log.info("%s: %s", self.drops.owner, self.injector.summary())
        if self.drops.total:
            log.warning("%s: %s", self.drops.owner, self.drops.summary())
        close_session(self.session)
        self.session = None

    # ----------------------------------------------------------------------------- traffic

    def publish(self, kind: str, **fields: Any) -> None:
        self.pubs[kind].put(wire.encode(kind, self.run, self.index, **fields))

    def ask(self, key: str, kind: str, handler: Callable[[dict], None], timeout: float) -> None:
        """Query `key` (a queryable of another process) and hand each decoded reply to `handler`."""
        listen = wire.listener(kind, self.run, self.drops, handler)
        self.session.get(key, lambda reply: listen(reply.ok) if reply.ok is not None else None, timeout=timeout)

    def _on_alive(self, sample) -> None:
        import zenoh

        who = keys.parse_alive(str(sample.key_expr))
        if who is None:
            self.drops.drop("alive", f"not a liveliness key of run {self.run}", str(sample.key_expr))
        else:
            self.on_alive(who, sample.kind == zenoh.SampleKind.PUT)

    def on_alive(self, who: tuple[str, int], alive: bool) -> None:
        """A process's liveliness token appeared or went: ("alive", role, i) in the mailbox while it lives."""
        if alive:
            self.box.put(("alive",) + who, True)
        else:
            self.box.pop(("alive",) + who)
            self.box.notify()

    def is_alive(self, who: tuple[str, int]) -> bool:
        return self.box.get(("alive",) + who) is not None

    # ------------------------------------------------------------------------------ waiting

    def wait(self, ready: Callable[[dict[Hashable, Any]], T | None], timeout: float,
             what: str | Callable[[], str] | None = None, error: type[Exception] = BusTimeout) -> T | None:
        """`ready(items)` once it returns something, under the mailbox's lock; raises Stop when the
        run is over. On timeout: `error(what)` (`what` may be a function, called then, to name what
        is still missing), or None when `what` is None."""

        def guarded(items):
            if ("stop",) in items:
                raise Stop(items[("stop",)])
            return ready(items)

        out = self.box.wait_for(guarded, timeout)
        if out is None and what is not None:
            raise error(what() if callable(what) else what)
        return out
