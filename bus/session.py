"""Zenoh sessions: the loopback default, JSON5 files for several hosts, and the open/close discipline.

Loopback default (no set-up), two shapes (`mode`): **peer**, multicast scouting off, gossip on, every
process connects to one hub endpoint (tcp/127.0.0.1:7447) and also listens on tcp/127.0.0.1:0 so that
the peers gossip their addresses and mesh (data then flows peer to peer; the hub is only the
rendezvous; N processes hold N(N−1)/2 links); **client**, a star: the hub is a router and every other
process one client link to it, through which all data is routed (N links; what large swarms use,
docs/SWARM.md measures both).
The hub is any session that listens on the hub endpoint (`serve_hub`): `maic swarm` hosts it in the
supervisor; `maic world` hosts it by default when run alone. No zenohd binary is needed.

Several hosts: a Zenoh JSON5 config file (`--zenoh-config FILE`, else $ZENOH_CONFIG) is used as
it is; deploy/zenoh/ has a router-mode hub and a TLS peer.

Secure mode (`tls` set, a folder made by `maic keys`): the session is a Zenoh **client** of a
router hub (`hub` = tls/HOST:PORT) over mutual TLS, presenting `<tls>/<identity>.crt`; the hub
(`open_hub`) checks every certificate against `<tls>/ca.crt` and applies the access control of
bus/acl.py by the certificate's common name. Client mode, because peers that mesh by gossip talk
directly and bypass the router's access control.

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

from bus import keys

log = logging.getLogger("maic.bus")

DEFAULT_HUB = "tcp/127.0.0.1:7447"
MODES = ("peer", "client")


@dataclass
class BusConfig:
    """Where a process finds the swarm."""

    hub: str = DEFAULT_HUB  # endpoint every process connects to
    serve_hub: bool = False  # listen on `hub` (this process is the rendezvous)
    mode: str = "peer"  # "peer": a mesh by gossip; "client": a star of client links to a router hub (MODES)
    zenoh_config: str = ""  # a Zenoh JSON5 file used as it is (default: $ZENOH_CONFIG, else loopback)
    listen: str = "tcp/127.0.0.1:0"  # extra listener so that gossip can mesh the peers ("" = none)
    tls: str = ""  # secure mode: a folder made by `maic keys`; the session is a client of the router hub at `hub` over mTLS
    identity: str = ""  # secure mode: the certificate presented: world, learner, supervisor, observer, agent-<i>


class BusError(RuntimeError):
    """A session that cannot be opened; the message says which endpoint or file."""


def config_file(cfg: BusConfig) -> str:
    return cfg.zenoh_config or os.environ.get("ZENOH_CONFIG", "")


# a session that opens before its hub (`maic watch` started first, an agent on a host that is up sooner) dials it
# again after 50, 100, 200, 400, 500, 500 … ms instead of Zenoh's 1, 2, 4, 4 … s, so it hears a swarm from within
# half a second of its start (tests/test_watch.py opens its own subscriber before the swarm's hub)
CONNECT_RETRY = {"period_init_ms": 50, "period_max_ms": 500, "period_increase_factor": 2}


def zenoh_config(cfg: BusConfig) -> zenoh.Config:
    """The session's config: the JSON5 file if one is named, else the loopback default."""
    path = config_file(cfg)
    if path:
        try:
            return zenoh.Config.from_file(path)
        except Exception as exc:  # zenoh raises ZError for unreadable or invalid files
            raise BusError(f"zenoh config {path}: {exc}; fix the file or name another with --zenoh-config / $ZENOH_CONFIG") from None
    if cfg.tls:
        return secure_config(cfg)
    if cfg.mode not in MODES:
        raise BusError(f"zenoh mode {cfg.mode!r}: one of {', '.join(MODES)}")
    star = cfg.mode == "client"
    conf = zenoh.Config()
    conf.insert_json5("mode", json.dumps(("router" if cfg.serve_hub else "client") if star else "peer"))
    conf.insert_json5("scouting/multicast/enabled", "false")
    conf.insert_json5("scouting/gossip/enabled", "false" if star else "true")
    conf.insert_json5("scouting/delay", "0")  # peers start at once instead of scouting for 500 ms
    # no shared-memory transport: each session's 16 MB pool counted ~16 MB of PSS per process (64 agents: 4.7 GB
    # against 2.7 GB without it, client mode, benchmarks/swarm_scale.py) and left *.zenoh files in /dev/shm
    conf.insert_json5("transport/shared_memory/enabled", "false")
    listen = [cfg.hub] if cfg.serve_hub else []
    if cfg.listen and not star:  # a client dials the router; only peers listen, to mesh
        listen.append(cfg.listen)
    conf.insert_json5("listen/endpoints", json.dumps(listen))
    conf.insert_json5("connect/endpoints", json.dumps([] if cfg.serve_hub else [cfg.hub]))
    if not cfg.serve_hub:
        conf.insert_json5("connect/retry", json.dumps(CONNECT_RETRY))
    return conf


