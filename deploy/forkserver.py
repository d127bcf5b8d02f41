"""The swarm's processes forked from one preloaded parent, so that torch and maic are imported once.

Every `maic swarm` process used to be a fresh interpreter (`python -m deploy.cli agent ...`) that paid
`import torch` again: 2.3 s of CPU and ~350 MB of PSS each, so 64 agents did not fit in 24 GB. Here
the supervisor asks Python's multiprocessing *forkserver* for each child: a server process, started
by exec (so it shares nothing with the supervisor's Zenoh session) before any child, imports PRELOAD
once — torch, the agent, the world, the learner — and forks a child
per request. The children share those pages copy-on-write (PSS splits them), and a child is running
its own code milliseconds after the request. The rules fork imposes (bus/session.py, DESIGN.md) hold
by construction: the server opens no Zenoh session and runs no torch parallel region before it
forks, and each child sets its torch threads itself (AgentNode.serve and the others do).

A forked child is still one OS process with its own Zenoh session, started exactly as the exec'd
one was: `deploy.cli.main(argv)` with the same argv, in a session of its own (setsid, so Ctrl-C
reaches only the supervisor). It is not the supervisor's child but the server's, so the supervisor
learns of its exit through multiprocessing's sentinel, and the child watches the supervisor's pid
(deploy/lifecycle.py) instead of its parent's. `Forked` gives the supervisor the part of
subprocess.Popen's interface it uses, so both ways of starting share one supervisor.
"""
from __future__ import annotations

import contextlib
import importlib
import logging
import multiprocessing
import multiprocessing.forkserver
import os
import signal
import subprocess
import sys
from pathlib import Path
from typing import Iterator, Sequence

# what the server imports once (its import cost and memory are then shared by every child); no torch._dynamo,
# which only torch.optim would import: the learner's optimizer is learner/adam.py's
PRELOAD = ["deploy.forkserver_preload"]

log = logging.getLogger("maic.swarm")

ENTRY = "deploy.cli:main"  # pyproject.toml's [project.scripts] maic
_context = None
_announced = False


def context():
    """The forkserver context, made once per supervisor (the server starts with the first child)."""
    global _context
    if _context is None:
        _context = multiprocessing.get_context("forkserver")
        _context.set_forkserver_preload(PRELOAD)
    return _context


def start_early() -> None:
    """Start the server now (it preloads while the supervisor opens the hub and writes the plan)."""
    context()
    multiprocessing.forkserver.ensure_running()
    _announce()


def stop() -> None:
    """Stop the server and reap it, once the supervisor has reaped its children: no process of the swarm
    outlives the supervisor (the server would exit by itself when the supervisor's end of its pipe closes,
    but only after the supervisor, a moment that a busy machine stretches)."""
    server = multiprocessing.forkserver._forkserver
    if getattr(server, "_forkserver_pid", None) is not None:
        with contextlib.suppress(OSError, AttributeError):  # (multiprocessing's own stop, private since 3.4)
            server._stop()


def _announce() -> None:
    """Log the server's pid once, in the children's words, so that whoever collects pids sees it too."""
    global _announced
    server = getattr(multiprocessing.forkserver._forkserver, "_forkserver_pid", None)
    if server and not _announced:
        _announced = True
        log.info("started fork server (pid %d)", server)


def _child(argv: list[str]) -> None:
    """Run in the forked child: a session of its own, default signals, then the command itself, through
    the `maic` script's own entry point (ENTRY, by name as an exec'd child finds it by its argv)."""
    os.setsid()
    _name_process(argv)
    signal.signal(signal.SIGINT, signal.SIG_DFL)
    signal.signal(signal.SIGTERM, signal.SIG_DFL)
    module, _, name = ENTRY.partition(":")
    main = getattr(importlib.import_module(module), name)
    sys.argv = ["maic", *argv]
    code = main(argv)
    sys.stdout.flush()
    sys.stderr.flush()
    os._exit(code if isinstance(code, int) else 0)


def _name_process(argv: list[str]) -> None:
    """Name the child by its role (`maic-agent-3`, `maic-learner`) where top and ps show it: the forked
    children's command lines are all the server's. Linux keeps 15 bytes; elsewhere nothing happens."""
    role = argv[0] if argv else "child"
    if "--id" in argv[:-1]:
        role += "-" + argv[argv.index("--id") + 1]
    with contextlib.suppress(OSError):
        Path("/proc/self/comm").write_text(f"maic-{role}"[:15])


@contextlib.contextmanager
def _no_main() -> Iterator[None]:
    """Hide the supervisor's __main__ from multiprocessing while it starts a child: the target lives in
    this module, so the child needs no copy of __main__ (re-running `python -m deploy.cli` as
    __mp_main__ in every child only costs time and warns that deploy.cli is already imported)."""
    main = sys.modules["__main__"]
    saved = {k: main.__dict__[k] for k in ("__spec__", "__file__") if k in main.__dict__}
    main.__dict__.update({"__spec__": None})
    main.__dict__.pop("__file__", None)
    try:
        yield
    finally:
        main.__dict__.update(saved)


class Signalled:
    """send_signal and kill as subprocess.Popen has them, for a child class with pid and poll()."""

    pid: int

    def poll(self) -> int | None:
        raise NotImplementedError

    def send_signal(self, sig: int) -> None:
        if self.poll() is None:
            os.kill(self.pid, sig)

    def kill(self) -> None:
        self.send_signal(signal.SIGKILL)


class Forked(Signalled):
    """A forked child with subprocess.Popen's pid, poll, wait, send_signal, kill and returncode."""

    def __init__(self, argv: Sequence[str]):
        self._proc = context().Process(target=_child, args=(list(argv),), daemon=False)
        with _no_main():
            self._proc.start()
        _announce()
        self.pid = self._proc.pid
        self.returncode: int | None = None

    def poll(self) -> int | None:
        if self.returncode is None and not self._proc.is_alive():
            self._proc.join(0)
            self.returncode = self._proc.exitcode
        return self.returncode

    def wait(self, timeout: float | None = None) -> int:
        self._proc.join(timeout)
        if self.poll() is None:
            raise subprocess.TimeoutExpired(f"forked {self.pid}", timeout or 0.0)
        return self.returncode
