"""The MNIST family's idx files, read without torchvision.

torchvision lays a downloaded MNIST, FashionMNIST or KMNIST out as ROOT/<class name>/raw/ with the
uncompressed idx files; agents/data.py reads them here when they are there. Importing torchvision
costs ~2.8 s of CPU per process (torchvision.models imports torch._dynamo), paid by every world,
learner and `maic train` rank; these are the same bytes torchvision reads (tests/test_data.py
compares images, labels and class names). A download, or any other set, still goes through it.
"""
from __future__ import annotations

from pathlib import Path

import numpy as np

FOLDERS = {"mnist": "MNIST", "fashion-mnist": "FashionMNIST", "kmnist": "KMNIST"}
IDX_CLASSES = {  # torchvision's `classes` of each (tests/test_data.py checks them against torchvision)
    "mnist": ("0 - zero", "1 - one", "2 - two", "3 - three", "4 - four", "5 - five", "6 - six", "7 - seven",
              "8 - eight", "9 - nine"),
    "fashion-mnist": ("T-shirt/top", "Trouser", "Pullover", "Dress", "Coat", "Sandal", "Shirt", "Sneaker", "Bag",
                      "Ankle boot"),
    "kmnist": ("o", "ki", "su", "tsu", "na", "ha", "ma", "ya", "re", "wo"),
}


def idx_files(root: Path, name: str, train: bool) -> tuple[Path, Path] | None:
    """The split's (images, labels) files under root in torchvision's layout, or None when either is missing."""
    if name not in FOLDERS:
        return None
    raw = root / FOLDERS[name] / "raw"
    prefix = "train" if train else "t10k"
    files = (raw / f"{prefix}-images-idx3-ubyte", raw / f"{prefix}-labels-idx1-ubyte")
    return files if all(f.is_file() for f in files) else None


def read_idx(path: Path, dims: int) -> np.ndarray:
    """An idx file of unsigned bytes (magic 00 00 08 <dims>, big-endian int32 sizes, then the data);
    ValueError naming the file when it is not one or its size disagrees with its header."""
    data = path.read_bytes()
    head = 4 * (dims + 1)
    if len(data) < head or data[:4] != bytes((0, 0, 0x08, dims)):
        raise ValueError(f"{path} is not an idx file of {dims}-dimensional unsigned bytes "
                         f"(magic {data[:4].hex() or 'missing'})")
    shape = tuple(int.from_bytes(data[4 * (i + 1):4 * (i + 2)], "big") for i in range(dims))
    if len(data) - head != int(np.prod(shape)):
        raise ValueError(f"{path} is truncated or too long: {len(data) - head} bytes of data for the shape {shape}")
    return np.frombuffer(bytearray(data), np.uint8, offset=head).reshape(shape)  # a bytearray: writable, as torch wants
