"""Every option a user can get wrong is one line `maic: error: --option VALUE: ...`, exit 2, no
traceback, before any data is loaded; --version, the grouped --help and --data-dir's default."""
from __future__ import annotations

import socket
import subprocess
import sys
import tomllib
from pathlib import Path

import pytest
import torch

import agents.data
import deploy.cli
from deploy.cli import build_parser, main
from learner.config import TrainConfig

REPO = Path(__file__).resolve().parents[1]


def assert_one_line_error(rc, stderr, *fragments):
    assert rc == 2, stderr
    assert "Traceback" not in stderr
    errors = [line for line in stderr.splitlines() if line.startswith("maic: error: ")]
    assert len(errors) == 1, stderr
    assert stderr.rstrip("\n").endswith(errors[0])
    for fragment in fragments:
        assert fragment in errors[0], errors[0]


@pytest.fixture
def no_data(monkeypatch):
    """Loading any dataset fails the test: the options must be refused before."""

    def refuse(*args, **kwargs):
        raise AssertionError("a dataset was loaded before the options were checked")

    monkeypatch.setattr(agents.data, "load_dataset", refuse)
    monkeypatch.setattr(torch.cuda, "is_available", lambda: False)


TRAIN_CASES = [
    (["--horizon", "0"], "--horizon 0: must be at least 1"),
    (["--rollouts", "0"], "--rollouts 0: must be at least 1"),
    (["--window", "0"], "--window 0: must be at least 1"),
    (["--stride", "-3"], "--stride -3: must be at least 0"),
    (["--batch-size", "0"], "--batch-size 0: must be at least 1"),
    (["--batch-size", "abc"], "--batch-size abc: must be an integer"),
    (["--agents", "0"], "--agents 0: must be at least 1"),
    (["--epochs-walk", "-1"], "--epochs-walk -1: must be at least 0"),
    (["--lr", "0"], "--lr 0.0: must be above 0"),
    (["--lr", "fast"], "--lr fast: must be a number"),
    (["--reward", "l3"], "--reward l3: choose one of l2, l2-softmax, ce"),
    (["--dataset", "mnistt"], "--dataset mnistt: one of mnist"),
    (["--dataset", "npz:"], "--dataset npz:: one of"),
    (["--layout", "middle"], "--layout 'middle': one of inner"),
    (["--device", "cuda"], "--device cuda: no CUDA device is available here"),
    (["--device", "gpu"], "--device gpu: one of cpu, cuda, cuda:N or mps"),
    (["--horizon-min", "9"], "--horizon-min 9: must be 0 (fixed) or between 1 and --horizon 7"),
    (["--test-subset", "-5"], "--test-subset -5: must be at least 0"),
    (["--eval-batch", "0"], "--eval-batch 0: must be at least 1"),
]


@pytest.mark.parametrize("flags,fragment", TRAIN_CASES, ids=[" ".join(c[0]) for c in TRAIN_CASES])
def test_bad_train_options_are_one_line_before_any_data(flags, fragment, no_data, tmp_path, capsys):
    rc = main(["train", *flags, "--out", str(tmp_path / "run"), "--no-progress"])
    captured = capsys.readouterr()
    assert_one_line_error(rc, captured.err, fragment)
    assert captured.out == ""
    assert not (tmp_path / "run").exists()


def test_out_naming_a_file_is_one_line(no_data, tmp_path, capsys):
    path = tmp_path / "notes.txt"
    path.write_text("a file\n")
    rc = main(["train", "--out", str(path)])
    assert_one_line_error(rc, capsys.readouterr().err, f"--out {path}: is a file")


SWARM_CASES = [
    (["--tol", "0"], "--tol 0.0: must be above 0"),
    (["--join-timeout", "0"], "--join-timeout 0.0: must be above 0"),
    (["--episodes", "0"], "--episodes 0: must be at least 1"),
    (["--staleness", "-1"], "--staleness -1: must be at least 0"),
    (["--retries", "-1"], "--retries -1: must be at least 0"),
    (["--checkpoint-every", "0"], "--checkpoint-every 0: must be at least 1"),
    (["--policy", "best"], "--policy best: choose one of greedy, sample, uniform"),
    (["--run", "a/b"], "--run 'a/b': a name of letters"),
    (["--zenoh-config", "/nonexistent.json5"], "--zenoh-config /nonexistent.json5: no such file"),
    (["--horizon", "0"], "--horizon 0: must be at least 1"),
    (["--nproc", "2", "--compile"], "--nproc/--compile: options of `maic train`'s vectorized trainer"),
    (["--gradient-sum", "all-reduce"], "--gradient-sum: options of `maic train`'s vectorized trainer"),
    (["--precision", "bfloat16"], "--precision: options of `maic train`'s vectorized trainer"),
    (["--precision", "float16"], "--precision float16: choose one of float32, bfloat16"),
]


