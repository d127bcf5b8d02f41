"""Functions for learner/launch.py's spawned processes in tests/test_launch.py: importable by name and torch-free,
so that a spawned process costs a Python start, not an `import torch`."""
from __future__ import annotations

import os
import sys
import time
from pathlib import Path


def write_rank(folder: str) -> None:
    """Leave RANK/WORLD_SIZE/MASTER_PORT and whether torch was imported in a file of this rank's."""
    env = {k: os.environ[k] for k in ("RANK", "LOCAL_RANK", "WORLD_SIZE", "MASTER_ADDR", "MASTER_PORT")}
    Path(folder, f"rank{env['RANK']}").write_text(f"{env} {'torch' in sys.modules}")


def fail_on_rank_one(folder: str) -> None:
    """Rank 1 fails at once; the others would run for a minute unless stopped (and say so in a file)."""
    if os.environ["RANK"] == "1":
        raise ValueError("rank 1 gives up")
    Path(folder, f"started{os.environ['RANK']}").write_text(str(os.getpid()))
    time.sleep(60)
    Path(folder, "not_stopped").write_text("")
