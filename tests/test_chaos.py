"""Swarm training that loses nothing (docs/SWARM.md, "What survives what").

A seeded chaos driver (deploy/chaos.py) SIGKILLs the world, the learner and the agents of a small
`maic swarm --train` at seeded random times, or everything at once followed by `--resume`; the final
last.pt (model, optimizer, torch RNG), the metrics rows' results and the learner's per-update losses
equal those of the same run undisturbed, bit for bit. Around it: the journal and the checkpoints
survive kills mid-write, a replay of an applied slot is dropped even after a restart, and `--resume`
of a folder that is not this run's is one line, with nothing overwritten.
"""
from __future__ import annotations

import hashlib
import json
import os
import re
import shutil
import subprocess
import sys
from pathlib import Path

import pytest
import torch

from deploy import chaos

from support.chaos_run import ARGS


def _same(rep: chaos.Report, out: Path, undisturbed) -> None:
    assert rep.rc == 0, rep.text[-4000:]
    assert not rep.leftovers, f"processes left behind: {rep.leftovers}"
    assert rep.mismatches == 0  # every batch run again gave the result of its first run
    assert chaos.differences(undisturbed[1], chaos.digest(out)) == []


@pytest.mark.slow
def test_seeded_kills_of_every_role_end_with_the_undisturbed_bits(undisturbed, tmp_path):
    out = tmp_path / "run"
    plan = chaos.KillPlan(seed=3, kills=6, agents=2, gap=(0.6, 1.5))
    rep = chaos.run(ARGS, out, plan, timeout=300)
    _same(rep, out, undisturbed)
    landed = {k["victim"] for k in rep.kills if k["pid"] is not None}
    assert {"world", "learner", "agent 0", "agent 1"} <= landed, rep.kills
    # the world came back; the batches whose updates a learner restart lost ran again (each once more at least), with the
    # same results (rep.mismatches == 0 above); how many were lost depends on when the learner died after its checkpoint
    lost = sum(int(k) for k in re.findall(r"running again the (\d+) batch", rep.text))
    assert rep.world_starts >= 2 and rep.reruns >= lost
    assert "the learner restarted at weights version" in rep.text and "Traceback" not in rep.text


@pytest.mark.slow
def test_a_whole_swarm_sigkill_then_resume_ends_with_the_undisturbed_bits(undisturbed, tmp_path):
    """The resume is `maic swarm --train --out DIR --resume` alone: the run folder says which run it was."""
    out = tmp_path / "run"
    rep = chaos.run(ARGS, out, whole_swarm_at=2.0, timeout=300)
    _same(rep, out, undisturbed)
    assert [k["victim"] for k in rep.kills] == ["everything"]
    # last.prev.pt when the kill fell between a checkpoint's two renames (learner/checkpoint.save): both are resumable
    assert re.search(r"maic swarm: resuming last(\.prev)?\.pt at version \d+", rep.text), rep.text[-3000:]


# ---------------------------------------------------------------------------------- run folders


def _tree(folder: Path) -> dict[str, str]:
    return {str(p.relative_to(folder)): hashlib.sha256(p.read_bytes()).hexdigest() for p in sorted(folder.rglob("*"))
            if p.is_file()}


@pytest.mark.slow
def test_resume_refuses_a_foreign_or_corrupt_folder_in_one_line(undisturbed, tmp_path, capsys):
    from deploy.cli import main

    def refused(folder: Path, *extra: str) -> str:
        before = _tree(folder)
        assert main(["swarm", "--train", *ARGS, *extra, "--out", str(folder), "--resume"]) == 2
        err = [line for line in capsys.readouterr().err.splitlines() if line.startswith("maic: error:")]
        assert len(err) == 1 and "started" not in err[0], err
        assert _tree(folder) == before  # nothing written, nothing removed
        return err[0]

    run = tmp_path / "run"
    shutil.copytree(undisturbed[0], run)
    assert "--seed 1, but the run there has 0" in refused(run, "--seed", "1")  # flags of another run
    assert "--window 6, but the run there has 8" in refused(run, "--window", "6")
    (tmp_path / "empty").mkdir()
    assert "no swarm run to continue there (no swarm_plan.json)" in refused(tmp_path / "empty")
    trained = tmp_path / "trained"  # a checkpoint that is not a swarm learner's (`maic train` writes such)
    trained.mkdir()
    data = torch.load(run / "last.pt", weights_only=True)
    del data["swarm"]
    torch.save(data, trained / "last.pt")
    shutil.copy(run / "swarm_plan.json", trained / "swarm_plan.json")
    assert "not a swarm learner's checkpoint" in refused(trained)
    (trained / "swarm_plan.json").write_text("{")
    assert "not a readable swarm plan" in refused(trained)
    lines = (run / "world_journal.jsonl").read_text().splitlines()
    (run / "world_journal.jsonl").write_text("\n".join(lines[:3] + ["{not json"] + lines[3:]) + "\n")
    assert "line 4 is corrupt" in refused(run)
    shutil.copy(undisturbed[0] / "world_journal.jsonl", run / "world_journal.jsonl")
    for name in ("last.pt", "last.prev.pt"):  # both checkpoints truncated: nothing to resume from
        (run / name).write_bytes((run / name).read_bytes()[:1000])
    assert "not a readable maic checkpoint" in refused(run)


# ------------------------------------------------------------------------------ disk faults


