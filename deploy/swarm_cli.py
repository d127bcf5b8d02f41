"""The swarm's subcommands: `maic swarm` (everything on one machine) and `maic agent|world|learner`
(one process each, for runs across hosts: point them at one hub with --hub or a --zenoh-config).

Every TrainConfig flag of `maic train` and every SwarmConfig flag (agents/swarm_config.py) is
accepted where it means something, with the same defaults.
"""
from __future__ import annotations

import argparse
import json
import logging
import os
import shutil
import sys
import tempfile
from pathlib import Path

from agents.swarm_config import ConfigError, SwarmConfig
from deploy.lifecycle import exit_now
from learner.config import TrainConfig

log = logging.getLogger("maic")


def _common(p: argparse.ArgumentParser, train_flags: bool = True) -> None:
    from deploy.flags import add_config_flags

    if train_flags:
        add_config_flags(p, TrainConfig)
    else:
        add_config_flags(p, TrainConfig, only=("agents", "graph", "threads"))
    add_config_flags(p, SwarmConfig)
    p.add_argument("--plan", default="", help="a swarm plan written by `maic swarm` (its flags are then ignored)")
    p.add_argument("--parent-pid", type=int, default=0, help=argparse.SUPPRESS)
    # None = not given: with --eval the checkpoint's value is used
    p.set_defaults(agents=None, graph=None)


def _mode(p: argparse.ArgumentParser, required: bool = False) -> None:
    """--train or --eval; a child of `maic swarm` gives neither: its --plan says."""
    g = p.add_mutually_exclusive_group(required=required)
    g.add_argument("--train", action="store_true", help="train through the swarm (TrainConfig flags apply, but for the vectorized trainer's "
                   "--nproc, --compile, --precision, --gradient-sum and the --horizon-min/--agents-min ranges)")
    g.add_argument("--eval", metavar="CHECKPOINT", default="", help="evaluate a checkpoint through the swarm")


def add_commands(sub) -> None:
    p = sub.add_parser("swarm", help="world, N agents and the learner as processes over Zenoh, supervised")
    _mode(p, required=True)
    _common(p)
    p.add_argument("--predictions", default="", help="--eval: write index,label,predicted for every test image")
    p.add_argument("--summary", default="", help="write the world's figures (accuracy, episodes/s, latencies) as JSON")
    p.add_argument("--resume", action="store_true", help="--train: continue the run in --out exactly as it would have gone on "
                   "(its options from --out's swarm_plan.json, the learner from its last.pt, the world from its journal); "
                   "refused in one line if --out holds no such run or a flag names another run")
    p.add_argument("--secure", action="store_true",
                   help="secure mode with fresh keys (a temporary CA, unless --tls DIR names keys): every process a client "
                        "of the supervisor's router hub over mutual TLS, the graph enforced by its access control")
    p.add_argument("--watch", action="store_true", help="also start `maic watch` beside the swarm and print its URL")
    p.add_argument("--watch-port", type=int, default=8050, help="--watch: the page's port (0 = a free one; default: 8050)")
    p.set_defaults(func=cmd_swarm, hub="auto")

    p = sub.add_parser("agent", help="one agent process")
    p.add_argument("--id", type=int, required=True, help="this agent's id, 0..N-1")
    _common(p, train_flags=False)
    p.set_defaults(func=cmd_agent)

    p = sub.add_parser("world", help="the world process (dataset, episode batches, results)")
    _mode(p)
    _common(p)
    p.add_argument("--serve-hub", action=argparse.BooleanOptionalAction, default=True,
                   help="listen on --hub, so the other processes can connect to it (default: on)")
    p.add_argument("--predictions", default="", help="--eval: write index,label,predicted for every test image")
    p.add_argument("--summary", default="", help="write the world's figures as JSON")
    p.add_argument("--resume", action="store_true", help="--train: continue from --out's world journal if there is one "
                   "(else start the run); what a restart of the world runs")
    p.set_defaults(func=cmd_world)

    p = sub.add_parser("hub", help="secure mode: the router hub alone (mutual TLS, the graph as its access control)")
    _common(p, train_flags=False)
    p.add_argument("--print-acl", action="store_true", help="print the hub's access_control config as JSON and exit")
    p.set_defaults(func=cmd_hub)

    p = sub.add_parser("learner", help="the learner process (replay, updates, weights)")
    _mode(p)
    _common(p)
    p.add_argument("--resume", action="store_true", help="--train: resume from --out's last.pt if there is one")
    p.set_defaults(func=cmd_learner)


