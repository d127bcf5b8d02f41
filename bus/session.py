"""Zenoh sessions: the loopback default, JSON5 files for several hosts, and the open/close discipline.

Loopback default (no set-up): peer mode, multicast scouting off, gossip on, every process connects
to one hub endpoint (tcp/127.0.0.1:7447) and also listens on tcp/127.0.0.1:0 so that the peers
gossip their addresses and mesh (data then flows peer to peer; the hub is only the rendezvous).
The hub is any session that listens on the hub endpoint (`serve_hub`): `maic swarm` hosts it in the
supervisor; `maic world` hosts it by default when run alone. No zenohd binary is needed.

Several hosts: a Zenoh JSON5 config file (`--zenoh-config FILE`, else $ZENOH_CONFIG) is used as
it is; deploy/zenoh/ has a router-mode hub and a TLS peer.

Pitfalls measured here: a process whose session is still open with a callback subscriber never
exits, so `open_session` registers the close with threading's exit hooks (plain atexit runs too
late) and callers close in `finally`; a child forked after its parent opened a session hangs, so
processes are started with spawn / exec, never a bare fork.
"""
from __future__ import annotations

import json
import logging
import os
import re
import threading
from dataclasses import dataclass

import zenoh

log = logging.getLogger("maic.bus")

DEFAULT_HUB = "tcp/127.0.0.1:7447"


@dataclass
class BusConfig:
    """Where a process finds the swarm."""

    hub: str = DEFAULT_HUB  # endpoint every process connects to
    serve_hub: bool = False  # listen on `hub` (this process is the rendezvous)
    zenoh_config: str = ""  # a Zenoh JSON5 file used as it is (default: $ZENOH_CONFIG, else loopback)
    listen: str = "tcp/127.0.0.1:0"  # extra listener so that gossip can mesh the peers ("" = none)


class BusError(RuntimeError):
    """A session that cannot be opened; the message says which endpoint or file."""


def config_file(cfg: BusConfig) -> str:
    return cfg.zenoh_config or os.environ.get("ZENOH_CONFIG", "")


def zenoh_config(cfg: BusConfig) -> zenoh.Config:
    """The session's config: the JSON5 file if one is named, else the loopback default."""
    path = config_file(cfg)
    if path:
        try:
            return zenoh.Config.from_file(path)
        except Exception as exc:  # zenoh raises ZError for unreadable or invalid files
            raise BusError(f"zenoh config {path}: {exc}; fix the file or name another with --zenoh-config / $ZENOH_CONFIG") from None
    conf = zenoh.Config()
    conf.insert_json5("mode", json.dumps("peer"))
    conf.insert_json5("scouting/multicast/enabled", "false")
    conf.insert_json5("scouting/gossip/enabled", "true")
    conf.insert_json5("scouting/delay", "0")  # peers start at once instead of scouting for 500 ms
    listen = [cfg.hub] if cfg.serve_hub else []
    if cfg.listen:
        listen.append(cfg.listen)
    conf.insert_json5("listen/endpoints", json.dumps(listen))
    conf.insert_json5("connect/endpoints", json.dumps([] if cfg.serve_hub else [cfg.hub]))
    return conf


def open_session(cfg: BusConfig) -> zenoh.Session:
    """Open a session whose close is also hooked into threading's shutdown (before atexit)."""
    try:
        session = zenoh.open(zenoh_config(cfg))
    except BusError:
        raise
    except Exception as exc:
        where = config_file(cfg) or (f"listening on {cfg.hub}" if cfg.serve_hub else f"hub {cfg.hub}")
        if config_file(cfg):
            fix = "check the endpoints in that file"
        elif cfg.serve_hub:
            fix = "is another maic world or swarm serving it? stop it, or choose a free --hub tcp/127.0.0.1:PORT"
        else:
            fix = "check --hub (the endpoint the world or the swarm listens on)"
        cause = re.sub(r"\s+at \S+\.rs:\d+\.?", "", " ".join(str(exc).split()))  # Zenoh's Rust source locations
        raise BusError(f"cannot open a Zenoh session ({where}): {cause}; {fix}") from None
    _close_at_exit(session)
    return session


def close_session(session: zenoh.Session | None) -> None:
    if session is None:
        return
    try:
        if not session.is_closed():
            session.close()
    except Exception as exc:  # closing must never mask the error that led here
        log.debug("closing the session: %s", exc)


def _close_at_exit(session: zenoh.Session) -> None:
    register = getattr(threading, "_register_atexit", None)
    if register is None:  # pragma: no cover - CPython has it since 3.9
        return
    try:
        register(close_session, session)
    except RuntimeError:  # interpreter already shutting down
        pass


def free_port() -> int:
    """A TCP port free on 127.0.0.1 right now (for a private hub)."""
    import socket

    with socket.socket(socket.AF_INET, socket.SOCK_STREAM) as s:
        s.bind(("127.0.0.1", 0))
        return s.getsockname()[1]
