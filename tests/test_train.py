"""learner/train.py: what each stage trains, exact resume, and one short real MNIST training."""
from __future__ import annotations

import json
import time
from pathlib import Path

import pytest
import torch

from agents.graph import load_graph
from agents.net import DECISION_MODULES, PERCEPTION_MODULES
from learner import checkpoint
from learner.config import TrainConfig
from learner.evaluate import evaluate
from learner.schedule import learning_rate, stage_of
from learner.train import make_optimizer, prepare, train, train_epoch

TIMING = {"train_seconds", "images_per_s"}


def _snapshot(net, modules):
    return {f"{m}.{k}": v.detach().clone() for m in modules for k, v in getattr(net, m).state_dict().items()}


def _changed(before, net):
    now = {k: v for k, v in net.state_dict().items() if k in before}
    return {k for k in before if not torch.equal(before[k], now[k])}


def _tiny(**kw):
    base = dict(agents=2, window=4, horizon=4, rollouts=2, batch_size=16, hidden=16, message=4, conv1=4, conv2=4,
                epochs_walk=1, epochs_policy=2, eval_batch=64, progress=False, layout="inner-random")
    base.update(kw)
    return TrainConfig(**base)


def test_stage_of():
    cfg = _tiny(epochs_walk=2, epochs_policy=3)
    assert [stage_of(cfg, e) for e in range(cfg.epochs)] == [1, 1, 2, 2, 2]


def test_stage_two_changes_only_the_decision_lstm_and_policy(make_images, tmp_path):
    cfg = _tiny(out=str(tmp_path))
    run = prepare(cfg, make_images(40, seed=1), make_images(8, seed=2))
    opt = make_optimizer(run.net, 2, cfg)
    for name in PERCEPTION_MODULES + DECISION_MODULES:
        wanted = name in DECISION_MODULES
        assert all(p.requires_grad == wanted for p in getattr(run.net, name).parameters()), name
    frozen = _snapshot(run.net, PERCEPTION_MODULES)
    trained = _snapshot(run.net, DECISION_MODULES)
    for epoch in (1, 2):
        assert stage_of(cfg, epoch) == 2
        row = train_epoch(run, opt, epoch, progress=False)
        assert row["train_loss"] == row["train_loss"]  # not nan
    assert not _changed(frozen, run.net), "stage 2 moved perception/communication/prediction"
    assert _changed(trained, run.net) == set(trained), "stage 2 left some decision parameter untouched"


def test_stage_one_leaves_the_decision_modules_alone(make_images, tmp_path):
    cfg = _tiny(out=str(tmp_path))
    run = prepare(cfg, make_images(40, seed=1), make_images(8, seed=2))
    opt = make_optimizer(run.net, 1, cfg)
    decision = _snapshot(run.net, DECISION_MODULES)
    perception = _snapshot(run.net, PERCEPTION_MODULES)
    train_epoch(run, opt, 0, progress=False)
    assert not _changed(decision, run.net)
    assert _changed(perception, run.net) == set(perception)


def test_policy_trains_all_moves_every_module_in_stage_two(make_images, tmp_path):
    cfg = _tiny(out=str(tmp_path), policy_trains="all")
    run = prepare(cfg, make_images(40, seed=1), make_images(8, seed=2))
    opt = make_optimizer(run.net, 2, cfg)
    assert all(p.requires_grad for p in run.net.parameters())
    everything = _snapshot(run.net, PERCEPTION_MODULES + DECISION_MODULES)
    train_epoch(run, opt, 1, progress=False)
    assert _changed(everything, run.net) == set(everything)


def test_learning_rate_schedules_restart_at_each_stage():
    cfg = _tiny(epochs_walk=4, epochs_policy=2, lr=2e-3, lr_policy=1e-3)
    assert [learning_rate(cfg, e) for e in range(6)] == [2e-3] * 4 + [1e-3] * 2
    cfg.lr_schedule = "cosine"
    rates = [learning_rate(cfg, e) for e in range(6)]
    assert rates[0] == 2e-3 and rates[4] == 1e-3  # each stage starts at its own rate
    assert rates[0] > rates[1] > rates[2] > rates[3] > 0 and rates[4] > rates[5] > 0
    assert rates[2] == pytest.approx(1e-3) and rates[5] == pytest.approx(0.5e-3)  # half-way down the cosine