# ---------------------------------------------------------------------------------- configs


def train_config(args: argparse.Namespace) -> TrainConfig:
    """--train: the flags; --eval: the checkpoint's config with --agents, --graph, --data-dir,
    --test-subset, --seed and --threads from the flags. Either is checked before anything loads;
    --eval takes a shipped model's name too (resolved here, so the plan holds the file)."""
    from deploy.flags import check_eval_flags, config_from_args
    from learner import checkpoint
    from learner.models import resolve_model

    if getattr(args, "eval", ""):
        check_eval_flags(args)
        if args.agents is not None and args.agents < 1:
            raise ConfigError(f"--agents {args.agents}: must be at least 1")
        args.eval = str(resolve_model(args.eval))
        cfg = TrainConfig.from_dict(checkpoint.read_plain(args.eval)["config"])  # (torch-free: the supervisor needs none)
        cfg.data_dir = args.data_dir or cfg.data_dir
        cfg.test_subset, cfg.seed, cfg.threads = args.test_subset, args.seed, args.threads
    else:
        defaults = TrainConfig()
        values = {k: v for k, v in vars(args).items() if v is not None}
        cfg = config_from_args(argparse.Namespace(**{**defaults.to_dict(), **values})).validate()
        if cfg.horizon_min or cfg.agents_min:
            raise ValueError("--horizon-min/--agents-min: a swarm trains with its N agent processes and one T; "
                             "train on a range with `maic train`, then run the checkpoint here with --eval")
        engine = [flag for flag, on in (("--nproc", cfg.nproc > 1), ("--compile", cfg.compile),
                                        ("--precision", cfg.precision != "float32"),
                                        ("--gradient-sum", cfg.gradient_sum != "auto")) if on]
        if engine:
            raise ValueError(f"{'/'.join(engine)}: options of `maic train`'s vectorized trainer; the swarm's "
                             "learner replays its agents' trajectories in one process")
    if args.agents is not None:
        cfg.agents = args.agents
    if args.graph is not None:
        cfg.graph = args.graph
    return cfg


def swarm_config(args: argparse.Namespace) -> SwarmConfig:
    from deploy.flags import config_from_args

    return config_from_args(args, SwarmConfig).validate()


def plan_of(args: argparse.Namespace, needs_mode: bool = True):
    """The run's plan: the --plan file `maic swarm` wrote, else one built from the flags (a process
    started by hand, across hosts). A --resume flag (the supervisor's restart of the learner) wins."""
    from deploy.plan import SwarmPlan

    if args.plan:
        plan = SwarmPlan.read(args.plan)
    else:
        if needs_mode and not (args.train or args.eval):
            raise ValueError("one of --train, --eval CHECKPOINT or --plan FILE is required")
        plan = SwarmPlan("eval" if getattr(args, "eval", "") else "train", train_config(args), swarm_config(args),
                         getattr(args, "eval", ""), getattr(args, "predictions", ""), getattr(args, "summary", ""))
    plan.resume = plan.resume or getattr(args, "resume", False)
    plan.train.threads = max(1, plan.train.threads)
    return plan


def _process(role: str, args: argparse.Namespace, torch_threads: int = 0):
    """Logging, signals and the parent watch; `torch_threads` for a role that never sets its own: at torch's
    default of one thread per core an OpenMP worker spins at its barrier after each small op (the world's:
    15% of a core during stage 2, measured per thread from /proc; docs/SWARM.md), CPU the agents lack."""
    from deploy.lifecycle import install, setup_logging

    setup_logging(role)
    install(args.parent_pid)
    if torch_threads:
        import torch

        torch.set_num_threads(torch_threads)


# --------------------------------------------------------------------------------- commands


