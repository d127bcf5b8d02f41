"""Strip a maic training checkpoint down to what inference needs, for shipping in models/.

    python models/strip.py runs/mnist-f4t7/last.pt models/mnist-f4t7.pt

Keeps the keys learner/checkpoint.py load_model() reads ("format", "version", "config",
"model_config", "model") and the small bookkeeping the CLI prints ("stage", "epoch",
"weights_version", "metrics"); drops the optimizer state (Adam's two moments double the file) and
the RNG state, which only `maic train --resume` needs. The result loads with load_model() and runs
with `maic eval`, `maic show` and `maic swarm --eval`, but cannot be resumed.
"""
from __future__ import annotations

import sys
from pathlib import Path

sys.path.insert(0, str(Path(__file__).resolve().parents[1]))

from learner import checkpoint  # noqa: E402

KEEP = ("config", "model_config", "model", "stage", "epoch", "weights_version", "metrics")


def strip(src: str, dst: str) -> Path:
    data = checkpoint.load(src)
    return checkpoint.save(dst, {k: data[k] for k in KEEP if k in data})  # save() adds format/version


if __name__ == "__main__":
    if len(sys.argv) != 3:
        sys.exit(__doc__)
    out = strip(sys.argv[1], sys.argv[2])
    print(out, out.stat().st_size, "bytes")
