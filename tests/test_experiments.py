"""`maic experiment` (deploy/experiments/, deploy/experiment_cli.py) at the smoke budget.

Every experiment runs once, tiny, on the first images of MNIST: its run folder must hold its
PNG figures and a results table (Markdown and CSV) with the expected rows and columns. Then the
resume contract: a finished cell is skipped, a cell without its done marker is finished from its
last.pt, and finishing it after an interruption gives what an uninterrupted run gave.
"""
from __future__ import annotations

import csv
import json
import shutil
from pathlib import Path

import pytest
import torch

from agents.config import ModelConfig, WorldConfig
from agents.data import load_dataset
from agents.net import AgentNet
from deploy.experiments import EXPERIMENTS, common, get, masks
from deploy.experiments.runner import estimate, run_experiment
from deploy.experiments.table import Table, to_markdown, write
from deploy.show import seen_mask
from learner.evaluate import eval_poses
from learner.rollout import rollout

ACCURACY = ("random_walk", "policy")
# experiment -> (figures, CSV columns, number of rows)
EXPECTED = {
    "sweep": (("sweep_heatmaps.png", "sweep_curves.png"),
              ["window", "horizon", "random_walk", "policy", "policy_sampled", "error_reduction", "epochs", "train_seconds"], 20),
    "baselines": (("baselines.png", "baselines_masked.png"), ["method", "accuracy", "epochs", "train_seconds"], 4),
    "communication": (("communication.png",),
                      ["messages", "random_walk", "policy", "policy_sampled", "error_reduction", "train_seconds"], 2),
    "agents": (("agents.png", "agents_curves.png"),
               ["graph", "agents", "random_walk", "policy", "policy_sampled", "error_reduction", "cell", "train_seconds"], 12),
    "messages": (("messages_tsne.png",), ["time", "points", "knn_accuracy", "method"], 2),
    "generalization": (("generalization.png",), ["test", "trained", "executed", "random_walk", "policy", "as_trained"], 28),
}


@pytest.fixture(autouse=True)
def one_thread():
    torch.set_num_threads(1)


@pytest.fixture(scope="module")
def data(mnist_dir):
    # the smoke budgets use the first few hundred images; the first 1,000 give the same runs
    train = load_dataset("mnist", True, mnist_dir, download=False).subset(1000)
    test = load_dataset("mnist", False, mnist_dir, download=False).subset(1000)
    return train, test


@pytest.fixture(scope="module")
def runs(tmp_path_factory):
    """Run folders of the smoke runs done so far, by experiment."""
    return {"root": tmp_path_factory.mktemp("experiments")}


def smoke(name: str, data, runs) -> Path:
    if name not in runs:
        train, test = data
        outcome = run_experiment(name, "smoke", runs["root"] / name, train_set=train, test_set=test)
        runs[name] = outcome
    return runs[name].out


def read_csv(path: Path) -> tuple[list[str], list[dict[str, str]]]:
    with open(path, newline="") as fh:
        reader = csv.DictReader(fh)
        return list(reader.fieldnames or []), list(reader)


# ------------------------------------------------------------------------- every experiment


@pytest.mark.slow
@pytest.mark.parametrize("name", EXPERIMENTS)
def test_smoke_run_writes_figures_and_table(name, data, runs):
    out = smoke(name, data, runs)
    figures, columns, count = EXPECTED[name]
    for figure in figures:
        png = out / figure
        assert png.is_file(), figure
        assert png.read_bytes()[:8] == b"\x89PNG\r\n\x1a\n"
    header, rows = read_csv(out / "results.csv")
    assert header == columns
    assert len(rows) == count
    md = (out / "results.md").read_text().splitlines()
    table_lines = [line for line in md if line.startswith("|")]
    assert len(table_lines) == count + 2  # header, rule, rows
    for row in rows:
        for key in ACCURACY + ("accuracy", "knn_accuracy"):
            if row.get(key):
                assert 0.0 <= float(row[key]) <= 100.0, (key, row)
    summary = json.loads((out / "experiment.json").read_text())
    cells = get(name).cells(get(name).BUDGETS["smoke"])
    assert summary["cells"] == [c.name for c in cells]
    assert runs[name].computed == [c.name for c in cells] and runs[name].skipped == []
    for cell in cells:
        assert (out / "cells" / cell.name / "result.json").is_file()


