"""The `maic` command end to end: train, eval, show, and one-line user errors."""
from __future__ import annotations

import csv
import json
import subprocess
import sys
from pathlib import Path

import pytest
import torch

from deploy.cli import build_parser, main

REPO = Path(__file__).resolve().parents[1]
PNG = b"\x89PNG\r\n\x1a\n"
TINY = ["--agents", "2", "--window", "4", "--horizon", "4", "--rollouts", "2", "--hidden", "16", "--message", "4",
        "--conv1", "4", "--conv2", "4", "--train-subset", "128", "--test-subset", "100", "--epochs-walk", "1",
        "--epochs-policy", "1", "--no-progress"]


@pytest.fixture(scope="module")
def trained(mnist_dir, tmp_path_factory):
    """One tiny `maic train` run: (run folder, stdout, stderr)."""
    out = tmp_path_factory.mktemp("cli_run")
    cap = _Capture()
    with cap:
        rc = main(["train", *TINY, "--data-dir", str(mnist_dir), "--no-download", "--out", str(out)])
    assert rc == 0, cap.err
    return out, cap.out, cap.err


class _Capture:
    """stdout/stderr of an in-process main() (capsys is function-scoped; the fixture is per module)."""

    def __enter__(self):
        import io

        self._old = sys.stdout, sys.stderr
        sys.stdout, sys.stderr = self._out, self._err = io.StringIO(), io.StringIO()
        return self

    def __exit__(self, *exc):
        sys.stdout, sys.stderr = self._old
        self.out, self.err = self._out.getvalue(), self._err.getvalue()


def test_train_prints_the_checkpoint_and_writes_metrics_and_figure(trained):
    out, stdout, stderr = trained
    lines = stdout.splitlines()
    assert lines == [str(out / "last.pt")]
    assert Path(lines[0]).is_file()
    rows = [json.loads(line) for line in (out / "metrics.jsonl").read_text().splitlines()]
    assert [(r["epoch"], r["stage"]) for r in rows] == [(1, 1), (2, 2)]
    assert all(0.0 <= r[k] <= 1.0 for r in rows for k in ("test_greedy", "test_sample", "test_uniform"))
    assert (out / "accuracy.png").read_bytes()[:8] == PNG
    assert "epoch 2 (stage 2)" in stderr
    data = torch.load(out / "last.pt", map_location="cpu", weights_only=True)
    assert data["config"]["train_subset"] == 128 and data["config"]["hidden"] == 16


def test_resume_announces_the_run_it_continues(trained, mnist_dir, tmp_path):
    """`maic train --resume` names the checkpoint's settings (here N_r=2), not the flags' defaults (N_r=30)."""
    import shutil

    out, _, _ = trained
    copy = tmp_path / "run"
    shutil.copytree(out, copy)
    cap = _Capture()
    with cap:
        rc = main(["train", "--resume", "--epochs-walk", "1", "--epochs-policy", "2", "--test-subset", "100", "--no-progress",
                   "--data-dir", str(mnist_dir), "--no-download", "--out", str(copy)])
    assert rc == 0, cap.err
    first = cap.err.splitlines()[0]
    assert "N_r=2" in first and "resuming after epoch 2" in first, first
    assert [json.loads(line)["epoch"] for line in (copy / "metrics.jsonl").read_text().splitlines()] == [1, 2, 3]


def test_eval_writes_one_prediction_per_test_image(trained, mnist_dir, mnist_test, tmp_path, capsys):
    out, _, _ = trained
    csv_path = tmp_path / "sub" / "pred.csv"
    rc = main(["eval", str(out / "last.pt"), "--test-subset", "37", "--data-dir", str(mnist_dir), "--predictions", str(csv_path)])
    assert rc == 0
    stdout = capsys.readouterr().out
    with open(csv_path, newline="") as fh:
        rows = list(csv.reader(fh))
    assert rows[0] == ["index", "label", "predicted"]
    body = [[int(v) for v in row] for row in rows[1:]]
    assert [r[0] for r in body] == list(range(37))
    assert [r[1] for r in body] == mnist_test.labels[:37].tolist()
    assert all(0 <= r[2] < 10 for r in body)
    # the CSV holds the greedy predictions whose accuracy eval printed
    accuracy = sum(r[1] == r[2] for r in body) / 37
    assert f"greedy   test accuracy {100 * accuracy:.2f}% on 37 images" in stdout
    assert "sample   test accuracy" in stdout


def test_show_writes_a_png(trained, mnist_dir, tmp_path, capsys):
    out, _, _ = trained
    png = tmp_path / "fig" / "X.png"
    rc = main(["show", str(out / "last.pt"), "--out", str(png), "--count", "3", "--data-dir", str(mnist_dir)])
    assert rc == 0
    assert capsys.readouterr().out.strip() == str(png)
    assert png.read_bytes()[:8] == PNG


def _assert_user_error(rc, stderr, *fragments):
    assert rc == 2
    assert "Traceback" not in stderr
    errors = [line for line in stderr.splitlines() if line.startswith("maic: error: ")]
    assert len(errors) == 1, stderr
    assert stderr.rstrip("\n").endswith(errors[0])  # the error is the last thing printed
    for fragment in fragments:
        assert fragment in errors[0], errors[0]


def _not_a_checkpoint(tmp_path):
    path = tmp_path / "notes.pt"
    path.write_text("just some text, not a checkpoint\n")
    return path


def _foreign_checkpoint(tmp_path):
    path = tmp_path / "other.pt"
    torch.save({"weights": torch.zeros(3)}, path)
    return path


