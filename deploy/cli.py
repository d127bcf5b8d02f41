"""The `maic` command: the dispatcher, and train, eval and show (the swarm's commands are deploy/swarm_cli.py's,
the shared flag builders deploy/flags.py's).

Every `maic train` flag is a TrainConfig field (learner/config.py), default included, listed
under its field's `group` in --help. Errors a user can fix (an option out of range, a bad graph
file, a missing dataset, a bad checkpoint, a taken port, processes that never join) print one line
`maic: error: ...` and exit 2, without a traceback; options are checked (TrainConfig.validate,
SwarmConfig.validate) before any data is loaded.
"""
from __future__ import annotations

import argparse
import os
import sys
from pathlib import Path
from typing import Sequence

from agents.swarm_config import ConfigError
from bus.wire import POLICIES
from deploy import experiment_cli, keys, swarm_cli
from deploy.flags import Parser, add_config_flags, check_eval_flags, config_from_args, eval_flags, write_predictions
from deploy.watch import cli as watch_cli
from learner.config import TrainConfig

__version__ = "0.1.0"  # the fallback of --version without installed metadata; pyproject.toml's version
# The errors a user can fix, as module:class. Named, not imported: importing their modules would load torch into
# every `maic` process, the swarm's supervisor included (tests/test_architecture.py and test_swarm.py keep it out); one can only
# come from a module that was imported, so the classes of the loaded modules are all there is to catch.
USER_ERRORS = ("agents.data:DataError", "agents.graph:GraphError", "learner.checkpoint:CheckpointError",
               "deploy.capacity:CapacityError", "bus.session:BusError", "learner.world_node:WorldError",
               "learner.tensorboard:TensorBoardMissing", "deploy.keys:KeysMissing", "learner.launch:ProcessFailed",
               "deploy.shared_forkserver:ForkServerMissing")
BUILTIN_USER_ERRORS = (ValueError, FileNotFoundError, FileExistsError)
HINTS = {  # the fix, where the exception's own message names only the cause
    "learner.world_node:WorldError": "check that every process runs with the same --run and --hub, or raise --join-timeout",
}


def _loaded(name: str) -> type | None:
    module, cls = name.split(":")
    return getattr(sys.modules[module], cls) if module in sys.modules else None


def user_error(exc: BaseException) -> bool:
    """Whether `exc` is one a user can fix (USER_ERRORS of the loaded modules, or BUILTIN_USER_ERRORS)."""
    return isinstance(exc, BUILTIN_USER_ERRORS) or any(isinstance(exc, c) for c in map(_loaded, USER_ERRORS) if c)


def report_user_error(exc: BaseException, who: str = "") -> None:
    """`maic: error: ...` in one line (with the fix, where HINTS has one); `who` names a process of several."""
    hint = next((h for name, h in HINTS.items() if (cls := _loaded(name)) and isinstance(exc, cls)), "")
    line = " ".join(str(exc).split())  # one line, whatever the message held
    print(f"maic: error{f' ({who})' if who else ''}: {line}" + (f"; {hint}" if hint else ""), file=sys.stderr)


def version() -> str:
    from importlib.metadata import PackageNotFoundError, version as installed

    try:
        return installed("maic")
    except PackageNotFoundError:
        return __version__


def report_epoch(row: dict) -> None:
    parts = [f"epoch {row['epoch']} (stage {row['stage']})", f"{row['images_per_s']:.0f} img/s"]
    parts += [f"{k[5:]} {100 * v:.2f}%" for k, v in row.items() if k.startswith("test_")]
    print("  " + ", ".join(parts), file=sys.stderr, flush=True)


