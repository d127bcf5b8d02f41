"""Shared fixtures of the core test suite.

MNIST is found where the CLI looks for it ($MAIC_DATA_DIR, else the download cache
~/.cache/maic/data) and read with download=False: nothing is ever downloaded, and a test that
needs MNIST fails, saying how to point at it, when it is absent (a skip would hide that the
suite did not run).

The swarm fixtures: `swarm` starts `maic swarm ...` in the background (tests/support/swarm.py) and
checks that no process is left behind; every swarm of a worker forks its children from one shared
fork server (`shared_fork_server`; `own_fork_server` for the tests of a lone swarm's own);
`checkpoint` is one small trained checkpoint for the whole session; `test_set` the MNIST test set.
Slow tests (processes, training) are marked `slow`: `python -m pytest -m "not slow" -n auto` is the quick tier; `-n auto` (pytest-xdist, the README's command) spreads
the tests over the cores, slow ones first, with the tests of one expensive fixture in one worker.
"""
from __future__ import annotations

import os
import shutil
import subprocess
import sys
import tempfile
from pathlib import Path

import pytest
import torch

from agents.data import ImageSet, load_dataset
from agents.sources import data_dir
from deploy import shared_forkserver
from support.swarm import Swarm, stop_all

# One torch thread unless MAIC_TEST_THREADS says otherwise: the development machines have two
# cores shared by several jobs, and two spinning OpenMP threads there run the training tests up to
# ten times slower than one.
torch.set_num_threads(int(os.environ.get("MAIC_TEST_THREADS") or 1))


@pytest.fixture(scope="session")
def mnist_dir() -> Path:
    """The folder holding MNIST/raw, as `maic --data-dir` would take it."""
    where = data_dir()
    raw = where / "MNIST" / "raw"
    if not raw.is_dir():
        pytest.fail(f"MNIST not found: no {raw}. Set MAIC_DATA_DIR to a folder holding MNIST/raw "
                    "(torchvision's layout), or download it once with `maic train` (it caches under "
                    "~/.cache/maic/data).", pytrace=False)
    return where


def _keep(ds: ImageSet, count: int) -> ImageSet:
    # a copy, so the full 60k-image tensor is freed once the fixture is built
    return ImageSet(ds.images[:count].clone(), ds.labels[:count].clone(), ds.classes, ds.name)


@pytest.fixture(scope="session")
def mnist_train(mnist_dir: Path) -> ImageSet:
    """The first 5000 MNIST training images."""
    return _keep(load_dataset("mnist", True, mnist_dir, download=False), 5000)


@pytest.fixture(scope="session")
def mnist_test(mnist_dir: Path) -> ImageSet:
    """The first 2000 MNIST test images."""
    return _keep(load_dataset("mnist", False, mnist_dir, download=False), 2000)


def random_images(count: int, channels: int = 1, height: int = 12, width: int = 12, classes: int = 10, seed: int = 0) -> ImageSet:
    """A synthetic ImageSet of uniform-noise images with arbitrary labels."""
    g = torch.Generator().manual_seed(seed)
    images = torch.rand(count, channels, height, width, generator=g)
    labels = torch.randint(0, classes, (count,), generator=g)
    return ImageSet(images, labels, classes, "random")


@pytest.fixture
def make_images():
    """The factory random_images(count, channels, height, width, classes, seed): no dataset needed."""
    return random_images


# ------------------------------------------------------------------------------------ tiers

# a test using one starts processes or trains: it must be marked slow
PROCESS_FIXTURES = {"swarm", "checkpoint", "undisturbed"}


def pytest_collection_modifyitems(config, items):
    """Keep the quick tier (`-m "not slow"`) quick: a test that starts swarms or trains the shared checkpoint and
    is not marked slow is a collection error, not a silent minute in the edit loop."""
    unmarked = [item.nodeid for item in items
                if PROCESS_FIXTURES & set(getattr(item, "fixturenames", ())) and item.get_closest_marker("slow") is None]
    if unmarked:
        raise pytest.UsageError(f"mark these @pytest.mark.slow (they use {sorted(PROCESS_FIXTURES)}): {unmarked}")
    _schedule_for_workers(items)


# an expensive session fixture: its tests run in one xdist worker, so that it is built once per run
SHARED_ONCE = ("undisturbed",)


def _schedule_for_workers(items) -> None:
    """For `pytest -n auto --dist loadgroup` (the README's command): slow tests first, so the quick ones fill the
    workers' tails instead of one long test ending the run alone; and the tests that share a module-scoped
    fixture, or a SHARED_ONCE session fixture, in one xdist group (one worker), so the fixture is built once.
    Without xdist the marks do nothing and only the order changes (tests are independent of it)."""
    items.sort(key=lambda item: item.get_closest_marker("slow") is None)  # stable: file order within each tier
    for item in items:
        shared = [n for n in SHARED_ONCE if n in getattr(item, "fixturenames", ())]
        info = getattr(item, "_fixtureinfo", None)  # name2fixturedefs: the fixtures the test uses, and theirs
        module_scoped = info is not None and any(d and d[-1].scope == "module" for d in info.name2fixturedefs.values())
        if shared or module_scoped:
            item.add_marker(pytest.mark.xdist_group(shared[0] if shared else item.module.__name__))


