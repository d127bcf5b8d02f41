"""`maic watch [--hub ENDPOINT] [--run NAME] [--port 8050] [--tls DIR]`: the live page of a running swarm."""
from __future__ import annotations

import argparse

from agents.swarm_config import ConfigError, SwarmConfig
from bus.session import DEFAULT_HUB, MODES


def add_commands(sub) -> None:
    p = sub.add_parser("watch", help="a live view of a running swarm in the browser (receive-only Zenoh session)")
    p.add_argument("--hub", default=DEFAULT_HUB, help=f"Zenoh endpoint of the swarm's hub (default: {DEFAULT_HUB}; "
                                                      "`maic swarm` prints its own)")
    p.add_argument("--run", default="maic", help="the run name of the swarm (default: maic)")
    p.add_argument("--port", type=int, default=8050, help="port of the page on --host (0 = a free one; default: 8050)")
    p.add_argument("--host", default="127.0.0.1", help="address the page listens on (default: 127.0.0.1)")
    p.add_argument("--tls", default="", help="secure mode: a folder made by `maic keys` (the observer's certificate)")
    p.add_argument("--zenoh-config", default="", help="a Zenoh JSON5 config file used as it is (instead of --hub)")
    p.add_argument("--zenoh-mode", default="peer", choices=MODES,
                   help="peer (the default) or client: the swarm's hub is a router (`maic swarm` of many agents)")
    p.add_argument("--every", type=float, default=2.0, help="seconds between two episode batches shown (default: 2)")
    p.add_argument("--parent-pid", type=int, default=0, help=argparse.SUPPRESS)
    p.set_defaults(func=cmd_watch)


def check(args: argparse.Namespace) -> SwarmConfig:
    """Every flag within what it allows, before anything opens: a one-line ConfigError. The bus flags are
    checked as the swarm's processes check theirs (SwarmConfig.check_bus)."""
    if not 0 <= args.port <= 65535:
        raise ConfigError(f"--port {args.port}: a TCP port, 0..65535 (0 = a free one)")
    if not args.every > 0:
        raise ConfigError(f"--every {args.every}: must be above 0")
    return SwarmConfig(run=args.run, hub=args.hub, tls=args.tls, zenoh_config=args.zenoh_config,
                       zenoh_mode=args.zenoh_mode).check_bus()


def cmd_watch(args: argparse.Namespace) -> int:
    from deploy.lifecycle import exit_now, install, setup_logging
    from deploy.watch.observer import observer_bus

    cfg = check(args)
    try:
        bus = observer_bus(cfg)
    except ValueError as exc:
        raise ConfigError(str(exc)) from None
    try:
        from deploy.watch.server import serve
    except ImportError as exc:
        raise ConfigError(f"maic watch needs aiohttp ({exc}); install it with pip install 'maic[watch]'") from None
    setup_logging("watch")
    install(args.parent_pid)
    serve(args.run, bus, args.host, args.port, args.every)
    exit_now(0)
