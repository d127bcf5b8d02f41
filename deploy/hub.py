"""The secure hub: a router-mode Zenoh session over mutual TLS whose access control is the graph.

`maic swarm --secure` hosts it in the supervisor; `maic world --tls DIR` hosts it in the world
process (unless --no-serve-hub), beside the world's own client session, which it filters like any
other; `maic hub` hosts it alone (a host of its own, or `--print-acl` for a zenohd router's
config). bus/acl.py writes the rules from the graph's in-neighbour lists.
"""
from __future__ import annotations

import contextlib
import logging
import threading
from typing import Iterator

from agents.graph import Graph
from agents.swarm_config import SwarmConfig
from bus.acl import access_control
from bus.session import close_session, open_hub

log = logging.getLogger("maic.hub")


def graph_rules(swarm: SwarmConfig, graph: Graph) -> dict:
    """The hub's access_control section for `graph` (agent i hears only graph.in_neighbours(i))."""
    return access_control(swarm.run, [list(graph.in_neighbours(i)) for i in range(graph.n)])


def open_secure_hub(swarm: SwarmConfig, graph: Graph):
    session = open_hub(swarm.bus(graph.n), graph_rules(swarm, graph))
    log.info("secure hub on %s: mutual TLS with the keys of %s, access control from graph %s", swarm.hub, swarm.tls,
             graph.source)
    return session


def serve(swarm: SwarmConfig, graph: Graph) -> int:
    """`maic hub`: host the secure hub until SIGTERM or Ctrl-C (then exit 0: stopping a hub is its normal end)."""
    from deploy.lifecycle import Shutdown

    session = open_secure_hub(swarm, graph)
    try:
        threading.Event().wait()
    except Shutdown:
        log.info("hub: stopped")
    finally:
        close_session(session)
    return 0


@contextlib.contextmanager
def hosting(swarm: SwarmConfig, graph: Graph, serve: bool) -> Iterator[object]:
    """The secure hub for the duration of the block when `serve` and secure mode; else nothing."""
    session = open_secure_hub(swarm, graph) if serve and swarm.tls else None
    try:
        yield session
    finally:
        close_session(session)
