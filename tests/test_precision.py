"""--precision bfloat16 (agents/precision.py): the random walks' large products in bfloat16, everything else as in
float32 — the small layers and the mixing exactly, the update close to float32's, stage 2 untouched."""
from __future__ import annotations

import pytest
import torch

from agents import precision, world
from agents import step as agent_step
from agents.config import ModelConfig, WorldConfig
from agents.graph import load_graph
from agents.net import AgentNet
from agents.swarm_config import ConfigError
from learner.config import TrainConfig
from learner.rollout import rollout, uniform_actions
from learner.train import make_optimizer, prepare, train, train_epoch

H = W = 12
MODEL = ModelConfig(window=4, channels=1, image_height=H, image_width=W, hidden=16, message=4, classes=4, conv1=4, conv2=4)


def _bf16():
    return precision.products("bfloat16", "cpu")


def _grads(net: AgentNet, loss: torch.Tensor) -> dict[str, torch.Tensor]:
    net.zero_grad(set_to_none=True)
    loss.backward()
    return {name: p.grad.clone() for name, p in net.named_parameters() if p.grad is not None}


def test_small_layers_and_the_mixing_stay_float32_exactly():
    torch.manual_seed(0)
    net = AgentNet(MODEL)
    h = torch.randn(10, 16)
    inbox = torch.randn(5, 2, 4)
    mix = load_graph("complete", 2).mix_matrix()
    pose = torch.rand(10, 2)
    plain = (net.message(h), net.policy(h), net.predict(h), net.pose(pose), agent_step.mix_messages(net, inbox, mix))
    with _bf16():
        mixed = (net.message(h), net.policy(h), net.predict(h), net.pose(pose), agent_step.mix_messages(net, inbox, mix))
        big = net.features[5](torch.randn(3, 4 * 16))  # the feature FC: a product that does run in bfloat16
    for a, b in zip(plain, mixed):
        assert b.dtype == torch.float32 and torch.equal(a, b)
    assert big.dtype == torch.bfloat16


def test_perceived_rows_are_padded_to_a_bucket_and_cut_back():
    torch.manual_seed(0)
    net = AgentNet(MODEL)
    obs, pose = torch.rand(70, 1, 4, 4), torch.rand(70, 2)
    assert precision.padding(70, torch.device("cpu")) == 0  # outside autocast: nothing changes
    exact = agent_step.perceive(net, obs, pose, decide=False)
    seen = []
    handle = net.features[0].register_forward_pre_hook(lambda mod, args: seen.append(args[0].shape[0]))
    with _bf16():
        assert precision.padding(70, torch.device("cpu")) == 58
        mixed = agent_step.perceive(net, obs, pose, decide=False)
    handle.remove()
    assert seen == [128] and mixed.shape == exact.shape
    assert torch.allclose(mixed.float(), exact, atol=0.05, rtol=0.05) and not torch.equal(mixed.float(), exact)


def _walk(net: AgentNet, compile: bool = False):
    g = torch.Generator().manual_seed(1)
    B, R, N, T = 4, 2, 2, 4
    images = torch.rand(B, 1, H, W, generator=g)
    poses0 = world.initial_poses("inner", B * R, N, H, W, MODEL.window, g).view(B, R, N, 2)
    actions = uniform_actions(T, B, R, N, MODEL.actions, g, "cpu")
    out = rollout(net, images, poses0, load_graph("complete", N).mix_matrix(), WorldConfig(window=4, horizon=T), "uniform",
                  actions=actions, compile=compile)
    return out.q_bar.square().sum()


