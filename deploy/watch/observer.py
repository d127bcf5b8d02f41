"""The watcher's Zenoh side: a receive-only session (the `observer` role) that hears what the page needs.

It declares subscribers and a liveliness subscriber, nothing else: no publisher, no queryable, no
liveliness token, no query, so the swarm cannot tell it is there (and secure mode's observer ACL,
which may receive `maic/<run>/**` and put nothing, allows all of it). It leaves out the heavy keys
the page does not need: `episodes` (the batch's pixels, ~200 KB), `weights` and `trajectories`;
the traced images' pixels come in the traces' step 0.

Callbacks run on Zenoh's threads: each payload is decoded and validated there (bus/wire.listener:
bad input is dropped and counted), reduced to plain numbers (state.digest) and handed to the
server's loop with `deliver`, which must be thread-safe (loop.call_soon_threadsafe).
"""
from __future__ import annotations

import logging
from typing import Any, Callable

from agents.swarm_config import SwarmConfig
from bus import keys, wire
from bus.session import BusConfig, BusError, close_session, open_session, tls_files
from deploy.watch.state import digest

log = logging.getLogger("maic.watch")

Deliver = Callable[[str, tuple], None]  # ("payload", (kind, digest)) or ("alive", (role, i, alive))


def observer_bus(cfg: SwarmConfig) -> BusConfig:
    """The watcher's BusConfig for a checked cfg (SwarmConfig.check_bus): a plain loopback peer, or with
    --tls secure mode's observer identity (a client of the router hub, which lets it receive everything of
    the run and put nothing)."""
    if not cfg.tls:
        return BusConfig(hub=cfg.hub, zenoh_config=cfg.zenoh_config)
    try:
        tls_files(cfg.tls, "observer")
    except BusError as exc:
        raise ValueError(str(exc)) from None
    return BusConfig(hub=cfg.hub, tls=cfg.tls, identity="observer")


def subscriptions(run: str) -> list[tuple[str, str, Callable[[str], int | None] | int]]:
    """(key expression, kind, sender) of everything the watcher hears."""
    per_agent = [(keys.agent_all(run, what), kind, keys.sender_of) for what, kind in
                 (("trace", "trace"), ("rounds", "rounds"), ("result", "result"))]
    return per_agent + [(keys.outcome(run), "outcome", 0), (keys.status(run), "status", 0), (keys.control(run), "control", 0)]


class Observer:
    """The receive-only session; `open()` declares everything, `close()` ends it."""

    def __init__(self, run: str, bus: BusConfig, deliver: Deliver):
        self.run = keys.check_run(run)
        self.bus = bus
        self.deliver = deliver
        self.drops = wire.Drops("maic watch")
        self.session: Any = None
        self._decls: list[Any] = []

    def open(self) -> None:
        self.session = s = open_session(self.bus)
        for key, kind, sender in subscriptions(self.run):
            self._decls.append(s.declare_subscriber(key, wire.listener(kind, self.run, self.drops, self._handler(kind), sender)))
        self._decls.append(s.liveliness().declare_subscriber(keys.alive_all(self.run), self._on_alive, history=True))

    def _handler(self, kind: str) -> Callable[[dict], None]:
        def handle(msg: dict) -> None:
            self.deliver("payload", (kind, digest(kind, msg)))

        return handle

    def _on_alive(self, sample: Any) -> None:
        import zenoh

        who = keys.parse_alive(str(sample.key_expr))
        if who is None:
            self.drops.drop("alive", f"not a liveliness key of run {self.run}", str(sample.key_expr))
            return
        self.deliver("alive", (who[0], who[1], sample.kind == zenoh.SampleKind.PUT))

    def close(self) -> None:
        if self.drops.total:
            log.warning("maic watch: %s", self.drops.summary())
        close_session(self.session)
        self.session = None
