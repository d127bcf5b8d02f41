"""One schedule, three drivers: the vectorized trainer, the world process of a swarm and the CNN
baseline visit the same images in the same batches, with the same initial poses, stages and policies."""
from __future__ import annotations

from collections import namedtuple

import torch

from learner import schedule
from learner.config import TrainConfig
from learner.world_node import WorldNode


def _cfg(tmp_path, **kw) -> TrainConfig:
    base = dict(agents=2, window=4, horizon=3, rollouts=2, rollouts_policy=3, epochs_walk=1, epochs_policy=1, batch_size=16,
                layout="inner-random", seed=5, train_subset=40, test_subset=8, threads=1, progress=False, out=str(tmp_path))
    return TrainConfig(**{**base, **kw})


def trainer_batches(cfg, images, monkeypatch) -> list[tuple]:
    """What learner.train.train_epoch hands to the rollout, per batch and epoch."""
    import learner.train as train

    seen = []
    real = train.rollout

    def spy(net, imgs, poses0, mix, wcfg, policy, **kw):
        seen.append((imgs.clone(), poses0.clone(), policy))
        return real(net, imgs, poses0, mix, wcfg, policy, **kw)

    monkeypatch.setattr(train, "rollout", spy)
    run = train.prepare(cfg, images, images)
    for epoch in range(cfg.epochs):
        opt = train.make_optimizer(run.net, schedule.stage_of(cfg, epoch), cfg)
        train.train_epoch(run, opt, epoch, progress=False)
    return seen


def world_batches(cfg, images, tmp_path) -> list[tuple]:
    """What the world's training loop (learner/world_train.py) publishes, per slot: the bus replaced by a recorder
    and the learner by one that applies every slot at once."""
    from learner.journal import Journal
    from learner.world_train import Trainer

    node = WorldNode(cfg.agents, images.classes, cfg.world_config(), _swarm())
    seen = []
    Result = namedtuple("Result", "batch classes")

    def run_batch(spec):
        seen.append((spec.images.clone(), spec.poses0.clone(), spec.policy, spec.stage))
        res = Result(len(seen), torch.zeros(spec.poses0.shape[0] * spec.poses0.shape[1], dtype=torch.long))
        node.on_trained(spec, res)
        node.version = spec.slot + 1  # applied
        return res

    node.run_batch = run_batch
    node.version = 0  # a fresh learner
    node.sync_learner = lambda: {"version": node.version, "note": ""}
    node.evaluate = lambda *a, **k: (0.0, None)
    trainer = Trainer(node, cfg, images, images, torch.zeros(0), Journal.create(tmp_path / "world", {"test": 1}),
                      tmp_path / "world")
    trainer._catch_up = lambda everything=False, overlap=False: trainer.pending.clear()
    trainer.run()
    return seen


def _swarm():
    from agents.swarm_config import SwarmConfig

    return SwarmConfig(run="schedule-test")


def test_trainer_and_world_process_run_the_same_batches(tmp_path, monkeypatch, make_images):
    images = make_images(40, height=12, width=12)
    cfg = _cfg(tmp_path)
    trainer = trainer_batches(cfg, images, monkeypatch)
    world = world_batches(cfg, images, tmp_path)
    assert len(trainer) == len(world) == 2 * 3  # 40 images in batches of 16, two epochs
    for (t_img, t_p0, t_pol), (w_img, w_p0, w_pol, w_stage) in zip(trainer, world):
        assert torch.equal(t_img, w_img) and torch.equal(t_p0, w_p0) and t_pol == w_pol
    assert [w[2] for w in world] == ["uniform"] * 3 + ["sample"] * 3
    assert [w[1].shape[1] for w in world] == [2] * 3 + [3] * 3  # rollouts per stage
    assert not torch.equal(world[0][1], world[3][1][:, :2])  # each epoch draws its own poses


def test_cnn_baseline_visits_the_schedules_order(tmp_path, monkeypatch, make_images):
    """The CNN baseline's batches are the schedule's image order, and its masks come from the epoch's generator."""
    from deploy.experiments import cnn, masks

    images = make_images(40, height=12, width=12)
    cfg = _cfg(tmp_path, layout="inner")
    batches = [b.image_ids for e in range(2) for b in schedule.epoch_batches(cfg, e, len(images), 12, 12)]
    gens = []
    real_masks = masks.train_masks

    def train_masks(wcfg, agents, ims, gen):
        gens.append(gen.initial_seed())
        return real_masks(wcfg, agents, ims, gen)

    monkeypatch.setattr(masks, "train_masks", train_masks)
    order_calls = []
    real_order = schedule.epoch_order

    def epoch_order(c, epoch, count):
        out = real_order(c, epoch, count)
        order_calls.append(out)
        return out

    monkeypatch.setattr(schedule, "epoch_order", epoch_order)
    cnn.fit(images, images, cfg, epochs=2)
    flat = torch.cat(order_calls)
    assert torch.equal(flat, torch.cat(batches))  # same images, same order, as the trainer's batches
    assert gens == [schedule.epoch_seed(cfg.seed, e) for e in range(2)]