def test_cosine_schedule_reaches_the_optimizer_metrics_and_resume(make_images, tmp_path):
    """The rate of each epoch is the one Adam used (the checkpoint's param group) and the metrics row's;
    a resumed run sets it again rather than keeping the checkpoint's."""
    cfg = _tiny(out=str(tmp_path), lr_schedule="cosine", epochs_walk=3, epochs_policy=1, lr=4e-3)
    images, tests = make_images(40, seed=1), make_images(8, seed=2)
    train(cfg, run=prepare(cfg, images, tests), plot=False)
    rows = _rows(tmp_path)
    assert [r["lr"] for r in rows] == [learning_rate(cfg, e) for e in range(4)]
    for e in range(1, 5):
        saved = torch.load(tmp_path / f"epoch{e:03d}.pt", map_location="cpu", weights_only=True)
        assert saved["optimizer"]["param_groups"][0]["lr"] == rows[e - 1]["lr"]
    more = _tiny(out=str(tmp_path), lr_schedule="cosine", epochs_walk=3, epochs_policy=2, lr=4e-3)
    train(more, resume=True, run=prepare(more, images, tests), plot=False)
    last = torch.load(tmp_path / "last.pt", map_location="cpu", weights_only=True)
    assert last["optimizer"]["param_groups"][0]["lr"] == learning_rate(more, 4) == _rows(tmp_path)[-1]["lr"]


# ---------------------------------------------------------------------------------------------- resume


def _rows(out):
    return [json.loads(line) for line in (Path(out) / "metrics.jsonl").read_text().splitlines() if line.strip()]


def _resume_cfg(out, walk, policy):
    return TrainConfig(agents=2, window=4, horizon=5, rollouts=2, batch_size=64, hidden=16, message=4, conv1=4, conv2=4,
                       train_subset=256, test_subset=200, epochs_walk=walk, epochs_policy=policy, progress=False, out=str(out))


def test_resume_continues_exactly_like_an_uninterrupted_run(mnist_train, mnist_test, tmp_path):
    """Straight: 2 walk + 2 policy epochs. Interrupted after epochs 1, 2 and 3, so the resumes restore a
    stage-1 optimizer, cross the stage boundary, and restore a stage-2 optimizer."""
    straight, pieces = tmp_path / "straight", tmp_path / "pieces"
    cfg = _resume_cfg(straight, 2, 2)
    train(cfg, run=prepare(cfg, mnist_train, mnist_test))
    for walk, policy, resume in ((1, 0, False), (2, 0, True), (2, 1, True), (2, 2, True)):
        cfg = _resume_cfg(pieces, walk, policy)
        path = train(cfg, resume=resume, run=prepare(cfg, mnist_train, mnist_test))
        assert path == pieces / "last.pt"
        assert [r["epoch"] for r in _rows(pieces)] == list(range(1, walk + policy + 1))

    a = torch.load(straight / "last.pt", map_location="cpu", weights_only=True)
    b = torch.load(pieces / "last.pt", map_location="cpu", weights_only=True)
    assert a["epoch"] == b["epoch"] == 4 and a["stage"] == b["stage"] == 2
    assert a["model"].keys() == b["model"].keys()
    differ = [k for k in a["model"] if not torch.equal(a["model"][k], b["model"][k])]
    assert not differ, f"resumed weights differ: {differ}"
    for sa, sb in zip(a["optimizer"]["state"].values(), b["optimizer"]["state"].values()):
        assert all(torch.equal(sa[k], sb[k]) for k in sa)

    rows_a, rows_b = _rows(straight), _rows(pieces)
    assert [r["stage"] for r in rows_a] == [1, 1, 2, 2]
    strip = lambda rows: [{k: v for k, v in r.items() if k not in TIMING} for r in rows]  # noqa: E731
    assert strip(rows_a) == strip(rows_b)
    # stage 1 really trained and was evaluated with every policy
    assert {"test_greedy", "test_sample", "test_uniform", "train_loss"} <= set(rows_a[0])

    for out in (straight, pieces):
        files = sorted(p.name for p in out.glob("*.pt"))
        assert files == ["epoch001.pt", "epoch002.pt", "epoch003.pt", "epoch004.pt", "last.pt"]
        for name in files:
            data = torch.load(out / name, map_location="cpu", weights_only=True)
            assert data["format"] == checkpoint.FORMAT and data["epoch"] == (int(name[5:8]) if name != "last.pt" else 4)
        assert (out / "accuracy.png").read_bytes()[:8] == b"\x89PNG\r\n\x1a\n"
    net, data = checkpoint.load_model(pieces / "last.pt")
    assert not net.training and all(torch.equal(v, a["model"][k]) for k, v in net.state_dict().items())


def test_resume_without_a_checkpoint_is_a_checkpoint_error(tmp_path):
    with pytest.raises(checkpoint.CheckpointError, match="no such checkpoint"):
        train(_resume_cfg(tmp_path / "empty", 1, 0), resume=True)


# ---------------------------------------------------------------------------------------------- learning


@pytest.mark.slow
def test_short_mnist_training_beats_chance_by_far(mnist_train, mnist_test, tmp_path):
    """Stage 1 only (random walks), N=2, f=4, T=7, on 3000 training images: > 50% test accuracy."""
    cfg = TrainConfig(agents=2, window=4, horizon=7, rollouts=2, batch_size=32, lr=3e-3, reward="ce",
                      train_subset=3000, test_subset=1000, epochs_walk=8, epochs_policy=0, progress=False, out=str(tmp_path))
    start = time.perf_counter()
    run = prepare(cfg, mnist_train, mnist_test)
    opt = make_optimizer(run.net, 1, cfg)
    for epoch in range(cfg.epochs):
        train_epoch(run, opt, epoch, progress=False)
    ev = evaluate(run.net, run.test_set.images, run.test_set.labels, run.mix, cfg.world_config(), cfg.agents, "uniform")
    seconds = time.perf_counter() - start
    print(f"short MNIST training: {cfg.epochs} epochs in {seconds:.1f} s, random-walk test accuracy {100 * ev.accuracy:.1f}%")
    assert len(run.test_set) == 1000 and len(run.train_set) == 3000
    assert ev.accuracy > 0.5