# ------------------------------------------------------------------------------------ swarms


@pytest.fixture(scope="session", autouse=True)
def shared_fork_server(request):
    """One warm fork server per worker for every swarm of the session (deploy/shared_forkserver.py): each `maic
    swarm` a test starts forks its children from it, through MAIC_FORK_SERVER in the environment the test's
    processes inherit, instead of starting a server of its own (2.4 s of CPU each). Only where slow tests (the
    ones with processes) run; the tests of a lone swarm's own server ask for `own_fork_server`."""
    if os.environ.get(shared_forkserver.ENV) or not any(item.get_closest_marker("slow") for item in request.session.items):
        yield None
        return
    path = os.path.join(tempfile.mkdtemp(prefix="maic-fork-"), "socket")  # a Unix socket's path: ≤ 107 bytes
    server = subprocess.Popen([sys.executable, "-m", "deploy.shared_forkserver", path], stdin=subprocess.PIPE,
                              env={**os.environ, "PYTHONUNBUFFERED": "1"})
    os.environ[shared_forkserver.ENV] = path
    try:
        yield path
    finally:
        os.environ.pop(shared_forkserver.ENV, None)
        server.stdin.close()  # its owner's end: the server ends
        server.wait(timeout=30)
        shutil.rmtree(os.path.dirname(path), ignore_errors=True)


@pytest.fixture
def own_fork_server(monkeypatch):
    """This test's swarms start their own fork server (deploy/forkserver.py), as a lone `maic swarm` does."""
    monkeypatch.delenv(shared_forkserver.ENV, raising=False)


@pytest.fixture
def swarm(tmp_path, mnist_dir):
    """Start swarms with swarm(*args) (in tmp_path); every one is stopped at the end and must leave no process behind."""
    started: list[Swarm] = []

    def start(*args: str) -> Swarm:
        s = Swarm(*args, cwd=tmp_path, data=mnist_dir)
        started.append(s)
        return s

    yield start
    orphans = stop_all(started)
    assert not orphans, f"orphan processes {orphans}"


@pytest.fixture(scope="session")
def test_set(mnist_dir) -> ImageSet:
    """The whole MNIST test set (10,000 images)."""
    return load_dataset("mnist", False, mnist_dir, download=False)


@pytest.fixture(scope="session")
def data_env(mnist_dir):
    """MAIC_DATA_DIR set to the suite's MNIST for every process a test starts, until the session ends."""
    old = os.environ.get("MAIC_DATA_DIR")
    os.environ["MAIC_DATA_DIR"] = str(mnist_dir)
    yield mnist_dir
    if old is None:
        os.environ.pop("MAIC_DATA_DIR", None)
    else:
        os.environ["MAIC_DATA_DIR"] = old


@pytest.fixture(scope="session")
def undisturbed(data_env, tmp_path_factory):
    """tests/support/chaos_run.py's training, undisturbed, once per session: (its folder, deploy/chaos.digest of it).
    The chaos tests of tests/test_chaos.py and tests/test_netns.py must end with these bits."""
    from deploy import chaos
    from support.chaos_run import ARGS, UPDATES

    out = tmp_path_factory.mktemp("undisturbed") / "run"
    rep = chaos.run(ARGS, out, timeout=300)
    assert rep.rc == 0 and not rep.leftovers, rep.text[-3000:]
    d = chaos.digest(out)
    assert d["checkpoint"]["weights_version"] == UPDATES and len(d["rows"]) == 3 and len(d["updates"]) == UPDATES
    return out, d


@pytest.fixture(scope="session")
def checkpoint(tmp_path_factory, mnist_dir) -> Path:
    """A small checkpoint of the core trainer (3 agents): some perception and a policy that moves.
    One per run: every test that needs a trained throwaway checkpoint shares it (read-only); under xdist
    the first worker to need it trains it into the run's shared temporary folder, the others wait and read it."""
    from filelock import FileLock

    from learner.config import TrainConfig
    from learner.train import train

    worker = os.environ.get("PYTEST_XDIST_WORKER")
    root = tmp_path_factory.getbasetemp().parent if worker else tmp_path_factory.getbasetemp()
    out = root / "shared-checkpoint"
    with FileLock(str(root / "shared-checkpoint.lock")):
        if not (out / "last.pt").is_file():
            cfg = TrainConfig(agents=3, graph="complete", train_subset=512, test_subset=100, epochs_walk=1, epochs_policy=1,
                              rollouts=2, lr=3e-3, lr_policy=3e-3, reward="ce", data_dir=str(mnist_dir), download=False,
                              threads=1, out=str(out), progress=False)
            return train(cfg)
    return out / "last.pt"
