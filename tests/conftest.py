"""Shared fixtures of the core test suite.

MNIST comes from $MAIC_DATA_DIR (falling back to ../shared/data beside the repository, the layout
of the development machines), read with download=False: tests that need it are skipped, with the
reason, when it is absent, and nothing is ever downloaded.
"""
from __future__ import annotations

import os
from pathlib import Path

import pytest
import torch

from agents.data import ImageSet, load_dataset

REPO = Path(__file__).resolve().parents[1]

# One torch thread unless MAIC_TEST_THREADS says otherwise: the development machines have two
# cores shared by several jobs, and two spinning OpenMP threads there run the training tests up to
# ten times slower than one.
torch.set_num_threads(int(os.environ.get("MAIC_TEST_THREADS") or 1))


def _mnist_dir() -> Path:
    explicit = os.environ.get("MAIC_DATA_DIR")
    return Path(explicit).expanduser() if explicit else REPO.parent / "shared" / "data"


@pytest.fixture(scope="session")
def mnist_dir() -> Path:
    where = _mnist_dir()
    raw = where / "MNIST" / "raw"
    if not raw.is_dir():
        pytest.skip(f"MNIST not found: no {raw} (set MAIC_DATA_DIR to a folder holding MNIST/raw)")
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
