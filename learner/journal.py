"""The world's journal: where a swarm training is in its schedule, kept on disk so that the world's
death loses nothing (docs/SWARM.md, "What survives what").

`world_journal.jsonl` in the run folder holds one JSON record per line, each appended and fsynced
before the world acts on it:

    {"journal": "maic-world-journal", "version": 1, "run": {...}}   the header: which run this is
    {"start": k}                        the world's k-th start; its batch ids are k·10⁹, k·10⁹ + 1, ...
    {"slot": s, "correct": x, "seen": B, "version": v}   training batch s (its place in the schedule)
                                        ran on weights version v: the sum of its images' accuracy (the
                                        agents' decisions) and its image count. Written before
                                        the batch's outcome goes out, so the learner can never have
                                        applied a batch that the journal lacks
    {"row": {...}}                      a row of swarm_metrics.jsonl (the test evaluation after an epoch)
    {"done": true}                      every update applied (the learner's checkpoint holds them all) and
                                        every row written: the world then tells the swarm to stop

A batch run again writes its slot again (on the same version the same values: the swarm is
deterministic; a different one is counted and logged. A random walk's batch may run on the version
before its slot, and then on another, with other decisions: learner/world_train.py). A world killed
mid-append leaves a torn last line: it is ignored when read and cut off before the next append. Anything else that does not parse, or a header of another
run, is a JournalError: one line for the user, nothing overwritten.
"""
from __future__ import annotations

import json
import logging
import os
from dataclasses import dataclass, field
from pathlib import Path
from typing import Any

log = logging.getLogger("maic.world")

FILE = "world_journal.jsonl"
FORMAT, VERSION = "maic-world-journal", 1
BATCH_IDS = 10**9  # batch ids per world start: the k-th start numbers its batches from k·BATCH_IDS
# TrainConfig fields that say where or how a run computes, not what: they may differ on --resume
HOW = ("data_dir", "download", "threads", "progress", "tensorboard", "out", "device", "nproc", "gradient_sum", "compile")
SWARM_WHAT = ("staleness", "consensus", "tol", "max_rounds", "episodes", "robust", "policy")  # SwarmConfig fields that change results
# the columns of a metrics row that are results (equal, bit for bit, in a run disturbed by faults and an
# undisturbed one); the others are run health: timings, and counters of batches run (re-runs included)
RESULTS = ("epoch", "stage", "version", "train_accuracy", "test_greedy")


class JournalError(ValueError):
    """A journal (or run folder) that is not this run's, or that does not parse."""


def identity(train: dict[str, Any], swarm: dict[str, Any] | None = None) -> dict[str, Any]:
    """What makes two runs the same run: the training options but for HOW, and the swarm's SWARM_WHAT."""
    out = {k: v for k, v in sorted(train.items()) if k not in HOW}
    if swarm is not None:
        out.update({f"swarm.{k}": swarm[k] for k in SWARM_WHAT if k in swarm})
    return out


def differs(theirs: dict[str, Any], ours: dict[str, Any]) -> str:
    """'' when two identities agree, else the first option that differs, as a flag: '--seed 1 there, 0 here'."""
    for k in sorted(set(theirs) | set(ours)):
        if theirs.get(k) != ours.get(k):
            flag = "--" + k.removeprefix("swarm.").replace("_", "-")
            return f"{flag} {theirs.get(k, '(none)')} there, {ours.get(k, '(none)')} here"
    return ""


def comparable(row: dict[str, Any]) -> dict[str, Any]:
    """A metrics row's results (RESULTS), what an undisturbed run and a disturbed one must agree on."""
    return {k: row[k] for k in RESULTS if k in row}


@dataclass
class State:
    """What a journal says: the world's starts, each slot's last record, the rows, and how many slot
    records repeat an earlier slot (batches run again) or disagree with it (never, if deterministic)."""

    run: dict[str, Any]
    starts: int = 0
    slots: dict[int, tuple[float, int]] = field(default_factory=dict)
    versions: dict[int, int] = field(default_factory=dict)  # the weights version each slot last ran on (−1: unknown)
    rows: dict[int, dict[str, Any]] = field(default_factory=dict)
    reruns: int = 0
    mismatches: int = 0
    done: bool = False
    good_bytes: int = 0  # the length of the file without a torn last line

    @property
    def position(self) -> int:
        """Slots 0 .. position−1 have run (the learner can have applied no slot at or above it)."""
        return max(self.slots, default=-1) + 1

    def add(self, rec: dict[str, Any]) -> None:
        if "start" in rec:
            self.starts = max(self.starts, int(rec["start"]))
        elif "slot" in rec:
            s, value, v = int(rec["slot"]), (float(rec["correct"]), int(rec["seen"])), int(rec.get("version", -1))
            if s in self.slots:
                self.reruns += 1
                self.mismatches += int(self.slots[s] != value and self.versions[s] == v)
            self.slots[s], self.versions[s] = value, v
        elif "row" in rec:
            self.rows[int(rec["row"]["epoch"])] = rec["row"]
        elif "done" in rec:
            self.done = True
        else:
            raise KeyError("no start, slot or row")


