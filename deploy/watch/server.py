"""`maic watch`'s web server (aiohttp): the page, its assets, and one WebSocket that streams events.

Zenoh's threads append digested payloads to a deque (thread-safe appends, no wake-up of the loop
per payload: a 2-agent evaluation sends a few thousand a second); every TICK the loop drains it
into WatchState and sends the queued events, as one JSON array, to every connected page. A page that connects
gets a snapshot first, so the watcher may start before or after the swarm. Every asset ships in
deploy/watch/static (no CDN: these machines and many labs have no internet).
"""
from __future__ import annotations

import asyncio
import collections
import json
import logging
import math
from pathlib import Path
from typing import Any

from aiohttp import WSMsgType, web

from bus.session import BusConfig
from deploy.watch.observer import Observer
from deploy.watch.state import WatchState

log = logging.getLogger("maic.watch")

STATIC = Path(__file__).with_name("static")
TICK = 0.1  # seconds between two pushes to the pages


def _json(events: list[dict]) -> str:
    def clean(x: Any) -> Any:  # JSON has no inf/nan: null
        if isinstance(x, float) and not math.isfinite(x):
            return None
        if isinstance(x, dict):
            return {k: clean(v) for k, v in x.items()}
        if isinstance(x, list):
            return [clean(v) for v in x]
        return x

    return json.dumps(clean(events), separators=(",", ":"))


class Watch:
    """The server: state, pages, the observer session."""

    def __init__(self, run: str, bus: BusConfig, every: float = 2.0):
        self.state = WatchState(run, every)
        self.run, self.bus = run, bus
        self.pages: set[web.WebSocketResponse] = set()
        self.observer: Observer | None = None
        self.inbox: collections.deque[tuple[str, tuple]] = collections.deque(maxlen=100_000)

    def app(self) -> web.Application:
        app = web.Application()
        app.router.add_get("/", self._index)
        app.router.add_get("/ws", self._ws)
        app.router.add_get("/state.json", self._state)
        app.router.add_static("/static/", STATIC)
        app.on_startup.append(self._start)
        app.on_cleanup.append(self._stop)
        return app

    # ------------------------------------------------------------------------------ lifecycle

    async def _start(self, app: web.Application) -> None:
        self.observer = Observer(self.run, self.bus, self._deliver)
        await asyncio.get_running_loop().run_in_executor(None, self.observer.open)
        app["pusher"] = asyncio.create_task(self._push())

    async def _stop(self, app: web.Application) -> None:
        app["pusher"].cancel()
        for ws in list(self.pages):
            await ws.close()
        if self.observer is not None:
            await asyncio.get_running_loop().run_in_executor(None, self.observer.close)

    def _deliver(self, what: str, args: tuple) -> None:
        """Zenoh's threads: queue the payload for the loop's next tick (deque.append is thread-safe)."""
        if len(self.inbox) == self.inbox.maxlen and self.observer is not None:  # the loop is stuck: counted, not silent
            self.observer.drops.drop("backlog", f"more than {self.inbox.maxlen} payloads waiting for the page's loop")
        self.inbox.append((what, args))

    def _apply(self, what: str, args: tuple) -> None:
        try:
            {"alive": self.state.on_alive, "payload": self.state.apply}[what](*args)  # observer.Deliver's two kinds
        except Exception as exc:  # a payload that fits the schema but not the state: dropped, never fatal
            if self.observer is not None:
                self.observer.drops.drop(args[0] if what == "payload" else what, f"{type(exc).__name__}: {exc}")

    async def _push(self) -> None:
        while True:
            await asyncio.sleep(TICK)
            while self.inbox:
                self._apply(*self.inbox.popleft())
            events = self.state.flush()
            if events and self.pages:
                text = _json(events)
                for ws in list(self.pages):
                    try:
                        await ws.send_str(text)
                    except (ConnectionError, RuntimeError):
                        self.pages.discard(ws)

    # ------------------------------------------------------------------------------ handlers

    async def _index(self, request: web.Request) -> web.StreamResponse:
        return web.FileResponse(STATIC / "index.html")

    async def _state(self, request: web.Request) -> web.Response:
        return web.Response(text=_json(self.state.snapshot()), content_type="application/json")

    async def _ws(self, request: web.Request) -> web.WebSocketResponse:
        ws = web.WebSocketResponse(heartbeat=20)
        await ws.prepare(request)
        await ws.send_str(_json(self.state.snapshot()))
        self.pages.add(ws)
        try:
            async for msg in ws:  # the page sends nothing that matters; this only waits for the close
                if msg.type == WSMsgType.ERROR:
                    break
        finally:
            self.pages.discard(ws)
        return ws


def serve(run: str, bus: BusConfig, host: str = "127.0.0.1", port: int = 8050, every: float = 2.0) -> None:
    """Run the server until Ctrl-C / SIGTERM; prints the page's URL first (port 0: a free one)."""
    import socket

    sock = socket.socket(socket.AF_INET, socket.SOCK_STREAM)
    sock.setsockopt(socket.SOL_SOCKET, socket.SO_REUSEADDR, 1)
    try:
        sock.bind((host, port))
    except OSError as exc:
        raise ValueError(f"--port {port}: cannot listen on {host}:{port} ({exc.strerror}); choose another port") from None
    url = f"http://{host}:{sock.getsockname()[1]}/"
    log.info("maic watch: %s (run %r, %s)", url, run, bus.zenoh_config or f"hub {bus.hub}")
    print(url, flush=True)
    web.run_app(Watch(run, bus, every).app(), sock=sock, print=None, handle_signals=True)
