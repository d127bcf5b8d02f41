"""Polling a running `maic watch` the way a script would: GET /state.json (tests/test_watch.py, test_secure.py)."""
from __future__ import annotations

import json
import threading
import time
import urllib.request


def poll_state(port: int, stop: threading.Event, seen: dict[str, int]) -> None:
    """GET /state.json of the watcher on `port` until `stop`; `seen[type]` is the most events of each type it held."""
    while not stop.is_set():
        try:
            with urllib.request.urlopen(f"http://127.0.0.1:{port}/state.json", timeout=2) as r:
                events = json.loads(r.read())
        except OSError:
            events = []
        for kind in {e["type"] for e in events}:
            seen[kind] = max(seen.get(kind, 0), sum(e["type"] == kind for e in events))
        time.sleep(0.2)
