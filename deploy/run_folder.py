"""A swarm training's run folder, seen from `maic swarm`: what `--resume` may continue, and what a
fresh run clears before any process starts.

What a run folder holds that a restart reads: the run's plan (`swarm_plan.json`, deploy/plan.py),
the learner's `last.pt` (and `last.prev.pt`, the one before it; learner/checkpoint.py) and the
world's `world_journal.jsonl` (learner/journal.py). `--resume` continues the run the folder holds,
as the plan says it was (the flags say only where and how it computes), after checking all three
before anything is written or started: a folder that is not a swarm run, a flag that names another
run, or a corrupt file is one line (`maic: error: ...`, exit 2), and the folder stays as it was. A
fresh run removes the resumable files first, so that no process restarted during the run can
mistake an older run's files for this one's.
"""
from __future__ import annotations

from pathlib import Path

from dataclasses import fields

from agents.swarm_config import SwarmConfig, flag_of
from deploy.plan import FILE as PLAN_FILE
from deploy.plan import SwarmPlan
from learner import checkpoint, journal
from learner.config import TrainConfig

RESUMABLE = ("last.pt", checkpoint.previous("last.pt").name, "last.pt.tmp", journal.FILE)


class RunFolderError(ValueError):
    """--resume of a folder that holds no run to continue, another run, or a corrupt one."""


BUS = ("hub", "zenoh_config", "zenoh_mode", "tls", "start")  # how this start reaches its processes: always the flags'


def resumed_plan(flags: SwarmPlan) -> SwarmPlan:
    """`--resume`: the plan of the run in the flags' --out. What makes the run (the training options
    but journal.HOW, the swarm's journal.SWARM_WHAT) is the plan's: a flag given another value than
    its default and the run's names another run (RunFolderError). The other options (where and how it
    computes: threads, timeouts, restarts, ...) are the flags' where given, else the plan's; the bus
    options (BUS) always the flags'."""
    folder = Path(flags.train.out)
    path = folder / PLAN_FILE
    if not path.is_file():
        raise RunFolderError(f"--resume {folder}: no swarm run to continue there (no {PLAN_FILE})")
    try:
        saved = SwarmPlan.read(path)
    except ValueError as exc:
        raise RunFolderError(f"--resume {folder}: {exc}") from None
    if saved.mode != "train":
        raise RunFolderError(f"--resume {folder}: {PLAN_FILE} is of an evaluation, not a training")
    train = _merge(folder, saved.train, flags.train, TrainConfig(), lambda n: n not in journal.HOW, ("out",))
    swarm = _merge(folder, saved.swarm, flags.swarm, SwarmConfig(), lambda n: n in journal.SWARM_WHAT, BUS)
    return SwarmPlan("train", train, swarm, summary=flags.summary or saved.summary, resume=True)


def _merge(folder: Path, saved, given, default, of_the_run, always: tuple[str, ...]):
    """`saved`, but for the fields that are not `of_the_run`: `given`'s where it is not the default (or
    the field is in `always`). A field of the run given another value than its default and the saved
    one is a RunFolderError."""
    out = type(saved).from_dict(saved.to_dict())
    for f in fields(saved):
        value, old, usual = getattr(given, f.name), getattr(saved, f.name), getattr(default, f.name)
        if not of_the_run(f.name):
            if value != usual or f.name in always:
                setattr(out, f.name, value)
        elif value != old and value != usual:
            raise RunFolderError(f"--resume {folder}: {flag_of(f.name)} {value}, but the run there has {old} (--resume "
                                 "continues a run as it was; a new run needs a new --out)")
    return out


def check_resumable(cfg: TrainConfig, swarm: SwarmConfig) -> str:
    """What `--resume` will continue ('version V of N updates, journal at slot S'), or RunFolderError."""
    folder = Path(cfg.out)
    where = f"--resume {folder}"
    if not (folder / "last.pt").is_file() and not (folder / journal.FILE).is_file():
        raise RunFolderError(f"{where}: no swarm run to continue there (no last.pt, no {journal.FILE})")
    try:
        path, data, why = checkpoint.load_swarm_run(folder / "last.pt", cfg.to_dict())
    except checkpoint.CheckpointError as exc:
        raise RunFolderError(f"{where}: {exc}") from None
    if not (folder / journal.FILE).is_file():
        raise RunFolderError(f"{where}: {path.name} is there but no {journal.FILE}: not a run of this maic swarm "
                             "(a world journal is what a resumed world continues from)")
    try:
        state = journal.read(folder / journal.FILE)
    except journal.JournalError as exc:
        raise RunFolderError(f"{where}: {exc}") from None
    other = journal.differs(state.run, journal.identity(cfg.to_dict(), swarm.to_dict()))
    if other:
        raise RunFolderError(f"{where}: {journal.FILE} is the journal of another run ({other})")
    version = int(data.get("weights_version", 0))
    if version > state.position:
        raise RunFolderError(f"{where}: {path.name} is at version {version} but {journal.FILE} only at slot "
                             f"{state.position}: they are not of the same run")
    note = f"; {why}" if why else ""
    return f"{path.name} at version {version}, the world's journal at slot {state.position}{note}"


def clear_for_fresh(folder: str | Path) -> list[str]:
    """A fresh run in `folder`: remove what a restart would read (RESUMABLE); the names removed."""
    gone = []
    for name in RESUMABLE:
        path = Path(folder) / name
        if path.is_file():
            path.unlink()
            gone.append(name)
    return gone
