"""Shared fixtures of the core test suite.

MNIST is found where the CLI looks for it ($MAIC_DATA_DIR, else the download cache
~/.cache/maic/data) and read with download=False: nothing is ever downloaded, and a test that
needs MNIST fails, saying how to point at it, when it is absent (a skip would hide that the
suite did not run).
"""
from __future__ import annotations

import os
from pathlib import Path

import pytest
import torch

from agents.data import ImageSet, data_dir, load_dataset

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
