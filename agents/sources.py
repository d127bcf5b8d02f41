"""The image sources' names and where the datasets live: torch-free, so the options can be checked
(learner/config.py) and the data folder named (deploy/flags.py) in a process that never loads torch;
agents/data.py reads them."""
from __future__ import annotations

import os
from pathlib import Path

DATASETS = ("mnist", "fashion-mnist", "kmnist", "cifar10")
FILE_SOURCES = ("imagefolder", "npz")
DEFAULT_DATA_DIR = "~/.cache/maic/data"


def data_dir(explicit: str | os.PathLike | None = None) -> Path:
    return Path(explicit or os.environ.get("MAIC_DATA_DIR") or DEFAULT_DATA_DIR).expanduser()