def cmd_swarm(args: argparse.Namespace) -> int:
    from deploy.lifecycle import setup_logging
    from deploy.swarm import launch

    setup_logging("swarm")
    plan = plan_of(args)
    if plan.mode == "train" and args.resume:  # the run the folder holds, as it was (deploy/run_folder.py)
        from deploy.run_folder import resumed_plan

        plan = resumed_plan(plan)
    graph = plan.train.load_graph()  # refuse a bad graph before anything starts
    from deploy.capacity import oversubscribed

    crowded = oversubscribed(plan.train.agents + 2, plan.train.threads, os.cpu_count() or 1)  # agents, learner, world
    if crowded:
        log.warning("maic swarm: %s", crowded)
    if args.secure and plan.swarm.zenoh_config:
        raise ConfigError(f"--secure with --zenoh-config {plan.swarm.zenoh_config}: choose one (--secure builds the sessions itself)")
    if not 0 <= args.watch_port <= 65535:
        raise ConfigError(f"--watch-port {args.watch_port}: a TCP port, 0..65535 (0 = a free one)")
    if plan.mode == "train":
        from deploy.run_folder import check_resumable, clear_for_fresh

        if args.resume:  # before anything is written: a folder that is not this run's stays as it was
            log.info("maic swarm: resuming %s", check_resumable(plan.train, plan.swarm))
        else:
            gone = clear_for_fresh(plan.train.out)
            if gone:
                log.info("maic swarm: a fresh run in %s (removed the last run's %s)", plan.train.out, ", ".join(gone))
    keys_dir = ""
    if args.secure and not plan.swarm.tls:  # fresh keys for this run only, in a 0700 temporary folder
        from deploy.keys import make_keys

        keys_dir = plan.swarm.tls = tempfile.mkdtemp(prefix="maic-keys-")
        make_keys(keys_dir, plan.train.agents)
    try:
        rc = launch(plan, args.watch_port if args.watch else -1, graph)
    finally:
        if keys_dir:
            shutil.rmtree(keys_dir, ignore_errors=True)
    exit_now(rc)


def cmd_agent(args: argparse.Namespace) -> int:
    from deploy.lifecycle import Shutdown
    from agents.node import AgentNode

    _process(f"agent {args.id}", args)
    plan = plan_of(args, needs_mode=False)
    try:
        rc = AgentNode(args.id, plan.train.load_graph(), plan.swarm, threads=plan.train.threads).serve()
    except Shutdown as exc:
        rc = 128 + exc.signum
    exit_now(rc)


def cmd_hub(args: argparse.Namespace) -> int:
    from deploy.hub import graph_rules, serve

    plan = plan_of(args, needs_mode=False)
    graph = plan.train.load_graph()
    if args.print_acl:
        print(json.dumps(graph_rules(plan.swarm, graph), indent=1))
        return 0
    if not plan.swarm.tls:
        raise ConfigError("maic hub: --tls DIR is required (a folder made by `maic keys DIR --agents N`)")
    _process("hub", args)
    exit_now(serve(plan.swarm, graph))


def cmd_learner(args: argparse.Namespace) -> int:
    from deploy.lifecycle import Shutdown
    from learner import checkpoint
    from learner.server import LearnerNode

    _process("learner", args)
    plan = plan_of(args)
    cfg, swarm = plan.train, plan.swarm
    graph = cfg.load_graph()
    try:
        if plan.mode == "eval":
            node = LearnerNode.serving(Path(plan.checkpoint), swarm, graph)
        else:
            last = Path(cfg.out) / "last.pt"
            if plan.resume and (last.is_file() or checkpoint.previous(last).is_file()):
                node = LearnerNode.resume(last, cfg, swarm, graph)
            else:
                node = _fresh_learner(cfg, swarm, graph)
        node.cfg.threads = cfg.threads
        rc = node.serve()
    except Shutdown as exc:
        rc = 128 + exc.signum
    exit_now(rc)


def _fresh_learner(cfg: TrainConfig, swarm: SwarmConfig, graph):
    from agents.data import load_configured
    from learner.server import LearnerNode

    test = load_configured(cfg, False)  # only for the image shape
    _, channels, height, width = test.images.shape
    node = LearnerNode.fresh(cfg, swarm, graph, channels, height, width, test.classes)
    node.save()  # version 0 on disk first: a restart then resumes above anything published
    return node


GAVE_UP = 1  # the world's exit code when the run cannot go on (WorldError): a supervisor does not restart it


