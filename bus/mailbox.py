"""A thread-safe store between Zenoh callback threads and a process's main loop.

Callbacks `put` decoded payloads under keys of their choosing; the main thread waits with
`wait_for(ready, timeout)`, where `ready` inspects (and may pop) items under the lock and returns
a value once what it waits for is there. Every wait has a timeout, so the caller can raise an
error that names what is missing.
"""
from __future__ import annotations

import threading
import time
from typing import Any, Callable, Hashable, TypeVar

T = TypeVar("T")


class Mailbox:
    def __init__(self) -> None:
        self._items: dict[Hashable, Any] = {}
        self._cond = threading.Condition()

    def put(self, key: Hashable, value: Any, replace: bool = True) -> None:
        with self._cond:
            if replace or key not in self._items:
                self._items[key] = value
            self._cond.notify_all()

    def append(self, key: Hashable, value: Any, limit: int = 16) -> bool:
        """Add a candidate under `key` (a list): the reader takes the first that fits, so a malformed
        payload that arrived first cannot shut out the genuine one. The newest `limit` are kept;
        True when the oldest had to go (the caller counts it as dropped)."""
        with self._cond:
            box = self._items.setdefault(key, [])
            box.append(value)
            evicted = len(box) > limit
            if evicted:
                del box[0]
            self._cond.notify_all()
            return evicted

    def get(self, key: Hashable, default: Any = None) -> Any:
        with self._cond:
            return self._items.get(key, default)

    def pop(self, key: Hashable, default: Any = None) -> Any:
        with self._cond:
            return self._items.pop(key, default)

    def discard(self, predicate: Callable[[Hashable], bool]) -> int:
        """Remove every item whose key matches; returns how many."""
        return len(self.take(predicate))

    def take(self, predicate: Callable[[Hashable], bool]) -> list[tuple[Hashable, Any]]:
        """Remove and return every (key, value) whose key matches (so that the caller can count them)."""
        with self._cond:
            doomed = [(k, v) for k, v in self._items.items() if predicate(k)]
            for k, _ in doomed:
                del self._items[k]
            return doomed

    def keys(self) -> list[Hashable]:
        with self._cond:
            return list(self._items)

    def notify(self) -> None:
        """Wake the waiters (after a change they should look at that is not an item)."""
        with self._cond:
            self._cond.notify_all()

    def wait_for(self, ready: Callable[[dict[Hashable, Any]], T | None], timeout: float) -> T | None:
        """Call ready(items) under the lock until it returns something else than None, or time out (None)."""
        deadline = time.monotonic() + timeout
        with self._cond:
            while True:
                out = ready(self._items)
                if out is not None:
                    return out
                left = deadline - time.monotonic()
                if left <= 0:
                    return None
                self._cond.wait(min(left, 0.5))
