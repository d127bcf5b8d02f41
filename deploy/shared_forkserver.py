"""One warm fork server for many swarms: `python -m deploy.shared_forkserver PATH`, found through MAIC_FORK_SERVER.

Each `maic swarm` starts its own fork server (deploy/forkserver.py), whose imports — torch and maic,
2.4 s of CPU — are paid once per swarm. Whoever starts many swarms one after the other (a test suite,
a sweep of experiments) can keep one server for all of them: this one listens on a Unix socket at
PATH, and a supervisor whose environment names it (MAIC_FORK_SERVER=PATH) asks it for each child
instead of starting a server of its own.

A request is one SOCK_SEQPACKET message: JSON {argv, env, cwd} with the requester's stdin, stdout and
stderr attached (SCM_RIGHTS). The server forks; the child takes those three descriptors, the
requester's working directory and environment (in place of the server's), then runs what
deploy/forkserver.py's children run. The server answers the child's pid, and its exit code (as
subprocess gives it: −N for signal N) when it has reaped it. The server ends when its standard input
closes (its owner's end of a pipe). The rules fork imposes hold as in deploy/forkserver.py: the server
imports what that one preloads, opens no Zenoh session and starts no thread. Its socket is its owner's
alone (mode 0600): whoever can connect runs `maic` commands as that user.

    python -m deploy.shared_forkserver /run/user/$UID/maic-fork &     # stdin from a pipe you keep open
    MAIC_FORK_SERVER=/run/user/$UID/maic-fork maic swarm --eval ...

tests/conftest.py runs one per pytest worker; tests/test_shared_forkserver.py checks it.
"""
from __future__ import annotations

import contextlib
import json
import os
import selectors
import signal
import socket
import struct
import subprocess
import sys
import time
from typing import Sequence

from deploy.forkserver import PRELOAD, Signalled, _child

ENV = "MAIC_FORK_SERVER"
_CODE = struct.Struct("!q")


class ForkServerMissing(RuntimeError):
    """MAIC_FORK_SERVER names a socket where no server answers."""


def address() -> str | None:
    """The shared server's socket this process's environment names, if any."""
    return os.environ.get(ENV) or None


class Remote(Signalled):
    """A child forked by the shared server at `path`, with subprocess.Popen's pid, poll, wait, send_signal,
    kill and returncode (deploy/forkserver.Forked's interface)."""

    def __init__(self, path: str, argv: Sequence[str], connect_timeout: float = 60.0):
        self._sock = _connect(path, connect_timeout)
        request = json.dumps({"argv": list(argv), "env": dict(os.environ), "cwd": os.getcwd()}).encode()
        socket.send_fds(self._sock, [request], [0, 1, 2])
        self.pid = _CODE.unpack(_recv(self._sock))[0]
        self.returncode: int | None = None

    def poll(self) -> int | None:
        if self.returncode is None and _readable(self._sock, 0):
            self._read_code()
        return self.returncode

    def wait(self, timeout: float | None = None) -> int:
        if self.returncode is None:
            if not _readable(self._sock, timeout):
                raise subprocess.TimeoutExpired(f"forked {self.pid}", timeout or 0.0)
            self._read_code()
        return self.returncode

    def _read_code(self) -> None:
        data = self._sock.recv(_CODE.size)
        self._sock.close()
        if len(data) == _CODE.size:
            self.returncode = _CODE.unpack(data)[0]
            return
        # no code: the server ended before reaping the child (it ends when its owner closes it, after the swarms);
        # the child, in a session of its own, is killed so that nothing runs on unsupervised
        with contextlib.suppress(ProcessLookupError):
            os.kill(self.pid, signal.SIGKILL)
        self.returncode = -signal.SIGKILL


def _readable(sock: socket.socket, timeout: float | None) -> bool:
    with selectors.DefaultSelector() as sel:
        sel.register(sock, selectors.EVENT_READ)
        return bool(sel.select(timeout))


def _recv(sock: socket.socket) -> bytes:
    data = sock.recv(_CODE.size)
    if len(data) != _CODE.size:
        raise OSError("the shared fork server closed the connection without forking")
    return data


