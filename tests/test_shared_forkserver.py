"""deploy/shared_forkserver.py: one warm server forks the children of many swarms, each child with its requester's
directory, environment and standard streams, and its exit reported as subprocess reports it.

The rest of the suite's swarms run through one such server per worker (tests/conftest.py); here a server of the
test's own is checked directly."""
from __future__ import annotations

import os
import signal
import socket
import subprocess
import sys
import time

import pytest

from deploy.shared_forkserver import ForkServerMissing, Remote, _connect


@pytest.fixture
def server(tmp_path):
    path = str(tmp_path / "s")
    proc = subprocess.Popen([sys.executable, "-m", "deploy.shared_forkserver", path], stdin=subprocess.PIPE)
    yield path, proc
    if proc.poll() is None:
        proc.stdin.close()
        proc.wait(timeout=30)


@pytest.mark.slow
def test_children_take_the_requesters_directory_environment_streams_and_exit(server, tmp_path, monkeypatch, capfd, mnist_dir):
    path, proc = server
    here = tmp_path / "here"
    here.mkdir()
    monkeypatch.chdir(here)
    monkeypatch.setenv("MAIC_DATA_DIR", str(mnist_dir))
    child = Remote(path, ["train", "--train-subset", "16", "--test-subset", "16", "--epochs-walk", "1", "--epochs-policy", "0",
                          "--batch-size", "16", "--no-download", "--out", "relative", "--threads", "1"])
    assert child.wait(timeout=120) == 0 and child.returncode == 0
    assert (here / "relative" / "last.pt").is_file()  # the requester's working directory, its MAIC_DATA_DIR
    assert "relative/last.pt" in capfd.readouterr().out  # the requester's stdout
    monkeypatch.setenv("MAIC_DATA_DIR", str(tmp_path / "nothing here"))
    failing = Remote(path, ["eval", "mnist-f4t7", "--no-download", "--test-subset", "8"])
    assert failing.wait(timeout=60) == 2  # a user error's exit code
    assert "nothing here" in capfd.readouterr().err  # the environment of this request, not the server's or the last one's
    assert proc.poll() is None  # the server serves on


@pytest.mark.slow
def test_a_killed_child_reports_the_signal_and_the_server_ends_with_its_owner(server):
    path, proc = server
    junk = ((b"not json", [0, 1, 2]), (b'{"argv": ["watch"]}', [0, 1, 2]), (b'{"argv": [], "env": {}, "cwd": "/"}', []))
    for message, fds in junk:
        raw = _connect(path, 60)  # a request that is not Remote's: dropped, the connection closed, no child
        socket.send_fds(raw, [message], fds)
        assert raw.recv(8) == b""
        raw.close()
    child = Remote(path, ["watch", "--hub", "tcp/127.0.0.1:9", "--port", "0"])
    assert child.poll() is None
    with pytest.raises(subprocess.TimeoutExpired):
        child.wait(timeout=0.5)
    assert os.getpgid(child.pid) == child.pid  # a session of its own, as deploy/forkserver.py's children
    child.kill()
    assert child.wait(timeout=30) == -signal.SIGKILL and child.poll() == -signal.SIGKILL
    child.send_signal(signal.SIGTERM)  # after its end: nothing to signal, no error
    orphan = Remote(path, ["watch", "--hub", "tcp/127.0.0.1:9", "--port", "0"])
    proc.stdin.close()  # the owner is done: the server ends, and a child it can no longer report on is ended too
    assert proc.wait(timeout=30) == 0
    assert not os.path.exists(path)
    assert orphan.wait(timeout=30) == -signal.SIGKILL
    deadline = time.monotonic() + 10
    while _alive(orphan.pid) and time.monotonic() < deadline:
        time.sleep(0.05)
    assert not _alive(orphan.pid)


def _alive(pid: int) -> bool:
    try:
        with open(f"/proc/{pid}/stat") as fh:
            return fh.read().rsplit(")", 1)[1].split()[0] != "Z"
    except OSError:
        return False


def test_no_server_is_one_clear_error(tmp_path):
    start = time.monotonic()
    with pytest.raises(ForkServerMissing, match="MAIC_FORK_SERVER"):
        _connect(str(tmp_path / "absent"), timeout=0.3)  # a folder that exists: waited for, then refused
    with pytest.raises(ForkServerMissing, match="python -m deploy.shared_forkserver"):
        _connect(str(tmp_path / "no such folder" / "s"), timeout=60)  # no folder: no server starting, at once
    assert time.monotonic() - start < 5


def test_maic_swarm_says_so_in_one_line(tmp_path, monkeypatch, capsys):
    from deploy.cli import main

    monkeypatch.setenv("MAIC_FORK_SERVER", str(tmp_path / "no such folder" / "s"))
    assert main(["swarm", "--eval", "mnist-f4t7", "--agents", "2", "--test-subset", "8", "--no-download",
                 "--data-dir", str(tmp_path)]) == 2
    err = capsys.readouterr().err.strip().splitlines()
    assert err[-1].startswith("maic: error:") and "no shared fork server answers there" in err[-1]
