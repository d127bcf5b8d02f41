"""Datasets through torchvision, held in memory as tensors: images (B, C, H, W) in [0, 1], labels (B,).

The dataset directory comes from --data-dir, else $MAIC_DATA_DIR, else ~/.cache/maic/data; a
missing dataset is downloaded only when `download` is true (the CLI's default), and a missing or
corrupt one is a DataError that says where it looked and how to fix it.
"""
from __future__ import annotations

import os
from dataclasses import dataclass
from pathlib import Path

import numpy as np
import torch

DATASETS = ("mnist", "fashion-mnist", "kmnist", "cifar10")
DEFAULT_DATA_DIR = "~/.cache/maic/data"


class DataError(RuntimeError):
    """A dataset that cannot be read; the message says where it looked and what to do."""


@dataclass
class ImageSet:
    images: torch.Tensor  # (B, C, H, W) float32 in [0, 1]
    labels: torch.Tensor  # (B,) long
    classes: int
    name: str

    def __len__(self) -> int:
        return len(self.labels)

    def subset(self, count: int | None) -> "ImageSet":
        if not count or count >= len(self):
            return self
        return ImageSet(self.images[:count], self.labels[:count], self.classes, self.name)


def data_dir(explicit: str | os.PathLike | None = None) -> Path:
    return Path(explicit or os.environ.get("MAIC_DATA_DIR") or DEFAULT_DATA_DIR).expanduser()


def _torchvision_class(name: str):
    import torchvision.datasets as tvd

    return {"mnist": tvd.MNIST, "fashion-mnist": tvd.FashionMNIST, "kmnist": tvd.KMNIST, "cifar10": tvd.CIFAR10}[name]


def load_dataset(name: str = "mnist", train: bool = True, root: str | os.PathLike | None = None, download: bool = True) -> ImageSet:
    name = name.lower()
    if name not in DATASETS:
        raise DataError(f"unknown dataset {name!r}; choose one of {', '.join(DATASETS)}")
    where = data_dir(root)
    cls = _torchvision_class(name)
    split = "train" if train else "test"
    try:
        try:
            ds = cls(root=str(where), train=train, download=False)
        except RuntimeError:
            if not download:
                raise
            ds = cls(root=str(where), train=train, download=True)
    except Exception as exc:  # torchvision raises RuntimeError, OSError, ValueError, EOFError... for bad files
        raise DataError(
            f"cannot read the {name} {split} set under {where} ({type(exc).__name__}: {exc}). "
            f"Point --data-dir or MAIC_DATA_DIR at a folder holding {cls.__name__}/raw (torchvision's layout), "
            f"or allow the download (it needs internet)."
        ) from None
    data = ds.data
    array = data.numpy() if isinstance(data, torch.Tensor) else np.asarray(data)
    if array.ndim == 3:  # (B, H, W) grey
        array = array[:, None]
    else:  # (B, H, W, C)
        array = array.transpose(0, 3, 1, 2)
    images = torch.from_numpy(np.ascontiguousarray(array)).float().div_(255.0)
    labels = torch.as_tensor(np.asarray(ds.targets), dtype=torch.long)
    if len(images) != len(labels) or len(images) == 0:
        raise DataError(f"the {name} {split} set under {where} is corrupt: {len(images)} images, {len(labels)} labels")
    return ImageSet(images, labels, len(ds.classes), name)