@pytest.mark.slow
def test_sweep_grid_and_undefined_error_reduction(data, runs):
    _, rows = read_csv(smoke("sweep", data, runs) / "results.csv")
    sweep = get("sweep")
    assert [(int(r["window"]), int(r["horizon"])) for r in rows] == [(f, T) for f in sweep.WINDOWS for T in sweep.HORIZONS]
    for r in rows:
        if r["horizon"] == "1":
            assert r["error_reduction"] == ""  # no moves, no policy: undefined
            assert r["epochs"] == "1"  # T=1 skips the policy stage
        else:
            assert r["error_reduction"] != "" or float(r["random_walk"]) == 100.0


@pytest.mark.slow
def test_agents_share_the_cells_where_the_graphs_coincide(data, runs):
    _, rows = read_csv(smoke("agents", data, runs) / "results.csv")
    cell = {(r["graph"], int(r["agents"])): r["cell"] for r in rows}
    assert cell[("directed-ring", 2)] == cell[("complete", 2)] == "complete_N2"
    assert cell[("directed-ring", 3)] == "directed-ring_N3"


@pytest.mark.slow
def test_generalization_compares_fixed_and_range_trained_models(data, runs):
    out = smoke("generalization", data, runs)
    _, rows = read_csv(out / "results.csv")
    by_model = {}
    for r in rows:
        by_model.setdefault(r["trained"], []).append((r["executed"], r["as_trained"]))
    assert by_model["T=4..10"] == [(f"T={t}", "in range" if t <= 10 else "") for t in (4, 5, 6, 7, 8, 10, 12)]
    assert by_model["N=3"] == [(f"N={n}", "yes" if n == 3 else "") for n in (1, 2, 3, 4, 5, 6, 8)]
    assert set(by_model) == {"T=4", "T=4..10", "N=3", "N=1..6"}
    ranged = json.loads((out / "cells" / "N1-6" / "result.json").read_text())["config"]
    assert (ranged["agents_min"], ranged["agents"], ranged["horizon_min"]) == (1, 6, 0)


# ----------------------------------------------------------------------------------- resume


@pytest.mark.slow
def test_resume_recomputes_only_the_missing_cell(data, runs, tmp_path):
    original = smoke("communication", data, runs)
    out = tmp_path / "communication"
    shutil.copytree(original, out)
    kept = out / "cells" / "with_messages"
    kept_stamps = {p.name: p.stat().st_mtime_ns for p in kept.iterdir()}
    redo = out / "cells" / "without_messages"
    before = json.loads((redo / "result.json").read_text())

    # interrupted after epoch 1 of 2: no done marker, last.pt is the first epoch's checkpoint
    (redo / "result.json").unlink()
    shutil.copy(redo / "epoch001.pt", redo / "last.pt")
    first_epoch = (redo / "epoch001.pt").stat().st_mtime_ns
    train, test = data
    outcome = run_experiment("communication", "smoke", out, train_set=train, test_set=test)

    assert outcome.computed == ["without_messages"] and outcome.skipped == ["with_messages"]
    assert {p.name: p.stat().st_mtime_ns for p in kept.iterdir()} == kept_stamps  # untouched
    assert (redo / "epoch001.pt").stat().st_mtime_ns == first_epoch  # epoch 1 not retrained
    assert [json.loads(line)["epoch"] for line in (redo / "metrics.jsonl").read_text().splitlines()] == [1, 2]
    after = json.loads((redo / "result.json").read_text())
    for key in ("walk", "greedy", "sample"):
        assert after[key] == before[key]  # resuming continues exactly as the uninterrupted run

    again = run_experiment("communication", "smoke", out, train_set=train, test_set=test)
    assert again.computed == [] and again.skipped == ["with_messages", "without_messages"]
    strip = lambda rows: [{k: v for k, v in r.items() if k != "train_seconds"} for r in rows]  # noqa: E731
    assert strip(read_csv(out / "results.csv")[1]) == strip(read_csv(original / "results.csv")[1])


