"""`maic experiment NAME [--budget smoke|quick|paper] [--out DIR]`: the paper's experiments.

Each writes PNG figures, results.md and results.csv into its run folder and resumes where it
stopped when run again with the same --out (docs/EXPERIMENTS.md).
"""
from __future__ import annotations

import argparse
import sys
from pathlib import Path

from deploy.experiments import EXPERIMENTS
from deploy.experiments.common import BUDGET_NAMES


def add_commands(sub) -> None:
    p = sub.add_parser("experiment", help="run one of the paper's experiments: figures and a results table (resumable)",
                       description=__doc__, formatter_class=argparse.RawDescriptionHelpFormatter)
    p.add_argument("name", choices=EXPERIMENTS + ("all",), help="the experiment (all: every one, each in OUT/NAME)")
    p.add_argument("--budget", choices=BUDGET_NAMES, default="quick",
                   help="smoke (seconds, for tests), quick (~30 min on 2 CPU cores), paper (the paper's protocol; use a GPU)")
    p.add_argument("--out", default="", help="run folder (default runs/experiments/NAME-BUDGET); rerun with it to resume")
    p.add_argument("--device", default="cpu", help="torch device: cpu or cuda")
    p.add_argument("--threads", type=int, default=1, help="torch CPU threads (0 = all cores)")
    p.add_argument("--jobs", type=int, default=1,
                   help="cells trained at once, each in its own process with --threads threads (2 on a 2-core machine)")
    p.add_argument("--layout", default="",
                   help="initial poses of every cell, a named layout of `maic train --layout` (default: inner; corners = the paper's)")
    p.add_argument("--data-dir", default="", help="dataset folder (default $MAIC_DATA_DIR or ~/.cache/maic/data)")
    p.add_argument("--estimate", action="store_true", help="print the estimated cost on one CPU core and exit")
    p.set_defaults(func=cmd_experiment)


def cmd_experiment(args: argparse.Namespace) -> int:
    from deploy.experiments import cost
    from deploy.experiments.runner import default_out, estimate, run_experiment

    names = EXPERIMENTS if args.name == "all" else (args.name,)
    if args.device.startswith("cuda"):
        import torch

        if not torch.cuda.is_available():
            raise ValueError(f"--device {args.device}: no CUDA device is available here")
    for name in names:
        budget = args.budget
        if args.layout:
            from agents.layouts import LAYOUTS, parse_layout
            from deploy.experiments import get

            if parse_layout(args.layout) is not None:  # raises on nonsense; explicit poses fix N
                raise ValueError(f"--layout {args.layout!r}: experiments take a named layout ({', '.join(LAYOUTS)})")
            budget = get(name).BUDGETS[args.budget].with_(layout=args.layout)
        if args.estimate:
            seconds = estimate(name, budget)
            wall = f", about {cost.minutes(seconds / args.jobs)} with --jobs {args.jobs}" if args.jobs > 1 else ""
            print(f"{name}: {cost.minutes(seconds)} on one CPU core{wall} (budget {args.budget})")
            continue
        if args.out:
            out = Path(args.out) / name if args.name == "all" else Path(args.out)
        else:
            out = default_out(name, args.budget + (f"-{args.layout}" if args.layout else ""))
        outcome = run_experiment(name, budget, out, device=args.device, threads=args.threads, data_dir=args.data_dir,
                                 jobs=args.jobs)
        print(outcome.table[0])
        for figure in outcome.figures:
            print(figure, file=sys.stderr)
    return 0