@pytest.mark.parametrize(
    "case",
    ["missing graph file", "graph size", "missing dataset", "text as checkpoint", "foreign checkpoint", "missing checkpoint"],
)
def test_user_errors_are_one_line_and_exit_2(case, tmp_path, capsys):
    out = ["--out", str(tmp_path / "run")]
    if case == "missing graph file":
        graph = str(tmp_path / "nope.json")
        argv, fragments = ["train", *TINY, "--graph", graph, *out], [graph, "file not found"]
    elif case == "graph size":
        graph = str(REPO / "deploy" / "graphs" / "complete3.edgelist")
        argv, fragments = ["train", *TINY, "--graph", graph, *out], ["3 nodes", "--agents is 2"]
    elif case == "missing dataset":
        argv, fragments = ["train", *TINY, "--data-dir", "/nonexistent", "--no-download", *out], ["/nonexistent", "mnist"]
    elif case == "text as checkpoint":
        path = _not_a_checkpoint(tmp_path)
        argv, fragments = ["eval", str(path)], [str(path), "not a readable maic checkpoint"]
    elif case == "foreign checkpoint":
        path = _foreign_checkpoint(tmp_path)
        argv, fragments = ["eval", str(path)], [str(path), "not a maic checkpoint"]
    else:
        path = tmp_path / "absent.pt"
        argv, fragments = ["show", str(path)], [str(path), "no such checkpoint"]
    rc = main(argv)
    captured = capsys.readouterr()
    _assert_user_error(rc, captured.err, *fragments)
    assert captured.out == ""


def test_a_user_error_in_a_spawned_process_of_nproc_is_one_line_and_exit_2(tmp_path, capsys, monkeypatch):
    """What each process `maic train --nproc` spawns runs (deploy/cli.spawned_train_process): a missing dataset is one
    line naming the process, and exit status 2, which learner/launch.py then reports (tests/test_launch.py)."""
    from deploy.cli import spawned_train_process
    from deploy.flags import config_from_args

    args = build_parser().parse_args(["train", *TINY, "--data-dir", "/nonexistent", "--no-download", "--out", str(tmp_path / "r")])
    monkeypatch.setenv("RANK", "1")
    with pytest.raises(SystemExit) as exc:
        spawned_train_process(config_from_args(args).to_dict(), False)
    err = capsys.readouterr().err.strip().splitlines()
    assert exc.value.code == 2 and len(err) == 1 and err[0].startswith("maic: error (process 1): ") and "/nonexistent" in err[0]


@pytest.mark.slow
def test_the_installed_command_reports_errors_without_a_traceback(tmp_path):
    exe = Path(sys.executable).with_name("maic")
    cmd = [str(exe)] if exe.exists() else [sys.executable, "-m", "deploy.cli"]
    path = _not_a_checkpoint(tmp_path)
    proc = subprocess.run([*cmd, "eval", str(path)], capture_output=True, text=True, timeout=120, cwd=tmp_path)
    _assert_user_error(proc.returncode, proc.stderr, str(path))
    assert proc.stdout == ""


def test_eval_runs_a_checkpoint_with_another_team_size_and_horizon(trained, mnist_dir, monkeypatch, capsys):
    """--agents / --horizon: the shared weights run with N=3 on the 3-agent graph and T=6."""
    import learner.evaluate
    from agents.graph import load_graph

    calls, real = [], learner.evaluate.evaluate

    def spy(net, images, labels, mix, wcfg, agents, *args, **kwargs):
        calls.append((agents, wcfg.horizon, mix.clone()))
        return real(net, images, labels, mix, wcfg, agents, *args, **kwargs)

    monkeypatch.setattr(learner.evaluate, "evaluate", spy)
    out, _, _ = trained
    argv = ["eval", str(out / "last.pt"), "--test-subset", "20", "--data-dir", str(mnist_dir), "--policies", "greedy"]
    assert main(argv) == 0 and main([*argv, "--agents", "3", "--horizon", "6"]) == 0
    (n0, t0, mix0), (n1, t1, mix1) = calls
    assert (n0, t0) == (2, 4) and torch.equal(mix0, load_graph("complete", 2).mix_matrix())  # the checkpoint's own
    assert (n1, t1) == (3, 6) and torch.equal(mix1, load_graph("complete", 3).mix_matrix())
    assert capsys.readouterr().out.count("on 20 images") == 2


def test_a_shipped_models_name_works_for_eval_show_and_swarm_eval(trained, mnist_dir, tmp_path, monkeypatch, capsys):
    """`maic eval NAME`, `maic show NAME`, `maic swarm --eval NAME` find models/NAME.pt (learner/models.py)."""
    import shutil

    import learner.models
    from deploy import swarm_cli
    from deploy.cli import build_parser

    models = tmp_path / "models"
    models.mkdir()
    shutil.copy(trained[0] / "last.pt", models / "tiny-test.pt")
    monkeypatch.setattr(learner.models, "REPO_MODELS", models)
    monkeypatch.chdir(tmp_path)
    assert main(["eval", "tiny-test", "--test-subset", "10", "--data-dir", str(mnist_dir), "--policies", "greedy"]) == 0
    assert "greedy   test accuracy" in capsys.readouterr().out
    assert main(["show", "tiny-test", "--count", "2", "--data-dir", str(mnist_dir)]) == 0
    assert capsys.readouterr().out.strip() == "show-tiny-test.png"  # here, not in the (maybe read-only) models folder
    assert (tmp_path / "show-tiny-test.png").read_bytes()[:8] == PNG
    args = build_parser().parse_args(["swarm", "--eval", "tiny-test", "--data-dir", str(mnist_dir)])
    cfg = swarm_cli.train_config(args)
    assert args.eval == str(models / "tiny-test.pt") and cfg.hidden == 16  # the plan carries the file
    rc = main(["eval", "no-such-model"])
    _assert_user_error(rc, capsys.readouterr().err, "no-such-model", "tiny-test")
