"""The flags every `maic` command builds the same way: argparse with one-line errors, one flag per
config field (learner/config.py's TrainConfig, agents/swarm_config.py's SwarmConfig), the eval
commands' checkpoint flags and their checks, and the predictions CSV that `maic eval` and `maic swarm
--eval` both write. The command modules (cli.py, swarm_cli.py, watch/cli.py, experiment_cli.py) import
this one; it imports none of them.
"""
from __future__ import annotations

import argparse
import csv
import re
from dataclasses import MISSING, fields
from pathlib import Path
from typing import Sequence

from agents.sources import data_dir
from agents.swarm_config import GROUPS, ConfigError
from bus.wire import POLICIES
from learner.config import TrainConfig


def eval_flags(q: argparse.ArgumentParser) -> None:
    """The checkpoint and data flags of `maic eval`, `maic show`, `maic swarm --eval` and the experiments."""
    q.add_argument("checkpoint", help="a checkpoint written by maic train, or a shipped model's name (models/)")
    q.add_argument("--data-dir", default="", help=f"dataset folder (default: the checkpoint's, else $MAIC_DATA_DIR, else "
                                                  f"~/.cache/maic/data; here: {data_dir()})")
    q.add_argument("--test-subset", type=int, default=0, help="first K test images only (0 = all)")
    q.add_argument("--download", action=argparse.BooleanOptionalAction, default=True,
                   help="download the dataset when it is missing (default: true)")
    q.add_argument("--graph", default="", help="override the checkpoint's communication graph")
    q.add_argument("--agents", type=int, default=0, help="run with N agents (0 = the checkpoint's N)")
    q.add_argument("--horizon", type=int, default=0, help="run with T observations (0 = the checkpoint's T)")
    q.add_argument("--seed", type=int, default=0, help="seed of random initial poses and sampled actions")



class Parser(argparse.ArgumentParser):
    """argparse whose errors are one line `maic: error: --flag VALUE: what is allowed`, exit 2."""

    def error(self, message: str):
        m = re.match(r"argument (\S+): invalid choice: '?(.*?)'? \(choose from (.*)\)$", message)
        if m:
            message = f"{m[1]} {m[2]}: choose one of {m[3].replace(chr(39), '')}"
        elif m := re.match(r"argument (\S+): invalid (int|float) value: '?(.*?)'?$", message):
            message = f"{m[1]} {m[3]}: must be {'an integer' if m[2] == 'int' else 'a number'}"
        else:
            message = re.sub(r"^argument (\S+): ", r"\1: ", message)
        self.exit(2, f"maic: error: {message} (see {self.prog} --help)\n")


def shown_default(name: str, default) -> str:
    if name == "data_dir":
        return f"$MAIC_DATA_DIR, else ~/.cache/maic/data; here: {data_dir()}"
    return str(default)


def add_config_flags(parser: argparse.ArgumentParser, cls=TrainConfig, only: Sequence[str] | None = None) -> None:
    """One flag per dataclass field: --batch-size for batch_size, --no-X for booleans; each in the
    argument group its field's metadata names (one group per title and parser)."""
    groups = parser.__dict__.setdefault("_maic_groups", {})
    for f in fields(cls):
        if only is not None and f.name not in only:
            continue
        group = f.metadata.get("group", "")
        if group and group not in groups:
            groups[group] = parser.add_argument_group(GROUPS.get(group, group))
        target = groups.get(group, parser)
        flag = "--" + f.name.replace("_", "-")
        default = f.default if f.default is not MISSING else None
        help_ = f"{f.metadata.get('help', '')} (default: {shown_default(f.name, default)})"
        if default == "" and "default" in f.metadata.get("help", ""):
            help_ = f.metadata["help"]
        if f.type in (bool, "bool"):
            target.add_argument(flag, dest=f.name, action=argparse.BooleanOptionalAction, default=default, help=help_)
        else:
            kind = {"int": int, "float": float, "str": str}.get(f.type if isinstance(f.type, str) else f.type.__name__, str)
            target.add_argument(flag, dest=f.name, type=kind, default=default, help=help_, choices=f.metadata.get("choices"))


def config_from_args(args: argparse.Namespace, cls=TrainConfig):
    return cls.from_dict(vars(args))


def check_eval_flags(args: argparse.Namespace) -> None:
    """The flags of eval_flags (and show's, eval's own), before anything is loaded."""
    for name, low in (("test_subset", 0), ("agents", 0), ("horizon", 0), ("seed", 0), ("count", 1), ("first", 0)):
        value = getattr(args, name, None)
        if value is not None and value < low:
            raise ConfigError(f"--{name.replace('_', '-')} {value}: must be at least {low}")
    for policy in getattr(args, "policies", "greedy").split(","):
        if policy not in POLICIES:
            raise ConfigError(f"--policies {args.policies}: a comma-separated list of {', '.join(POLICIES)}")


def write_predictions(path: str | Path, labels: Sequence[int], predicted: Sequence[int]) -> None:
    """The CSV `index,label,predicted`, one row per test image (shared with `maic swarm --eval`)."""
    Path(path).parent.mkdir(parents=True, exist_ok=True)
    with open(path, "w", newline="") as fh:
        out = csv.writer(fh)
        out.writerow(["index", "label", "predicted"])
        out.writerows((i, int(l), int(p)) for i, (l, p) in enumerate(zip(labels, predicted)))


