"""The watcher's Zenoh side: a receive-only session (the `observer` role) that hears what the page needs.

It is a BusNode (bus/node.py, the one way a maic process opens its session) that declares subscribers
and a liveliness subscriber, nothing else: no publisher, no queryable, no liveliness token, no query,
so the swarm cannot tell it is there (and secure mode's observer ACL, which may receive
`maic/<run>/**` and put nothing, allows all of it). It leaves out the heavy keys
the page does not need: `episodes` (the batch's pixels, ~200 KB), `weights` and `trajectories`;
the traced images' pixels come in the traces' step 0.

Callbacks run on Zenoh's threads: each payload is decoded and validated there (bus/wire.listener:
bad input is dropped and counted), reduced to plain numbers (state.digest) and handed to the
server's loop with `deliver`, which must be thread-safe (loop.call_soon_threadsafe).
"""
from __future__ import annotations

from typing import Callable

from agents.swarm_config import SwarmConfig
from bus import keys
from bus.node import BusNode, Sub
from bus.session import BusConfig, BusError, tls_files
from deploy.watch.state import digest

Deliver = Callable[[str, tuple], None]  # ("payload", (kind, digest)) or ("alive", (role, i, alive))


def observer_bus(cfg: SwarmConfig) -> BusConfig:
    """The watcher's BusConfig for a checked cfg (SwarmConfig.check_bus): a plain loopback peer, or with
    --tls secure mode's observer identity (a client of the router hub, which lets it receive everything of
    the run and put nothing)."""
    if not cfg.tls:
        return BusConfig(hub=cfg.hub, zenoh_config=cfg.zenoh_config, mode=cfg.mode_for(0))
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


class Observer(BusNode):
    """The receive-only session of the `observer` role; `open()` declares everything, `close()` ends it."""

    def __init__(self, run: str, bus: BusConfig, deliver: Deliver):
        super().__init__(run, bus, "observer", 0, owner="maic watch")
        self.deliver = deliver

    def open(self) -> None:  # type: ignore[override]
        subs = [Sub(key, kind, self._handler(kind), sender) for key, kind, sender in subscriptions(self.run)]
        super().open({}, subs, token=False)

    def _handler(self, kind: str) -> Callable[[dict], None]:
        def handle(msg: dict) -> None:
            self.deliver("payload", (kind, digest(kind, msg)))

        return handle

    def on_alive(self, who: tuple[str, int], alive: bool) -> None:
        self.deliver("alive", (who[0], who[1], alive))
