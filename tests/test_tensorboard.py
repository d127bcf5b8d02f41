"""--tensorboard: event files with the per-update and per-epoch scalars; off, nothing is written
and the training numbers are those of a run without it. Needs the tensorboard extra (scripts/install.sh
installs it); without it these tests fail rather than skip."""
from __future__ import annotations

import json
from pathlib import Path

import pytest

from deploy.cli import main
from learner.tensorboard import SUBDIR, Writer, open_writer

TINY = ["--agents", "2", "--window", "4", "--horizon", "3", "--rollouts", "2", "--hidden", "8", "--message", "4",
        "--conv1", "4", "--conv2", "4", "--train-subset", "96", "--test-subset", "50", "--batch-size", "32",
        "--epochs-walk", "1", "--epochs-policy", "1", "--no-progress"]
TIMING = ("train_seconds", "images_per_s")


def _scalars(folder: Path) -> dict[str, list[tuple[int, float]]]:
    from tensorboard.backend.event_processing.event_accumulator import EventAccumulator

    acc = EventAccumulator(str(folder))
    acc.Reload()
    return {tag: [(e.step, e.value) for e in acc.Scalars(tag)] for tag in acc.Tags()["scalars"]}


def _rows(out: Path) -> list[dict]:
    rows = [json.loads(line) for line in (out / "metrics.jsonl").read_text().splitlines()]
    return [{k: v for k, v in r.items() if k not in TIMING} for r in rows]


def test_train_with_tensorboard_writes_the_scalars_and_the_same_numbers(mnist_dir, tmp_path, capsys):
    on, off = tmp_path / "on", tmp_path / "off"
    common = [*TINY, "--data-dir", str(mnist_dir), "--no-download"]
    assert main(["train", *common, "--tensorboard", "--out", str(on)]) == 0
    assert main(["train", *common, "--out", str(off)]) == 0
    capsys.readouterr()
    assert not (off / SUBDIR).exists()
    assert list((on / SUBDIR).glob("events.out.tfevents.*"))
    scalars = _scalars(on / SUBDIR)
    for tag in ("update/loss", "update/reward", "update/accuracy", "update/images_per_s"):
        assert [step for step, _ in scalars[tag]] == list(range(6)), tag  # 96 images / 32 per update, 2 epochs
    for tag in ("epoch/test_greedy", "epoch/test_sample", "epoch/train_loss"):
        assert [step for step, _ in scalars[tag]] == [1, 2], tag
    rows = _rows(on)
    assert [v for _, v in scalars["epoch/test_greedy"]] == pytest.approx([r["test_greedy"] for r in rows])
    assert rows == _rows(off)  # the training numbers do not depend on the flag


def test_an_off_writer_does_nothing(tmp_path):
    w = open_writer(False, tmp_path)
    assert not w.on
    w.update(64, loss=1.0)
    w.scalars("epoch", {"test_greedy": 0.5}, 1)
    w.flush()
    w.close()
    assert list(tmp_path.iterdir()) == []


def test_the_learner_logs_its_update_rows(tmp_path):
    """The swarm learner's row per update (learner_updates.jsonl) goes to TensorBoard as learner/*."""
    w = Writer(tmp_path / SUBDIR)
    row = {"batch": 0, "loss": 0.5, "reward": -0.2, "logprob_gap": 1e-7, "q_gap": 0.0, "staleness": 1}
    w.scalars("learner", row, 1)
    w.close()
    tags = set(_scalars(tmp_path / SUBDIR))
    assert {f"learner/{k}" for k in row} <= tags


def test_the_learner_opens_a_writer_only_when_training_with_the_flag(tmp_path):
    from agents.graph import load_graph
    from agents.swarm_config import SwarmConfig
    from learner.config import TrainConfig
    from learner.server import LearnerNode

    graph = load_graph("complete", 2)
    small = dict(hidden=8, message=4, conv1=4, conv2=4)
    on = LearnerNode.fresh(TrainConfig(**small, tensorboard=True, out=str(tmp_path / "on")), SwarmConfig(), graph, 1, 28, 28, 10)
    off = LearnerNode.fresh(TrainConfig(**small, out=str(tmp_path / "off")), SwarmConfig(), graph, 1, 28, 28, 10)
    assert on.tb.on and not off.tb.on
    on.tb.close()
    assert (tmp_path / "on" / SUBDIR).is_dir() and not (tmp_path / "off" / SUBDIR).exists()
