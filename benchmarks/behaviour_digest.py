"""A digest of everything a refactor must leave unchanged: run it on two trees and compare.

It runs, on the tree given by --tree (default: this checkout), with the same seeds every time:
  1. a short `maic train` → metrics.jsonl (timing columns left out) and every tensor of last.pt;
  2. `maic eval --predictions` and `maic swarm --eval --predictions` of that checkpoint → both CSVs;
  3. a short `maic swarm --train` → the learner's per-update losses (learner_updates.jsonl, where
     the tree writes it) and every tensor of its final checkpoint.
Tensors are hashed (sha256 of their bytes), so "identical" means byte for byte.

    python benchmarks/behaviour_digest.py --tree /tmp/base --json /tmp/before.json
    python benchmarks/behaviour_digest.py --json /tmp/after.json
    python benchmarks/behaviour_digest.py --compare /tmp/before.json /tmp/after.json
"""
from __future__ import annotations

import argparse
import hashlib
import json
import os
import subprocess
import sys
import tempfile
from pathlib import Path
from typing import Any

import torch

TIMING = ("train_seconds", "images_per_s", "seconds", "episodes_per_s", "batch_ms", "step_ms", "exchange_ms",
          "consensus_ms", "median_episodes_per_s", "median_step_ms", "median_exchange_ms")
TRAIN = ["--train-subset", "2048", "--test-subset", "500", "--epochs-walk", "1", "--epochs-policy", "1",
         "--rollouts", "2", "--reward", "ce", "--baseline", "--lr", "3e-3", "--threads", "1", "--no-progress"]
SWARM_TRAIN = ["--agents", "2", "--train-subset", "192", "--test-subset", "64", "--epochs-walk", "1",
               "--epochs-policy", "1", "--rollouts", "2", "--batch-size", "32", "--reward", "ce", "--baseline", "--threads", "1"]


def maic(tree: Path, *argv: str) -> None:
    env = {**os.environ, "PYTHONPATH": str(tree)}
    subprocess.run([sys.executable, "-m", "deploy.cli", *argv], cwd=tree, env=env, check=True,
                   stdout=subprocess.DEVNULL)


def tensor_digest(obj: Any) -> Any:
    """The same nesting with every tensor replaced by the sha256 of its bytes, dtype and shape."""
    if isinstance(obj, torch.Tensor):
        t = obj.detach().cpu().contiguous()
        return f"{t.dtype}{tuple(t.shape)}:{hashlib.sha256(t.reshape(-1).view(torch.uint8).numpy().tobytes()).hexdigest()[:16]}"
    if isinstance(obj, dict):
        return {str(k): tensor_digest(v) for k, v in obj.items()}
    if isinstance(obj, (list, tuple)):
        return [tensor_digest(v) for v in obj]
    return obj


def checkpoint_digest(path: Path) -> dict[str, Any]:
    data = torch.load(path, map_location="cpu", weights_only=True)
    keep = ("model", "optimizer", "torch_rng", "stage", "epoch", "weights_version", "swarm")
    return {k: tensor_digest(data[k]) for k in keep if k in data}


def rows(path: Path) -> list[dict[str, Any]]:
    if not path.is_file():
        return []
    out = []
    for line in path.read_text().splitlines():
        row = json.loads(line)
        out.append({k: v for k, v in row.items() if k not in TIMING})
    return out


def digest(tree: Path, data_dir: str) -> dict[str, Any]:
    with tempfile.TemporaryDirectory() as tmp:
        d = Path(tmp)
        common = ["--data-dir", data_dir] if data_dir else []
        maic(tree, "train", *TRAIN, *common, "--out", str(d / "train"))
        ckpt = str(d / "train" / "last.pt")
        maic(tree, "eval", ckpt, "--test-subset", "300", "--predictions", str(d / "eval.csv"), *common)
        maic(tree, "swarm", "--eval", ckpt, "--agents", "2", "--test-subset", "300", "--threads", "1",
             "--predictions", str(d / "swarm.csv"), *common)
        maic(tree, "swarm", "--train", *SWARM_TRAIN, *common, "--out", str(d / "swarm_train"))
        return {
            "train_metrics": rows(d / "train" / "metrics.jsonl"),
            "train_checkpoint": checkpoint_digest(d / "train" / "last.pt"),
            "eval_predictions": (d / "eval.csv").read_text(),
            "swarm_eval_predictions": (d / "swarm.csv").read_text(),
            "swarm_train_updates": rows(d / "swarm_train" / "learner_updates.jsonl"),
            "swarm_train_metrics": [{k: r[k] for k in ("epoch", "stage", "version", "test_greedy", "train_accuracy") if k in r}
                                    for r in rows(d / "swarm_train" / "swarm_metrics.jsonl")],
            "swarm_train_checkpoint": checkpoint_digest(d / "swarm_train" / "last.pt"),
        }


def compare(a: dict[str, Any], b: dict[str, Any]) -> list[str]:
    """Names of the parts that differ; a part one side lacks (e.g. updates an older tree never wrote) is named too."""
    return [k for k in sorted(set(a) | set(b)) if a.get(k) != b.get(k)]


def main() -> int:
    p = argparse.ArgumentParser(description=__doc__, formatter_class=argparse.RawDescriptionHelpFormatter)
    p.add_argument("--tree", default=str(Path(__file__).resolve().parents[1]), help="checkout to run (default: this one)")
    p.add_argument("--data-dir", default=os.environ.get("MAIC_DATA_DIR", ""), help="dataset folder (default $MAIC_DATA_DIR)")
    p.add_argument("--json", default="", help="write the digest here")
    p.add_argument("--compare", nargs=2, metavar=("BEFORE", "AFTER"), help="compare two digests instead of running")
    args = p.parse_args()
    if args.compare:
        a, b = (json.loads(Path(f).read_text()) for f in args.compare)
        diff = compare(a, b)
        print("identical" if not diff else "differ: " + ", ".join(diff))
        return 1 if diff else 0
    out = digest(Path(args.tree).resolve(), args.data_dir)
    same = out["eval_predictions"] == out["swarm_eval_predictions"]
    print(f"swarm --eval predictions {'identical to' if same else 'DIFFER from'} maic eval's; "
          f"{len(out['swarm_train_updates'])} swarm updates recorded", file=sys.stderr)
    if args.json:
        Path(args.json).write_text(json.dumps(out, indent=1) + "\n")
    return 0 if same else 1


if __name__ == "__main__":
    sys.exit(main())