def read(path: str | os.PathLike) -> State:
    """The journal at `path` (JournalError if it is not one, or is corrupt before its last line)."""
    path = Path(path)
    try:
        raw = path.read_bytes()
    except OSError as exc:
        raise JournalError(f"{path}: {exc.strerror or exc}") from None
    body, newline, _torn = raw.rpartition(b"\n")  # `torn`: what follows the last newline, a cut append (or nothing)
    state: State | None = None
    for n, line in enumerate(body.split(b"\n") if newline else [], 1):
        try:
            rec = json.loads(line)
            if not isinstance(rec, dict):
                raise ValueError("not a JSON object")
            if state is None:
                if rec.get("journal") != FORMAT or rec.get("version") != VERSION or not isinstance(rec.get("run"), dict):
                    raise JournalError(f"{path}: not a {FORMAT} v{VERSION} file")
                state = State(rec["run"])
            else:
                state.add(rec)
        except (ValueError, KeyError, TypeError) as exc:
            if isinstance(exc, JournalError):
                raise
            raise JournalError(f"{path}: line {n} is corrupt ({type(exc).__name__}: {exc})") from None
    if state is None:
        raise JournalError(f"{path}: empty (no {FORMAT} header)")
    state.good_bytes = len(body) + len(newline)
    return state


def check(folder: str | os.PathLike, run: dict[str, Any]) -> State | None:
    """What the journal of `run` in `folder` says (None: there is none), without writing anything;
    JournalError if it is another run's or corrupt."""
    path = Path(folder) / FILE
    if not path.is_file():
        return None
    state = read(path)
    why = differs(state.run, run)
    if why:
        raise JournalError(f"{path} is the journal of another run ({why})")
    return state


class Journal:
    """The world's journal file, open for appending; `state` is what it says so far."""

    def __init__(self, path: Path, state: State):
        self.path = path
        self.state = state
        self._fd = os.open(path, os.O_WRONLY | os.O_APPEND)

    @classmethod
    def create(cls, folder: str | os.PathLike, run: dict[str, Any]) -> "Journal":
        """A fresh journal for `run` (an identity), replacing any other in `folder`."""
        path = Path(folder) / FILE
        path.parent.mkdir(parents=True, exist_ok=True)
        tmp = path.with_suffix(".tmp")
        with open(tmp, "w") as fh:
            fh.write(json.dumps({"journal": FORMAT, "version": VERSION, "run": run}) + "\n")
            fh.flush()
            os.fsync(fh.fileno())
        os.replace(tmp, path)
        _sync_folder(path.parent)
        return cls(path, State(run))

    @classmethod
    def resume(cls, folder: str | os.PathLike, run: dict[str, Any]) -> "Journal":
        """The journal of `run` in `folder`, continued (a new one if there is none); JournalError if it
        belongs to another run or is corrupt. A torn last line is cut off."""
        path = Path(folder) / FILE
        state = check(folder, run)
        if state is None:
            return cls.create(folder, run)
        if state.good_bytes < path.stat().st_size:
            os.truncate(path, state.good_bytes)
            log.warning("world journal: a torn last record (the world was killed while writing it) was cut off")
        return cls(path, state)

    def close(self) -> None:
        if self._fd >= 0:
            os.close(self._fd)
            self._fd = -1

    def _append(self, rec: dict[str, Any]) -> None:
        os.write(self._fd, (json.dumps(rec) + "\n").encode())
        os.fsync(self._fd)
        self.state.add(rec)

    def start(self) -> int:
        """Record one more start of the world; its number k (batch ids from k·BATCH_IDS)."""
        k = self.state.starts + 1
        self._append({"start": k})
        return k

    def slot(self, s: int, correct: float, seen: int, version: int) -> None:
        before, on = self.state.slots.get(s), self.state.versions.get(s)
        self._append({"slot": s, "correct": correct, "seen": seen, "version": version})
        if before is not None and before != (correct, seen) and on == version:
            log.warning("world journal: slot %d ran again with another result (%r, then %r): the run is not "
                        "deterministic here", s, before, (correct, seen))

    def row(self, row: dict[str, Any]) -> None:
        self._append({"row": row})

    def finish(self) -> None:
        if not self.state.done:
            self._append({"done": True})


def _sync_folder(folder: Path) -> None:
    fd = os.open(folder, os.O_RDONLY)
    try:
        os.fsync(fd)
    finally:
        os.close(fd)
