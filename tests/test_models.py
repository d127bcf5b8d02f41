"""learner/models.py: shipped models by name, paths otherwise, and the shipped checkpoint itself."""
from __future__ import annotations

import os

import pytest
import torch

from learner import models
from learner.checkpoint import CheckpointError, load_model
from learner.models import ModelNotFound, is_name, resolve_model, shipped_models


@pytest.fixture
def shelf(tmp_path, monkeypatch):
    """A fake models/ folder in place of the repository's, and a working directory of our own."""
    shelf = tmp_path / "models"
    shelf.mkdir()
    (shelf / "tiny.pt").write_bytes(b"x")
    (shelf / "notes.md").write_text("not a model")
    monkeypatch.setattr(models, "REPO_MODELS", shelf)
    monkeypatch.setattr(models, "INSTALLED", tmp_path / "nowhere")  # no installed share/ folder
    work = tmp_path / "work"
    work.mkdir()
    monkeypatch.chdir(work)
    return shelf


def test_is_name():
    assert is_name("mnist-f4t7")
    assert not is_name("mnist-f4t7.pt") and not is_name("runs/f4/last.pt") and not is_name(f"a{os.sep}b")
    assert not is_name("")


def test_name_resolves_to_the_shipped_file(shelf):
    assert shipped_models() == {"tiny": shelf / "tiny.pt"}
    assert resolve_model("tiny") == shelf / "tiny.pt"


def test_paths_are_paths(shelf, tmp_path):
    own = tmp_path / "own.pt"
    own.write_bytes(b"y")
    assert resolve_model(str(own)) == own
    assert resolve_model(own) == own  # a PathLike too
    (shelf.parent / "work" / "tiny.pt").write_bytes(b"z")
    assert resolve_model("tiny.pt").resolve() == shelf.parent / "work" / "tiny.pt"  # with .pt it is a path, not the name
    (shelf.parent / "work" / "local").write_bytes(b"w")
    assert resolve_model("local").resolve() == shelf.parent / "work" / "local"  # no shipped "local": the file


def test_unknown_spec_lists_the_shipped_names(shelf):
    with pytest.raises(ModelNotFound) as exc:
        resolve_model("mnist-f9t9")
    msg = str(exc.value)
    assert isinstance(exc.value, CheckpointError) and "\n" not in msg
    assert "mnist-f9t9" in msg and "shipped models: tiny" in msg
    with pytest.raises(ModelNotFound, match="no such checkpoint"):
        resolve_model("runs/missing/last.pt")


def test_installed_share_folder(tmp_path, monkeypatch):
    """A wheel's data files (<prefix>/share/maic/models) are found when there is no checkout."""
    monkeypatch.setattr(models, "REPO_MODELS", tmp_path / "no-checkout")
    prefix = tmp_path / "prefix"
    (prefix / "share" / "maic" / "models").mkdir(parents=True)
    (prefix / "share" / "maic" / "models" / "wheel-model.pt").write_bytes(b"x")
    monkeypatch.setattr(models.sys, "prefix", str(prefix))
    assert resolve_model("wheel-model") == prefix / "share" / "maic" / "models" / "wheel-model.pt"


# (name, (N, f, T), the bound on the fixture's first 2,000 test images): the model card's figures
# (models/README.md) are on all 10,000, which are a little easier or harder, so the bounds are lower
SHIPPED = [("mnist-f4t7", (2, 4, 7), 0.93), ("mnist-f8t9n3", (3, 8, 9), 0.985)]


@pytest.mark.parametrize("name,task,bound", SHIPPED)
def test_shipped_checkpoint_loads_and_classifies(name, task, bound, mnist_test):
    """Each shipped model loads by name with load_model and classifies MNIST as its card says."""
    from agents.graph import load_graph
    from learner.config import TrainConfig
    from learner.evaluate import evaluate

    path = resolve_model(name)
    assert path == models.REPO_MODELS / f"{name}.pt"
    net, data = load_model(path)
    assert set(data) >= {"format", "version", "config", "model_config", "model"}
    assert "optimizer" not in data  # stripped: the shipped file is for inference
    cfg = TrainConfig.from_dict(data["config"])
    assert (cfg.agents, cfg.window, cfg.horizon) == task
    assert path.stat().st_size < 1_000_000
    torch.manual_seed(0)
    mix = load_graph(cfg.graph, cfg.agents).mix_matrix()
    result = evaluate(net, mnist_test.images, mnist_test.labels, mix, cfg.world_config(), cfg.agents)
    assert result.accuracy >= bound, result.accuracy