def test_a_bfloat16_random_walk_update_is_close_to_float32s():
    """The gradient of the same walks: every parameter's within a few bfloat16 roundings, the whole ≥ 0.999 aligned."""
    torch.manual_seed(0)
    net = AgentNet(MODEL)
    exact = _grads(net, _walk(net))
    with _bf16():
        loss = _walk(net)
    assert loss.dtype == torch.float32
    mixed = _grads(net, loss)
    assert mixed.keys() == exact.keys() and exact
    a = torch.cat([g.flatten() for g in exact.values()])
    b = torch.cat([mixed[k].flatten() for k in exact])
    assert torch.nn.functional.cosine_similarity(a, b, dim=0) > 0.999
    assert not torch.equal(a, b)  # the products did run in bfloat16
    for name, g in exact.items():
        assert (mixed[name] - g).norm() <= 0.05 * g.norm() + 1e-6, name


@pytest.mark.slow
def test_compiled_bfloat16_walk_matches_eager_bfloat16():
    torch.manual_seed(0)
    net = AgentNet(MODEL)
    with _bf16():
        eager_loss = _walk(net)
    eager = _grads(net, eager_loss)
    with _bf16():
        compiled_loss = _walk(net, compile=True)
    compiled = _grads(net, compiled_loss)
    assert torch.allclose(eager_loss, compiled_loss, rtol=1e-2)
    for name, g in eager.items():
        assert (compiled[name] - g).norm() <= 0.02 * g.norm() + 1e-6, name


def _tiny(tmp_path, **kw) -> TrainConfig:
    base = dict(agents=2, window=4, horizon=4, rollouts=2, batch_size=16, hidden=16, message=4, conv1=4, conv2=4,
                epochs_walk=1, epochs_policy=1, eval_batch=64, progress=False, out=str(tmp_path))
    return TrainConfig(**{**base, **kw})


@pytest.mark.parametrize("stage", [1, 2])
def test_the_trainer_uses_bfloat16_in_stage_one_only(make_images, tmp_path, stage):
    """Stage 1 under --precision bfloat16 trains close to float32 but not alike; stage 2 is float32's, bit for bit."""
    rows, weights = [], []
    for chosen in ("float32", "bfloat16"):
        cfg = _tiny(tmp_path / chosen, precision=chosen)
        run = prepare(cfg, make_images(48, seed=1), make_images(8, seed=2))
        train_epoch(run, make_optimizer(run.net, stage, cfg), stage - 1, progress=False)
        rows.append(train_epoch(run, make_optimizer(run.net, stage, cfg), stage - 1, progress=False)["train_loss"])
        weights.append(torch.cat([p.detach().flatten() for p in run.net.parameters()]))
    if stage == 2:
        assert rows[0] == rows[1] and torch.equal(weights[0], weights[1])
    else:
        assert rows[0] != rows[1] and abs(rows[0] - rows[1]) < 0.05 * abs(rows[0])
        assert not torch.equal(weights[0], weights[1]) and torch.allclose(weights[0], weights[1], atol=1e-2)


def test_an_unknown_precision_is_refused():
    with pytest.raises(ConfigError, match="--precision float16"):
        TrainConfig(precision="float16").validate()
    with pytest.raises(ValueError, match="float16"):
        precision.products("float16", "cpu")


def test_training_says_so_where_the_device_has_no_bfloat16_products(make_images, tmp_path, monkeypatch, capsys):
    import learner.train as train_module

    assert isinstance(precision.native("cpu"), bool)
    for has, chosen in ((True, "bfloat16"), (False, "float32"), (False, "bfloat16")):
        monkeypatch.setattr(train_module, "native", lambda device, has=has: has)
        cfg = _tiny(tmp_path / f"{has}{chosen}", precision=chosen, epochs_policy=0)
        train(cfg, run=prepare(cfg, make_images(16, seed=1), make_images(8, seed=2)), plot=False)
        said = "no bfloat16 products in hardware" in capsys.readouterr().err
        assert said == (not has and chosen == "bfloat16")


def test_a_resume_takes_the_precision_given_now_as_compile():
    from learner.config import resumed

    saved = {"config": TrainConfig(precision="bfloat16", compile=True, seed=7).to_dict()}
    now = resumed(TrainConfig(precision="float32", seed=1), saved)
    assert now.precision == "float32" and not now.compile and now.seed == 7  # speed settings now's, the run's identity saved