@pytest.mark.slow
def test_parallel_cells_give_the_sequential_results(data, runs, tmp_path, mnist_dir):
    """--jobs 2: two worker processes, each loading the data itself, train what one process trains."""
    sequential = smoke("communication", data, runs)
    out = tmp_path / "communication"
    outcome = run_experiment("communication", "smoke", out, data_dir=str(mnist_dir), jobs=2)
    assert sorted(outcome.computed) == ["with_messages", "without_messages"] and outcome.skipped == []
    for cell in outcome.computed:
        ours = json.loads((out / "cells" / cell / "result.json").read_text())
        theirs = json.loads((sequential / "cells" / cell / "result.json").read_text())
        for key in ("walk", "greedy", "sample"):
            assert ours[key] == theirs[key], (cell, key)
    strip = lambda rows: [{k: v for k, v in r.items() if k != "train_seconds"} for r in rows]  # noqa: E731
    assert strip(read_csv(out / "results.csv")[1]) == strip(read_csv(sequential / "results.csv")[1])
    assert run_experiment("communication", "smoke", out, data_dir=str(mnist_dir), jobs=2).skipped == outcome.computed


@pytest.mark.slow
def test_a_run_folder_refuses_other_settings(data, runs, tmp_path):
    out = tmp_path / "communication"
    shutil.copytree(smoke("communication", data, runs), out)
    train, test = data
    other = get("communication").BUDGETS["smoke"].with_(rollouts=3)
    with pytest.raises(ValueError, match="other settings"):
        run_experiment("communication", other, out, train_set=train, test_set=test)


# ------------------------------------------------------------------------ the building blocks


def test_walk_poses_are_the_evaluators_random_walks():
    """The CNN's test masks are the windows evaluate(policy="uniform") visits, batch by batch."""
    cfg = WorldConfig(window=4, horizon=5, layout="inner-random")
    net = AgentNet(ModelConfig(window=4))
    images = torch.rand(7, 1, 28, 28)
    poses0 = eval_poses(cfg, 7, 3, 28, 28, seed=5)
    mix = torch.full((3, 3), 0.5).fill_diagonal_(0)
    ours = masks.walk_poses(cfg, poses0, 28, 28, torch.Generator().manual_seed(6), batch=4)
    gen = torch.Generator().manual_seed(6)
    theirs = [rollout(net, images[s : s + 4], poses0[s : s + 4, None], mix, cfg, "uniform", generator=gen).poses[:, :, 0]
              for s in (0, 4)]
    assert torch.equal(ours, torch.cat(theirs, dim=1))
    seen = masks.seen_masks(ours, 28, 28, 4)
    for k in range(7):
        assert torch.equal(seen[k], seen_mask(ours[:, k], 28, 28, 4))


def test_quick_fits_half_an_hour_and_paper_is_the_papers_protocol():
    for name in EXPERIMENTS:
        assert estimate(name, "quick") <= 30 * 60, name
        module = get(name)
        paper = module.BUDGETS["paper"]
        assert (paper.epochs_walk, paper.epochs_policy, paper.batch_size, paper.train_subset, paper.test_subset) == (30, 20, 64, 0, 0)
        for cell in module.cells(paper):
            assert cell.cfg.rollouts == module.PAPER_ROLLOUTS and cell.cfg.reward == common.recommended().reward