def _run_world(node, plan, test, train_set, record, summary: dict) -> None:
    """The world's work: the evaluation (predictions written) or the training (learner/world_train.py)."""
    from deploy.flags import write_predictions
    from learner.evaluate import eval_poses
    from learner.world_train import Trainer

    cfg, swarm = plan.train, plan.swarm
    _, _, H, W = test.images.shape
    test_poses = eval_poses(cfg.world_config(), len(test), node.n, H, W, cfg.seed)
    if plan.mode == "eval":
        acc, pred = node.evaluate(test.images, test.labels, test_poses, swarm.policy, swarm.episodes)
        summary["accuracy"] = acc
        if plan.predictions:
            write_predictions(plan.predictions, test.labels.tolist(), pred.tolist())
            log.info("predictions: %s", plan.predictions)
    else:
        rows = Trainer(node, cfg, train_set, test, test_poses, record, Path(cfg.out)).run()
        summary["epochs"] = rows
        summary["accuracy"] = rows[-1]["test_greedy"] if rows else float("nan")


def cmd_world(args: argparse.Namespace) -> int:
    exit_now(_world(args))


def _world(args: argparse.Namespace) -> int:
    from agents.data import load_configured
    from deploy.lifecycle import Shutdown
    from bus.node import Stop
    from deploy.hub import hosting
    from learner import journal
    from learner.world_node import WorldError, WorldNode

    _process("world", args, torch_threads=1)  # its tensor work is small: a batch's images, the vote
    plan = plan_of(args)
    cfg, swarm, evaluating = plan.train, plan.swarm, plan.mode == "eval"
    graph = cfg.load_graph()
    test = load_configured(cfg, False).subset(cfg.test_subset)
    train_set = None if evaluating else load_configured(cfg, True).subset(cfg.train_subset)
    wcfg = cfg.world_config()
    run = journal.identity(cfg.to_dict(), swarm.to_dict())
    # the world's journal (its place in the schedule): another run's, or a corrupt one, is exit 2 before anything
    known = journal.check(cfg.out, run) if plan.resume and not evaluating else None
    # secure mode: the hub is a router of its own in this process (deploy/hub.py); the world is one of its clients
    node = WorldNode(graph.n, test.classes, wcfg, swarm, cfg.communicate, seed=cfg.seed, serve_hub=args.serve_hub and not swarm.tls)
    summary: dict = {"mode": plan.mode, "agents": graph.n, "graph": graph.source}
    try:
        with hosting(swarm, graph, args.serve_hub), node:
            done = known is not None and known.done  # restarted after the end: the others may have left
            if not done:
                node.wait_members()
                node.wait_version()
            try:
                if done:
                    log.info("the world's journal says this run is done")
                    summary["epochs"] = [known.rows[e] for e in sorted(known.rows)]
                    summary["accuracy"] = summary["epochs"][-1]["test_greedy"]
                    node.version = summary["epochs"][-1]["version"]
                else:
                    record = None if evaluating else (journal.Journal.resume if plan.resume else journal.Journal.create)(cfg.out, run)
                    _run_world(node, plan, test, train_set, record, summary)
            except WorldError as exc:
                node.stop(f"the world failed: {exc}")
                log.error("maic world: error: %s", exc)
                return GAVE_UP
            node.stop("done")
            summary.update(node.stats.summary(wcfg.horizon))
            summary["version"] = node.version
    except Stop:
        return 0
    except Shutdown as exc:
        return 128 + exc.signum
    s = summary
    log.info("%s: accuracy %.2f%% on %d test images; %.0f episodes/s, %.2f ms per step (%.3f ms waiting for messages), "
             "%.1f consensus rounds (%.2f ms) per batch, %d failed batch(es), %d disagreement(s)",
             s["mode"], 100 * s["accuracy"], len(test), s["episodes_per_s"], s["step_ms"], s["exchange_ms"],
             s["consensus_rounds"], s["consensus_ms"], s["failed_batches"], s["disagreements"])
    if plan.summary:
        Path(plan.summary).parent.mkdir(parents=True, exist_ok=True)
        Path(plan.summary).write_text(json.dumps(summary, indent=1) + "\n")
    print(json.dumps({k: v for k, v in summary.items() if k not in ("epochs", "failures")}), file=sys.stdout, flush=True)
    return 0