def train_process(config: dict, resume: bool) -> Path | None:
    """`maic train` in one process of a data-parallel group (--nproc, torchrun) or alone; module-level,
    since spawned processes find it by name. Rank 0 reports and returns the checkpoint's path."""
    from learner.distributed import SINGLE, device_of, from_environment
    from learner.train import train

    cfg = TrainConfig.from_dict(config)
    group = from_environment(cfg.device, cfg.gradient_sum) or SINGLE
    cfg.device = device_of(group, cfg.device)
    if group.size > 1 and cfg.threads == 0:  # P processes share the cores instead of each taking all
        cfg.threads = max(1, (os.cpu_count() or 1) // group.size)
    path = train(cfg, resume=resume, on_epoch=report_epoch if group.main else None, group=group)
    if group.main:
        print(path, flush=True)
    return path


def spawned_train_process(config: dict, resume: bool) -> None:
    """train_process in a process that `maic train --nproc` spawned: a user error is one line, as in `maic`
    itself, and the exit status 2 (the parent then names the process); anything else keeps its traceback."""
    try:
        train_process(config, resume)
    except Exception as exc:
        if not user_error(exc):
            raise
        report_user_error(exc, f"process {os.environ.get('RANK', '?')}")
        sys.exit(2)


def cmd_train(args: argparse.Namespace) -> int:
    # torch-free (learner/launch.py): with --nproc this process only starts the P that train
    from learner import checkpoint
    from learner.config import describe, resumed
    from learner.launch import launch, under_launcher

    cfg = config_from_args(args).validate()
    launched = under_launcher()  # torchrun started this process as one of several
    spawn = cfg.nproc > 1 and not launched
    shown, note, last = cfg, "", Path(cfg.out) / "last.pt"
    if args.resume and last.is_file():  # the run it continues, not the flags' defaults
        state = checkpoint.read_plain(last)
        shown, note = resumed(cfg, state), f", resuming after epoch {state['epoch']}"
    if not launched or os.environ.get("RANK", "0") == "0":
        print(f"maic train: {describe(shown)}{f', {cfg.nproc} processes' if spawn else ''}{note} -> {cfg.out}", file=sys.stderr)
    if spawn:
        launch(cfg.nproc, spawned_train_process, cfg.to_dict(), args.resume)
    else:
        train_process(cfg.to_dict(), args.resume)
    return 0


def _load_for_eval(args):
    from agents.data import load_configured
    from agents.graph import load_graph
    from learner.checkpoint import load_model
    from learner.models import resolve_model

    check_eval_flags(args)
    net, ckpt = load_model(resolve_model(args.checkpoint))
    cfg = TrainConfig.from_dict(ckpt["config"])
    # shared weights: the same checkpoint runs with another team size or horizon (docs/RESULTS.md,
    # generalization); a model trained with --agents-min / --horizon-min is meant for exactly this
    cfg.agents = args.agents or cfg.agents
    cfg.horizon = args.horizon or cfg.horizon
    cfg.data_dir = args.data_dir or cfg.data_dir
    test = load_configured(cfg, False, download=args.download).subset(args.test_subset)
    graph = load_graph(args.graph or cfg.graph, cfg.agents, need_strong=cfg.agents > 1)
    return net, cfg, test, graph.mix_matrix()


def cmd_eval(args: argparse.Namespace) -> int:
    from learner.evaluate import evaluate

    net, cfg, test, mix = _load_for_eval(args)
    wcfg = cfg.world_config()
    results = {}
    for policy in args.policies.split(","):
        ev = evaluate(net, test.images, test.labels, mix, wcfg, cfg.agents, policy, seed=args.seed, communicate=cfg.communicate)
        results[policy] = ev
        print(f"{policy:8s} test accuracy {100 * ev.accuracy:.2f}% on {len(test)} images")
    if args.predictions:
        ev = results.get("greedy") or evaluate(net, test.images, test.labels, mix, wcfg, cfg.agents, "greedy", seed=args.seed,
                                               communicate=cfg.communicate)
        write_predictions(args.predictions, test.labels.tolist(), ev.predicted.tolist())
        print(f"predictions: {args.predictions}", file=sys.stderr)
    return 0


def cmd_show(args: argparse.Namespace) -> int:
    from deploy.show import show

    for flag, value, ext in (("--gif", args.gif, ".gif"), ("--mp4", args.mp4, ".mp4")):
        if value and not value.lower().endswith(ext):
            raise ConfigError(f"{flag} {value}: name a {ext} file")
    if args.gif or args.mp4:
        return _animate(args)
    net, cfg, test, mix = _load_for_eval(args)
    first = args.first
    path = show(net, test.images[first : first + args.count], test.labels[first : first + args.count], mix, cfg.world_config(),
                cfg.agents, args.out or default_show_path(args.checkpoint), args.policy, args.seed, cfg.communicate)
    print(path)
    return 0


def _animate(args: argparse.Namespace) -> int:
    """--gif / --mp4: the episodes of `maic show` step by step (deploy/animate.py)."""
    import shutil

    from deploy.animate import animate

    mp4 = args.mp4 if shutil.which("ffmpeg") else ""
    if args.mp4 and not mp4:
        print(f"maic show: no ffmpeg on PATH: {args.mp4} skipped", file=sys.stderr)
        if not args.gif:
            return 2
    net, cfg, test, mix = _load_for_eval(args)
    first, count = args.first, args.count
    for path in animate(net, test.images[first : first + count], test.labels[first : first + count], mix, cfg.world_config(),
                        cfg.agents, [p for p in (args.gif, mp4) if p], args.policy, args.seed, cfg.communicate, args.fps):
        print(path)
    return 0


def default_show_path(checkpoint: str) -> Path:
    """show.png beside a checkpoint file; show-NAME.png in the current folder for a shipped model's name
    (its folder may be read-only, under the install prefix)."""
    from learner.models import is_name, resolve_model

    path = resolve_model(checkpoint)
    if is_name(checkpoint) and not Path(checkpoint).is_file():
        return Path(f"show-{checkpoint}.png")
    return path.with_name("show.png")


def build_parser() -> argparse.ArgumentParser:
    parser = Parser(prog="maic", description="multi-agent image classification (Mousavi et al., IROS 2019)")
    parser.add_argument("--version", action="version", version=f"maic {version()}")
    sub = parser.add_subparsers(dest="command", required=True)

    p = sub.add_parser("train", help="two-stage training: random walks, then the policy")
    add_config_flags(p)
    p.add_argument("--resume", action="store_true", help="continue the run in --out from its last checkpoint")
    p.set_defaults(func=cmd_train)

    p = sub.add_parser("eval", help="test accuracy of a checkpoint")
    eval_flags(p)
    p.add_argument("--policies", default="greedy,sample", help="comma-separated: greedy, sample, uniform")
    p.add_argument("--predictions", default="", help="write index,label,predicted (greedy) for every test image")
    p.set_defaults(func=cmd_eval)

    p = sub.add_parser("show", help="PNG of agents' windows and paths over test images")
    eval_flags(p)
    p.add_argument("--out", default="", help="PNG path (default: show.png beside the checkpoint; show-NAME.png here for a shipped model)")
    p.add_argument("--count", type=int, default=8, help="number of test images")
    p.add_argument("--first", type=int, default=0, help="index of the first test image")
    p.add_argument("--policy", default="greedy", choices=POLICIES, help="the policy the agents move by")
    p.add_argument("--gif", default="", help="animate the episodes step by step into this GIF instead of the PNG")
    p.add_argument("--mp4", default="", help="the same animation as an MP4 (needs ffmpeg on PATH; skipped otherwise)")
    p.add_argument("--fps", type=float, default=2.0, help="--gif/--mp4: steps per second (default: 2)")
    p.set_defaults(func=cmd_show)

    swarm_cli.add_commands(sub)
    keys.add_command(sub)
    experiment_cli.add_commands(sub)
    watch_cli.add_commands(sub)
    return parser


def main(argv: Sequence[str] | None = None) -> int:
    try:
        args = build_parser().parse_args(argv)
    except SystemExit as exc:  # --help, --version, or an argparse error already printed in one line
        return exc.code if isinstance(exc.code, int) else 2
    try:
        return args.func(args)
    except Exception as exc:
        if not user_error(exc):
            raise
        report_user_error(exc)
        return 2
    except KeyboardInterrupt:
        print("maic: interrupted", file=sys.stderr)
        return 130


if __name__ == "__main__":
    sys.exit(main())