def _connect(path: str, timeout: float) -> socket.socket:
    """Connect, waiting while the server is still importing (its socket appears once it is ready); a folder that
    does not exist is no server starting."""
    deadline = time.monotonic() + timeout
    while True:
        sock = socket.socket(socket.AF_UNIX, socket.SOCK_SEQPACKET)
        try:
            sock.connect(path)
            return sock
        except (FileNotFoundError, ConnectionRefusedError):
            sock.close()
            if time.monotonic() > deadline or not os.path.isdir(os.path.dirname(os.path.abspath(path))):
                raise ForkServerMissing(f"{ENV}={path}: no shared fork server answers there (start one with "
                                        f"`python -m deploy.shared_forkserver {path}`, or unset {ENV})") from None
            time.sleep(0.05)


def serve(path: str) -> None:
    """Preload, listen at `path`, fork a child per request until standard input closes."""
    import importlib

    for module in PRELOAD:
        importlib.import_module(module)
    listener = socket.socket(socket.AF_UNIX, socket.SOCK_SEQPACKET)
    listener.bind(path + ".tmp")
    os.chmod(path + ".tmp", 0o600)  # whoever may connect runs `maic` commands as this user: its owner alone
    listener.listen(64)
    os.rename(path + ".tmp", path)  # the socket appears listening: a client never meets a bound, deaf one
    wake_r, wake_w = os.pipe()
    os.set_blocking(wake_w, False)
    signal.set_wakeup_fd(wake_w)
    signal.signal(signal.SIGCHLD, lambda *_: None)
    children: dict[int, socket.socket] = {}
    sel = selectors.DefaultSelector()
    sel.register(listener, selectors.EVENT_READ, "request")
    sel.register(wake_r, selectors.EVENT_READ, "reap")
    sel.register(sys.stdin, selectors.EVENT_READ, "owner")
    try:
        while True:
            for key, _ in sel.select():
                if key.data == "request":
                    conn, _ = listener.accept()
                    _fork(conn, children, closing=(listener, sel, wake_r, wake_w))
                elif key.data == "reap":
                    os.read(wake_r, 4096)
                    _reap(children)
                elif not sys.stdin.buffer.read1(4096):
                    return
    finally:
        with contextlib.suppress(OSError):
            os.unlink(path)


def _fork(conn: socket.socket, children: dict[int, socket.socket], closing) -> None:
    fds: list[int] = []
    try:
        message, fds, _, _ = socket.recv_fds(conn, 1 << 20, 3)
        request = json.loads(message)
        if len(fds) != 3 or not (isinstance(request, dict) and isinstance(request.get("argv"), list)
                                 and isinstance(request.get("env"), dict) and isinstance(request.get("cwd"), str)):
            raise ValueError("not a request")
    except (OSError, ValueError):  # not one of Remote's requests: dropped, the requester sees the connection close
        for fd in fds:
            os.close(fd)
        conn.close()
        return
    pid = os.fork()
    if pid == 0:  # the child: the requester's descriptors, directory and environment, then the command
        listener, sel, wake_r, wake_w = closing
        signal.set_wakeup_fd(-1)
        signal.signal(signal.SIGCHLD, signal.SIG_DFL)
        for sock in (listener, conn, *children.values()):
            sock.close()
        sel.close()
        os.close(wake_r)
        os.close(wake_w)
        for target, fd in enumerate(fds):
            os.dup2(fd, target)
            if fd > 2:
                os.close(fd)
        os.chdir(request["cwd"])
        os.environ.clear()
        os.environ.update(request["env"])
        _child(request["argv"])
        os._exit(0)  # _child leaves by os._exit itself
    for fd in fds:
        os.close(fd)
    try:
        conn.send(_CODE.pack(pid))
        children[pid] = conn
    except OSError:  # the requester is gone already: its child runs on and is reaped all the same
        conn.close()


def _reap(children: dict[int, socket.socket]) -> None:
    while True:
        try:
            pid, status = os.waitpid(-1, os.WNOHANG)
        except ChildProcessError:
            return
        if pid == 0:
            return
        conn = children.pop(pid, None)
        if conn is not None:
            try:
                conn.send(_CODE.pack(os.waitstatus_to_exitcode(status)))
            except OSError:
                pass
            conn.close()


if __name__ == "__main__":
    sys.stdout.reconfigure(line_buffering=True)
    sys.stderr.reconfigure(line_buffering=True)
    serve(sys.argv[1])