def identity_of(role: str, index: int = 0) -> str:
    """The certificate name of a process: "agent-3" for agent 3, else the role."""
    return f"agent-{int(index)}" if role == "agent" else role


def identities(agents: int) -> list[str]:
    """Every identity of an N-agent swarm (the certificates `maic keys` writes besides the hub's)."""
    return [identity_of(role) for role in keys.ROLES if role != "agent"] + [identity_of("agent", i) for i in range(agents)]


def tls_files(folder: str, name: str) -> dict[str, str]:
    """The CA, certificate and key paths of identity `name` in a `maic keys` folder; BusError naming a missing one."""
    root = os.path.abspath(os.path.expanduser(folder))
    paths = {"ca": os.path.join(root, "ca.crt"), "crt": os.path.join(root, f"{name}.crt"), "key": os.path.join(root, f"{name}.key")}
    for path in paths.values():
        if not os.path.isfile(path):
            raise BusError(f"--tls {folder}: no {os.path.basename(path)} for identity {name!r}; make the keys with "
                           f"`maic keys {folder} --agents N`")
    return paths


def _tls_link(conf: zenoh.Config, files: dict[str, str], side: str) -> None:
    conf.insert_json5("transport/link/tls/root_ca_certificate", json.dumps(files["ca"]))
    conf.insert_json5(f"transport/link/tls/{side}_certificate", json.dumps(files["crt"]))
    conf.insert_json5(f"transport/link/tls/{side}_private_key", json.dumps(files["key"]))
    conf.insert_json5("transport/link/tls/enable_mtls", "true")  # both sides: without it no certificate is sent


def secure_config(cfg: BusConfig) -> zenoh.Config:
    """A client of the router hub `cfg.hub` (tls/HOST:PORT), authenticated by `cfg.identity`'s certificate."""
    if not cfg.hub.startswith("tls/"):
        raise BusError(f"--hub {cfg.hub}: secure mode dials the hub over TLS; give tls/HOST:PORT")
    if not cfg.identity:
        raise BusError("secure mode: no identity to present (world, learner, supervisor, observer or agent-<i>)")
    conf = zenoh.Config()
    conf.insert_json5("mode", json.dumps("client"))
    conf.insert_json5("scouting/multicast/enabled", "false")
    conf.insert_json5("transport/shared_memory/enabled", "false")  # as on the plain bus (zenoh_config)
    conf.insert_json5("connect/endpoints", json.dumps([cfg.hub]))
    _tls_link(conf, tls_files(cfg.tls, cfg.identity), "connect")
    return conf


def hub_config(cfg: BusConfig, access_control: dict, name: str = "hub") -> zenoh.Config:
    """The secure hub: a router listening on `cfg.hub` over mutual TLS with certificate `name`,
    enforcing `access_control` (bus/acl.py) on its clients."""
    if not cfg.hub.startswith("tls/"):
        raise BusError(f"--hub {cfg.hub}: a secure hub listens over TLS; give tls/HOST:PORT")
    conf = zenoh.Config()
    conf.insert_json5("mode", json.dumps("router"))
    conf.insert_json5("scouting/multicast/enabled", "false")
    conf.insert_json5("transport/shared_memory/enabled", "false")  # as on the plain bus (zenoh_config)
    conf.insert_json5("listen/endpoints", json.dumps([cfg.hub]))
    _tls_link(conf, tls_files(cfg.tls, name), "listen")
    conf.insert_json5("access_control", json.dumps(access_control))
    return conf


def open_hub(cfg: BusConfig, access_control: dict) -> zenoh.Session:
    """Open the secure hub (a router session in this process); BusError with the fix if the port is taken."""
    conf = hub_config(cfg, access_control)
    try:
        session = zenoh.open(conf)
    except Exception as exc:
        cause = _cause(exc)
        raise BusError(f"cannot open the secure hub on {cfg.hub}: {cause}; is another hub serving it? choose a free "
                       f"--hub tls/HOST:PORT") from None
    _close_at_exit(session)
    return session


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
        elif cfg.tls:
            fix = (f"is the secure hub up at {cfg.hub}, and were {cfg.tls}'s keys made by the same `maic keys` "
                   f"as the hub's (same CA, a hub certificate naming that address)?")
        elif cfg.serve_hub:
            fix = "is another maic world or swarm serving it? stop it, or choose a free --hub tcp/127.0.0.1:PORT"
        else:
            fix = "check --hub (the endpoint the world or the swarm listens on)"
        cause = _cause(exc)
        raise BusError(f"cannot open a Zenoh session ({where}): {cause}; {fix}") from None
    _close_at_exit(session)
    return session


def _cause(exc: Exception) -> str:
    """Zenoh's error on one line, without its Rust source locations."""
    return re.sub(r"\s+at \S+\.rs:\d+\.?", "", " ".join(str(exc).split()))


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