def test_knn_accuracy_of_separated_and_of_mixed_points():
    from deploy.experiments.embed import knn_accuracy  # (tsne: in the messages smoke run; sklearn imports in ~2 s)

    labels = torch.arange(4).repeat_interleave(6)
    apart = torch.randn(24, 5, generator=torch.Generator().manual_seed(0)) * 0.01 + 10 * labels[:, None].float()
    assert knn_accuracy(apart, labels) == 1.0  # every neighbour is of the point's own class
    line = torch.zeros(24, 5) + torch.arange(24.0)[:, None]  # points on a line, classes alternating along it
    assert knn_accuracy(line, torch.arange(24) % 2) == 0.0  # 3 of the 5 nearest are of the other class
    assert knn_accuracy(apart[:1], labels[:1]) != knn_accuracy(apart[:1], labels[:1])  # nan: no neighbour


def test_error_reduction_and_tables(tmp_path):
    assert common.error_reduction(0.8, 0.9) == pytest.approx(0.5)
    assert common.error_reduction(1.0, 1.0) is None
    table = Table([("a", "A"), ("b", "B (%)")], [{"a": "x", "b": 12.345}, {"a": "y", "b": None}])
    assert "| x | 12.35 |" in to_markdown(table) and "| y | n/a |" in to_markdown(table)
    md, path = write(table, tmp_path)
    assert path.read_text().splitlines() == ["a,b", "x,12.3450", "y,"]


@pytest.mark.slow
def test_cli(tmp_path, capsys, monkeypatch, mnist_dir):
    from deploy.cli import main

    assert main(["experiment", "all", "--estimate"]) == 0
    assert len(capsys.readouterr().out.splitlines()) == len(EXPERIMENTS)
    monkeypatch.setenv("MAIC_DATA_DIR", str(mnist_dir))
    assert main(["experiment", "messages", "--budget", "smoke", "--out", str(tmp_path / "m")]) == 0
    assert capsys.readouterr().out.strip() == str(tmp_path / "m" / "results.md")
    assert (tmp_path / "m" / "messages_tsne.png").is_file()


def test_the_cnn_resumes_exactly(data, tmp_path):
    from deploy.experiments import cnn

    train, test = data
    cfg = common.cell_config(common.Smoke(), 10, agents=2, window=2, horizon=4)
    whole = cnn.fit(train, test, common.recommended(**{**cfg.to_dict(), "out": str(tmp_path / "whole")}), epochs=2)
    parts = common.recommended(**{**cfg.to_dict(), "out": str(tmp_path / "parts")})
    cnn.fit(train, test, parts, epochs=1)  # interrupted after one epoch
    resumed = cnn.fit(train, test, parts, epochs=2)
    assert resumed["epochs"] == 2 and resumed["accuracy"] == whole["accuracy"]
    assert 0.0 < resumed["test_seen_fraction"] < 0.1  # 2 agents × 4 windows of 2×2 pixels: at most 32 of 784


def test_layout_flag_sets_every_cells_starts(tmp_path, capsys, monkeypatch, mnist_dir):
    """--layout corners: every cell trains from the paper's corner starts, in its own run folder."""
    from deploy.cli import main

    monkeypatch.setenv("MAIC_DATA_DIR", str(mnist_dir))
    monkeypatch.chdir(tmp_path)
    assert main(["experiment", "communication", "--budget", "smoke", "--layout", "corners"]) == 0
    out = tmp_path / "runs" / "experiments" / "communication-smoke-corners"
    assert capsys.readouterr().out.strip() == str(Path("runs/experiments/communication-smoke-corners/results.md"))
    for cell in ("with_messages", "without_messages"):
        assert json.loads((out / "cells" / cell / "result.json").read_text())["config"]["layout"] == "corners"
    assert json.loads((out / "experiment.json").read_text())["budget"]["layout"] == "corners"
    assert main(["experiment", "communication", "--budget", "smoke", "--layout", "0,0;1,1"]) == 2
    assert "experiments take a named layout" in capsys.readouterr().err
    assert main(["experiment", "communication", "--budget", "smoke", "--layout", "nowhere"]) == 2
    assert "neither one of inner" in capsys.readouterr().err