# ------------------------------------------------------------------- --horizon-min, --agents-min


def _record_rollouts(monkeypatch):
    """Wrap learner.train.rollout to record each batch's (T, N, mix) as the trainer passes them."""
    import learner.train as train_module

    seen, real = [], train_module.rollout

    def spy(net, images, poses0, mix, cfg, *args, **kwargs):
        seen.append((cfg.horizon, poses0.shape[2], mix.clone()))
        return real(net, images, poses0, mix, cfg, *args, **kwargs)

    monkeypatch.setattr(train_module, "rollout", spy)
    return seen


def test_random_horizon_and_team_size_per_batch(make_images, tmp_path, monkeypatch):
    """Each batch draws T from [horizon_min, horizon] and N from [agents_min, agents], with the
    graph's mix matrix for that N; a seeded epoch draws the same sequence again."""
    cfg = _tiny(out=str(tmp_path), agents=4, agents_min=1, horizon=6, horizon_min=2, batch_size=4, graph="ring")
    run = prepare(cfg, make_images(96, seed=1), make_images(8, seed=2))
    seen = _record_rollouts(monkeypatch)
    train_epoch(run, make_optimizer(run.net, 1, cfg), 0, progress=False)
    horizons, teams = {t for t, _, _ in seen}, {n for _, n, _ in seen}
    assert len(seen) == 24 and horizons <= set(range(2, 7)) and teams <= {1, 2, 3, 4}
    assert len(horizons) >= 4 and len(teams) == 4  # 24 draws cover the ranges
    ring = {n: load_graph("ring", n, need_strong=n > 1).mix_matrix() for n in teams}
    for _, n, mix in seen:
        assert torch.equal(mix, ring[n])
    first = [(t, n) for t, n, _ in seen]
    seen.clear()
    train_epoch(run, make_optimizer(run.net, 1, cfg), 0, progress=False)
    assert [(t, n) for t, n, _ in seen] == first


def test_fixed_horizon_and_team_draw_nothing(make_images, tmp_path, monkeypatch):
    """horizon_min = agents_min = 0 (the default) leaves T, N and the random streams as they were."""
    cfg = _tiny(out=str(tmp_path))
    fixed = _tiny(out=str(tmp_path), horizon_min=cfg.horizon, agents_min=cfg.agents)  # a range of one value
    rows = []
    for c in (cfg, fixed):
        run = prepare(c, make_images(40, seed=1), make_images(8, seed=2))
        seen = _record_rollouts(monkeypatch)
        rows.append(train_epoch(run, make_optimizer(run.net, 1, c), 0, progress=False)["train_loss"])
        assert {(t, n) for t, n, _ in seen} == {(c.horizon, c.agents)}
        monkeypatch.undo()
    assert rows[0] == rows[1]


def test_bad_ranges_and_graph_files_are_refused(tmp_path):
    with pytest.raises(ValueError, match="--horizon-min 9: must be 0"):
        _tiny(horizon_min=9)
    with pytest.raises(ValueError, match="--agents-min 3"):
        _tiny(agents_min=3)
    graph = tmp_path / "pair.txt"
    graph.write_text("0 1\n1 0\n")
    with pytest.raises(ValueError, match="--agents-min needs a built-in graph"):
        prepare(_tiny(graph=str(graph), agents_min=1), None, None)


def test_resize_and_grayscale_reach_the_trainer_and_eval(tmp_path):
    """--resize/--grayscale shape the data the trainer builds its network for, and `maic eval`
    reloads the test set the same way from the checkpoint's config."""
    import numpy as np

    from deploy.cli import main

    rng = np.random.default_rng(0)
    path = tmp_path / "rgb.npz"
    np.savez(path, images=rng.integers(0, 256, (40, 9, 9, 3), dtype=np.uint8), labels=np.arange(40) % 2)
    cfg = TrainConfig(dataset=f"npz:{path}", resize=6, grayscale=True, window=2, horizon=2, rollouts=1, epochs_walk=1,
                      epochs_policy=0, batch_size=8, threads=1, progress=False, out=str(tmp_path / "run"))
    run = prepare(cfg)
    assert run.train_set.images.shape[1:] == (1, 6, 6)
    assert (run.net.cfg.channels, run.net.cfg.image_height, run.net.cfg.image_width) == (1, 6, 6)
    last = train(cfg, run=run, plot=False)
    assert main(["eval", str(last), "--policies", "greedy"]) == 0
