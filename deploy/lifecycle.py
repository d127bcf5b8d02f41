"""What every swarm process does the same way: logging, SIGTERM, dying with its parent, and leaving fast.

A swarm process must never outlive `maic swarm`: SIGTERM (the supervisor's shutdown) raises
Shutdown in the main thread, so `finally` blocks close the Zenoh session and the process exits; a
watchdog thread sends SIGTERM to its own process when the parent it was started by is gone (the
supervisor was SIGKILLed), so no orphan stays behind.
"""
from __future__ import annotations

import logging
import os
import signal
import sys
import threading
import time


class Shutdown(BaseException):
    """SIGTERM or SIGINT arrived: unwind (closing sessions in finally) and exit."""

    def __init__(self, signum: int):
        super().__init__(f"signal {signal.Signals(signum).name}")
        self.signum = signum


def setup_logging(name: str, level: int = logging.INFO) -> logging.Logger:
    """One line per event on stderr, prefixed with the process's role, e.g. '[agent 1]'."""
    handler = logging.StreamHandler(sys.stderr)
    handler.setFormatter(logging.Formatter(f"[{name}] %(message)s"))
    root = logging.getLogger("maic")
    root.handlers[:] = [handler]
    root.setLevel(level)
    root.propagate = False
    return root


def _raise_shutdown(signum, _frame):
    raise Shutdown(signum)


def install(parent_pid: int = 0) -> None:
    """SIGTERM/SIGINT -> Shutdown in the main thread; with parent_pid, die when that parent does."""
    signal.signal(signal.SIGTERM, _raise_shutdown)
    signal.signal(signal.SIGINT, _raise_shutdown)
    if parent_pid > 0:
        threading.Thread(target=_watch_parent, args=(parent_pid,), name="parent-watchdog", daemon=True).start()


def alive(pid: int) -> bool:
    """Whether process `pid` runs (a zombie does not)."""
    try:
        os.kill(pid, 0)
    except ProcessLookupError:
        return False
    except PermissionError:
        return True
    try:
        with open(f"/proc/{pid}/stat") as fh:
            return fh.read().rsplit(")", 1)[1].split()[0] != "Z"
    except OSError:  # no /proc: the signal said it exists
        return True


def _watch_parent(parent_pid: int) -> None:
    """The supervisor `parent_pid` is our parent (exec'd child), or the fork server's client (a forked
    child, deploy/forkserver.py): either way, its end is ours."""
    direct = os.getppid() == parent_pid
    while True:
        if (os.getppid() != parent_pid) if direct else not alive(parent_pid):
            logging.getLogger("maic").error("parent process %d is gone: shutting down", parent_pid)
            os.kill(os.getpid(), signal.SIGTERM)
            return
        time.sleep(0.25)


def exit_now(rc: int) -> None:
    """Leave without the interpreter's teardown: with torch loaded it takes seconds (3.7 s measured
    here) after everything is already closed and written; sessions are closed, files flushed."""
    logging.shutdown()
    sys.stdout.flush()
    sys.stderr.flush()
    os._exit(rc)