def test_a_checkpoint_killed_mid_write_is_never_the_one_loaded(tmp_path):
    from learner import checkpoint

    path = tmp_path / "last.pt"
    checkpoint.save(path, {"step": 1, "w": torch.arange(4.0)}, keep_previous=True)
    checkpoint.save(path, {"step": 2, "w": torch.arange(4.0)}, keep_previous=True)
    # a process SIGKILLed in the middle of writing step 3 (after half of its bytes)
    code = ("import os, signal, sys, torch\n"
            "from learner import checkpoint\n"
            "def half(obj, fh):\n"
            "    fh.write(b'PK' * 5000); fh.flush(); os.kill(os.getpid(), signal.SIGKILL)\n"
            "torch.save = half\n"
            f"checkpoint.save({str(path)!r}, {{'step': 3, 'w': torch.zeros(10**6)}}, keep_previous=True)\n")
    proc = subprocess.run([sys.executable, "-c", code], env={**os.environ, "PYTHONPATH": str(Path(__file__).parents[1])})
    assert proc.returncode == -9 and (tmp_path / "last.pt.tmp").is_file()
    got, data, why = checkpoint.load_latest(path)
    assert got == path and data["step"] == 2 and why == ""
    # a newest checkpoint that does not load (a disk that lost its end): the previous one, with the reason
    path.write_bytes(path.read_bytes()[:100])
    got, data, why = checkpoint.load_latest(path)
    assert got == tmp_path / "last.prev.pt" and data["step"] == 1 and "using the previous checkpoint" in why
    checkpoint.previous(path).write_bytes(b"garbage")
    with pytest.raises(checkpoint.CheckpointError, match="last.pt.*last.prev.pt"):
        checkpoint.load_latest(path)


def test_the_journal_survives_a_torn_append_and_refuses_another_run(tmp_path):
    from learner import journal

    run = journal.identity({"seed": 0, "window": 8, "threads": 1}, {"staleness": 0, "hub": "x"})
    assert "threads" not in run and "swarm.hub" not in run and run["swarm.staleness"] == 0
    j = journal.Journal.create(tmp_path, run)
    assert j.start() == 1
    j.slot(0, 5.0, 64, 0)
    j.slot(1, 7.5, 64, 0)  # a random walk's batch on the version before its slot
    j.row({"epoch": 0, "stage": 1, "version": 0, "test_greedy": 0.5, "episodes_per_s": 123.0})
    j.slot(1, 7.5, 64, 0)  # run again (a learner restart) on the same version: the same result
    j.slot(1, 6.0, 64, 1)  # and on the next version: the agents decide otherwise, which is no mismatch
    j.close()
    path = tmp_path / journal.FILE
    with open(path, "ab") as fh:
        fh.write(b'{"slot": 2, "corr')  # a world killed in the middle of an append
    state = journal.read(path)
    assert (state.position, state.reruns, state.mismatches, state.starts) == (2, 2, 0, 1)
    assert state.versions == {0: 0, 1: 1}
    assert journal.comparable(state.rows[0]) == {"epoch": 0, "stage": 1, "version": 0, "test_greedy": 0.5}
    j = journal.Journal.resume(tmp_path, run)  # the torn line is cut off before anything is appended
    assert j.start() == 2
    j.slot(2, 1.0, 64, 2)
    j.close()
    assert journal.read(path).position == 3 and path.read_text().count('{"slot": 2') == 1  # whole records only
    with pytest.raises(journal.JournalError, match="--seed 0 there, 1 here"):
        journal.Journal.resume(tmp_path, {**run, "seed": 1})
    path.write_text(path.read_text().replace('"start": 2', '"start": ', 1))
    with pytest.raises(journal.JournalError, match="line 8 is corrupt"):
        journal.read(path)
    other = journal.Journal.create(tmp_path / "other", run)
    other.slot(0, 1.0, 64, 0)
    other.slot(0, 2.0, 64, 0)  # the same version, another result: counted
    other.close()
    assert journal.read(tmp_path / "other" / journal.FILE).mismatches == 1


def test_a_restarted_learner_drops_replays_of_the_slots_it_has_applied():
    """Exactly once across a restart: a learner resumed at version 5 (5 updates applied) drops the genuine
    episodes of slot 3 (and then the trajectories and outcome of that batch), and takes slot 5's."""
    from agents.graph import load_graph
    from agents.net import AgentNet
    from agents.swarm_config import SwarmConfig
    from bus.wire import WireError
    from learner.config import TrainConfig
    from learner.server import LearnerNode

    cfg = TrainConfig(agents=2)
    node = LearnerNode(cfg, SwarmConfig(), load_graph("complete", 2), AgentNet(cfg.model_config(1, 28, 28, 10)), version=5,
                       out="")
    B, R, T = 2, 1, cfg.horizon
    ep = {"batch": 40, "slot": 3, "epoch_end": False, "mode": "train", "images": torch.zeros(B, 1, 28, 28),
          "poses0": torch.zeros(B, R, 2, 2, dtype=torch.long), "image_ids": torch.arange(B), "window": cfg.window,
          "stride": 0, "horizon": T, "tol": 1e-6, "max_rounds": 10, "version": 3, "policy": "sample"}
    with pytest.raises(WireError, match="slot 3 is already applied here"):
        node._on_episodes(ep)
    traj = {"sender": 0, "batch": 40, "version": 3, "policy": "sample"}
    for handler, msg in ((node._on_trajectory, traj), (node._on_outcome, {"batch": 40, "ok": True})):
        with pytest.raises(WireError, match="its slot is already applied"):
            handler(msg)
    node._on_episodes({**ep, "batch": 41, "slot": 5, "version": 5})
    assert node.box.get(("ep", 41)) is not None and not [k for k in node.box.keys() if k[1] == 40]
