"""A swarm training's run folder, seen from `maic swarm`: what `--resume` may continue, and what a
fresh run clears before any process starts.

What a run folder holds that a restart reads: the learner's `last.pt` (and `last.prev.pt`, the one
before it; learner/checkpoint.py) and the world's `world_journal.jsonl` (learner/journal.py).
`--resume` checks both before anything is written or started: a folder that is not a swarm run,
is another run's (another seed, graph, ...) or is corrupt is one line (`maic: error: ...`, exit 2)
and stays as it was. A fresh run removes them first, so that no process restarted during the run
can mistake an older run's files for this one's.
"""
from __future__ import annotations

from pathlib import Path

from agents.swarm_config import SwarmConfig
from learner import checkpoint, journal
from learner.config import TrainConfig

RESUMABLE = ("last.pt", checkpoint.previous("last.pt").name, "last.pt.tmp", journal.FILE)


class RunFolderError(ValueError):
    """--resume of a folder that holds no run to continue, another run, or a corrupt one."""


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
