"""`maic show --gif`: one frame per step, at the figure's size, and the frames differ (the windows move)."""
from __future__ import annotations

import torch
from PIL import Image, ImageChops

from agents.config import ModelConfig, WorldConfig
from agents.net import AgentNet
from deploy.animate import animate, scores_per_step
from learner.evaluate import eval_setup
from learner.rollout import rollout


def test_gif_has_one_frame_per_step_at_the_figures_size(tmp_path, make_images):
    torch.manual_seed(0)
    cfg = WorldConfig(window=4, horizon=5)
    net = AgentNet(ModelConfig(window=4, image_height=12, image_width=12, hidden=12, message=5, classes=4, conv1=4,
                               conv2=4)).eval()
    data = make_images(3, height=12, width=12, classes=4)
    [path] = animate(net, data.images, data.labels, torch.full((2, 2), 0.5), cfg, 2, tmp_path / "a.gif", fps=4)
    im = Image.open(path)
    assert im.n_frames == cfg.horizon
    assert im.size == (round(1.9 * 3 * 80), round(5.6 * 80))  # figsize × dpi of deploy/animate.py
    frames = []
    for k in range(im.n_frames):
        im.seek(k)
        frames.append(im.convert("RGB"))
    assert all(ImageChops.difference(a, b).getbbox() is not None for a, b in zip(frames, frames[1:]))


def test_several_files_come_from_one_run_of_the_episodes(tmp_path, make_images, monkeypatch):
    import deploy.animate as animation

    runs = []
    real = animation.episodes
    monkeypatch.setattr(animation, "episodes", lambda *a, **k: runs.append(1) or real(*a, **k))
    torch.manual_seed(0)
    net = AgentNet(ModelConfig(window=4, image_height=12, image_width=12, hidden=12, message=5, classes=4, conv1=4,
                               conv2=4)).eval()
    data = make_images(2, height=12, width=12, classes=4)
    paths = animate(net, data.images, data.labels, torch.full((2, 2), 0.5), WorldConfig(window=4, horizon=3), 2,
                    [tmp_path / "a.gif", tmp_path / "b" / "b.gif"], fps=4)
    assert paths == [tmp_path / "a.gif", tmp_path / "b" / "b.gif"] and len(runs) == 1
    assert paths[0].read_bytes() == paths[1].read_bytes()


def test_the_last_steps_scores_are_the_rollouts_prediction(make_images):
    torch.manual_seed(1)
    cfg = WorldConfig(window=4, horizon=4)
    net = AgentNet(ModelConfig(window=4, image_height=12, image_width=12, hidden=12, message=5, classes=4, conv1=4,
                               conv2=4)).eval()
    images = make_images(2, height=12, width=12, classes=4).images
    mix = torch.full((2, 2), 0.5)
    poses0, gen = eval_setup(cfg, images, 2, 0)
    out = rollout(net, images, poses0[:, None], mix, cfg, "greedy", generator=gen)
    scores = scores_per_step(net, images, poses0, mix, cfg, out.actions, True)
    assert scores.shape == (4, 2, 2, 4)
    assert torch.allclose(scores[-1], torch.softmax(out.q[:, 0], -1), atol=1e-6)