@pytest.mark.parametrize("flags,fragment", SWARM_CASES, ids=[" ".join(c[0]) for c in SWARM_CASES])
def test_bad_swarm_options_are_one_line_before_anything_starts(flags, fragment, no_data, monkeypatch, tmp_path, capsys):
    import deploy.swarm

    monkeypatch.setattr(deploy.swarm, "launch", lambda plan: pytest.fail("the swarm was launched"))
    rc = main(["swarm", "--train", *flags, "--out", str(tmp_path / "run")])
    assert_one_line_error(rc, capsys.readouterr().err, fragment)


@pytest.mark.parametrize("argv,fragment", [
    (["eval", "CKPT", "--test-subset", "-1"], "--test-subset -1: must be at least 0"),
    (["eval", "CKPT", "--policies", "greedy,best"], "--policies greedy,best: a comma-separated list of greedy, sample, uniform"),
    (["show", "CKPT", "--count", "0"], "--count 0: must be at least 1"),
    (["show", "CKPT", "--policy", "best"], "--policy best: choose one of greedy, sample, uniform"),
    (["swarm", "--eval", "CKPT", "--test-subset", "-2"], "--test-subset -2: must be at least 0"),
])
def test_bad_eval_options_are_one_line(argv, fragment, no_data, tmp_path, capsys):
    argv = [str(tmp_path / "x.pt") if a == "CKPT" else a for a in argv]
    rc = main(argv)
    assert_one_line_error(rc, capsys.readouterr().err, fragment)


def test_missing_tensorboard_names_the_extra(no_data, monkeypatch, tmp_path, capsys):
    monkeypatch.setitem(sys.modules, "torch.utils.tensorboard", None)  # import fails as if not installed
    rc = main(["train", "--tensorboard", "--out", str(tmp_path / "run")])
    assert_one_line_error(rc, capsys.readouterr().err, "--tensorboard", "maic[tensorboard]")


def test_configs_built_field_by_field_still_work():
    """validate() is separate: a config may pass through invalid states while code builds it."""
    cfg = TrainConfig(horizon=0)
    cfg.horizon = 5
    assert cfg.validate() is cfg


def test_version(capsys):
    assert main(["--version"]) == 0
    version = tomllib.loads((REPO / "pyproject.toml").read_text())["project"]["version"]
    assert capsys.readouterr().out.strip() == f"maic {version}"
    assert deploy.cli.__version__ == version  # the fallback without installed metadata


def test_swarm_help_is_grouped(capsys):
    assert main(["swarm", "--help"]) == 0
    out = capsys.readouterr().out
    for title in ("model (", "training:", "data:", "swarm (", "faults/timeouts:"):
        assert f"\n{title}" in out, title
    # a flag sits in its group: --join-timeout after the faults title, --hidden before training's
    assert out.index("\n  --join-timeout JOIN") > out.index("\nfaults/timeouts:")
    assert out.index("\nmodel (") < out.index("\n  --hidden HIDDEN") < out.index("\ntraining:")


@pytest.mark.parametrize("command", ["train", "eval"])
def test_data_dir_default_is_shown(command, monkeypatch):
    monkeypatch.setenv("MAIC_DATA_DIR", "/some/where/data")
    parser = build_parser()
    sub = parser._subparsers._group_actions[0].choices[command]
    text = " ".join(sub.format_help().split())
    assert "(default: )" not in text
    assert "$MAIC_DATA_DIR" in text and "~/.cache/maic/data" in text and "here: /some/where/data" in text


def _maic(*args, timeout=120):
    exe = Path(sys.executable).with_name("maic")
    cmd = [str(exe)] if exe.exists() else [sys.executable, "-m", "deploy.cli"]
    return subprocess.run([*cmd, *args], capture_output=True, text=True, timeout=timeout)


@pytest.mark.slow
def test_world_on_a_taken_port_is_one_line(mnist_dir):
    with socket.socket() as s:
        s.bind(("127.0.0.1", 0))
        s.listen()
        port = s.getsockname()[1]
        proc = _maic("world", "--train", "--hub", f"tcp/127.0.0.1:{port}", "--data-dir", str(mnist_dir), "--no-download",
                     "--train-subset", "64", "--test-subset", "64", "--run", "taken")
    assert_one_line_error(proc.returncode, proc.stderr, f"tcp/127.0.0.1:{port}", "--hub")
    assert ".rs:" not in proc.stderr  # no Rust source locations


@pytest.mark.slow
def test_world_whose_agents_never_join_is_one_line(mnist_dir):
    from bus.session import free_port

    proc = _maic("world", "--train", "--hub", f"tcp/127.0.0.1:{free_port()}", "--data-dir", str(mnist_dir), "--no-download",
                 "--train-subset", "64", "--test-subset", "64", "--join-timeout", "0.5", "--run", "lonely")
    assert_one_line_error(proc.returncode, proc.stderr, "not alive after 0.5 s", "--join-timeout")
