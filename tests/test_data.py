"""agents/data.py: your own images (imagefolder:PATH, npz:PATH), resize, grayscale, the seeded split."""
from __future__ import annotations

import subprocess
import sys

import numpy as np
import pytest
import torch
from PIL import Image

from agents.data import DataError, ImageSet, load_configured, load_dataset, split_indices


def _png(path, array, mode=None):
    path.parent.mkdir(parents=True, exist_ok=True)
    Image.fromarray(array, mode).save(path)


def _grey_folder(root, classes=("cat", "dog", "emu"), per_class=5, size=(8, 6), seed=0):
    """root/<class>/<i>.png grey images; returns {path: (array, class index)}."""
    rng = np.random.default_rng(seed)
    made = {}
    for c, name in enumerate(classes):
        for i in range(per_class):
            a = rng.integers(0, 256, size, dtype=np.uint8)
            p = root / name / f"{i}.png"
            _png(p, a)
            made[p] = (a, c)
    return made


def _one_line(exc: pytest.ExceptionInfo) -> str:
    msg = str(exc.value)
    assert "\n" not in msg and msg
    return msg


# ---- imagefolder ---------------------------------------------------------------------------------

def test_imagefolder_with_train_and_test_folders(tmp_path):
    train = _grey_folder(tmp_path / "train", per_class=3, seed=1)
    test = _grey_folder(tmp_path / "test", per_class=2, seed=2)
    spec = f"imagefolder:{tmp_path}"
    for split, made in ((True, train), (False, test)):
        ds = load_dataset(spec, split)
        assert isinstance(ds, ImageSet) and ds.name == spec
        assert ds.images.shape == (len(made), 1, 8, 6) and ds.images.dtype == torch.float32
        assert ds.classes == 3 and ds.class_names == ("cat", "dog", "emu")  # sorted folder names
        # files in (class, name) order: pixels /255 and the folder's class index
        for k, (p, (a, c)) in enumerate(sorted(made.items(), key=lambda kv: (kv[1][1], kv[0].name))):
            torch.testing.assert_close(ds.images[k, 0], torch.from_numpy(a).float() / 255)
            assert ds.labels[k] == c


def test_imagefolder_seeded_split_is_disjoint_stratified_and_repeatable(tmp_path):
    _grey_folder(tmp_path, per_class=10)
    spec = f"imagefolder:{tmp_path}"
    train, test = load_dataset(spec, True), load_dataset(spec, False)
    assert len(train) == 24 and len(test) == 6  # 20% of each class's 10 images
    assert torch.bincount(test.labels).tolist() == [2, 2, 2]
    # disjoint: no test image is also a training image, and together they are the whole folder
    flat_train = {tuple(x.flatten().tolist()) for x in train.images}
    flat_test = {tuple(x.flatten().tolist()) for x in test.images}
    assert not flat_train & flat_test and len(flat_train | flat_test) == 30
    again = load_dataset(spec, False)
    assert torch.equal(again.images, test.images)
    other = load_dataset(spec, False, split_seed=1)
    assert not torch.equal(other.images, test.images)
    assert len(load_dataset(spec, False, test_fraction=0.5)) == 15


def test_split_indices_keeps_one_of_each_small_class():
    labels = torch.tensor([0, 0, 1, 1, 1, 2])
    test = split_indices(labels, False, 0, 0.2)
    train = split_indices(labels, True, 0, 0.2)
    assert sorted(labels[test].tolist()) == [0, 1]  # a class of 1 image stays in training
    assert sorted(torch.cat([train, test]).tolist()) == list(range(6))


def test_imagefolder_rgb_grayscale_and_mixed_modes(tmp_path):
    rng = np.random.default_rng(0)
    rgb = rng.integers(0, 256, (5, 7, 3), dtype=np.uint8)
    _png(tmp_path / "a" / "0.png", rgb)
    _png(tmp_path / "a" / "1.png", rng.integers(0, 256, (5, 7), dtype=np.uint8))  # grey among RGB
    _png(tmp_path / "b" / "0.png", np.dstack([rgb, np.full((5, 7), 128, np.uint8)]), "RGBA")
    _png(tmp_path / "b" / "1.png", rgb)
    spec = f"imagefolder:{tmp_path}"
    ds = load_dataset(spec, True, test_fraction=0.4)
    assert ds.images.shape[1:] == (3, 5, 7)  # one channel count for the folder: RGB, alpha dropped
    grey = load_dataset(spec, True, grayscale=True, test_fraction=0.4)
    assert grey.images.shape[1:] == (1, 5, 7)
    both = torch.cat([load_dataset(spec, s, grayscale=True, test_fraction=0.4).images for s in (True, False)])
    expected = torch.from_numpy(np.asarray(Image.fromarray(rgb).convert("L"), np.float32) / 255)
    assert any(torch.allclose(x[0], expected) for x in both)


def test_imagefolder_mixed_sizes_need_resize(tmp_path):
    _png(tmp_path / "train" / "a" / "0.png", np.zeros((28, 28), np.uint8))
    _png(tmp_path / "train" / "b" / "0.png", np.full((40, 32), 255, np.uint8))
    _png(tmp_path / "test" / "a" / "0.png", np.full((28, 28), 200, np.uint8))
    _png(tmp_path / "test" / "b" / "0.png", np.full((28, 28), 100, np.uint8))
    spec = f"imagefolder:{tmp_path}"
    with pytest.raises(DataError) as exc:
        load_dataset(spec, True)
    assert "different sizes" in _one_line(exc) and "--resize" in _one_line(exc)
    ds = load_dataset(spec, True, resize=16)
    assert ds.images.shape == (2, 1, 16, 16)
    # a constant image stays that constant through the resize
    torch.testing.assert_close(ds.images[0], torch.zeros(1, 16, 16))
    torch.testing.assert_close(ds.images[1], torch.ones(1, 16, 16))
    test = load_dataset(spec, False, resize=16)
    torch.testing.assert_close(test.images[:, 0, 5, 5], torch.tensor([200.0, 100.0]) / 255)


def test_imagefolder_errors(tmp_path):
    with pytest.raises(DataError) as exc:
        load_dataset(f"imagefolder:{tmp_path}", True)
    assert "no class folders" in _one_line(exc)
    (tmp_path / "empty_class").mkdir()
    (tmp_path / "empty_class" / "notes.txt").write_text("not an image")
    with pytest.raises(DataError) as exc:
        load_dataset(f"imagefolder:{tmp_path}", True)
    assert "no images" in _one_line(exc)
    with pytest.raises(DataError) as exc:
        load_dataset(f"imagefolder:{tmp_path / 'nowhere'}", True)
    assert "no such folder" in _one_line(exc)
    (tmp_path / "empty_class" / "broken.png").write_bytes(b"not a png")
    with pytest.raises(DataError) as exc:
        load_dataset(f"imagefolder:{tmp_path}", True)
    assert "broken.png" in _one_line(exc)
    with pytest.raises(DataError) as exc:
        load_dataset("imagefolder:", True)
    assert "give a path" in _one_line(exc)
    with pytest.raises(DataError) as exc:
        load_dataset("pictures:/tmp", True)
    assert "unknown dataset" in _one_line(exc)


# ---- npz -----------------------------------------------------------------------------------------

def _npz(path, **arrays):
    np.savez(path, **arrays)
    return f"npz:{path}"


def test_npz_grey_uint8_and_split(tmp_path):
    rng = np.random.default_rng(0)
    images = rng.integers(0, 256, (50, 9, 11), dtype=np.uint8)
    labels = np.arange(50) % 5
    spec = _npz(tmp_path / "d.npz", images=images, labels=labels)
    train, test = load_dataset(spec, True), load_dataset(spec, False)
    assert train.images.shape == (40, 1, 9, 11) and test.images.shape == (10, 1, 9, 11)
    assert train.classes == test.classes == 5
    index = split_indices(torch.from_numpy(labels), False, 0, 0.2)
    torch.testing.assert_close(test.images[:, 0], torch.from_numpy(images[index.numpy()]).float() / 255)
    assert torch.equal(test.labels, torch.from_numpy(labels[index.numpy()]))


def test_npz_channels_last_floats_class_names_and_presplit(tmp_path):
    rng = np.random.default_rng(1)
    images = rng.random((6, 10, 12, 3)).astype(np.float32)  # (B, H, W, C) in [0, 1]
    spec = _npz(tmp_path / "c.npz", images=images, labels=np.array([0, 1, 2, 0, 1, 2]),
                classes=np.array(["r", "g", "b", "unused"]))
    ds = load_dataset(spec, True, test_fraction=0.3)
    assert ds.images.shape[1:] == (3, 10, 12) and ds.classes == 4 and ds.class_names == ("r", "g", "b", "unused")
    grey = load_dataset(spec, True, test_fraction=0.3, grayscale=True, resize=5)
    assert grey.images.shape[1:] == (1, 5, 5)

    spec = _npz(tmp_path / "p.npz", train_images=images[:4], train_labels=np.array([0, 1, 0, 1]),
                test_images=images[4:], test_labels=np.array([[1], [2]]))  # (B, 1) labels too
    train, test = load_dataset(spec, True), load_dataset(spec, False)
    torch.testing.assert_close(test.images, torch.from_numpy(images[4:]).permute(0, 3, 1, 2))
    assert test.labels.tolist() == [1, 2] and train.classes == test.classes == 3


@pytest.mark.parametrize(
    "arrays,message",
    [
        ({"images": np.zeros((4, 5, 5), np.uint8)}, "missing array 'labels'"),
        ({"pixels": np.zeros((4, 5, 5), np.uint8), "labels": np.zeros(4, int)}, "missing array 'images'"),
        ({"images": np.zeros((4, 5, 5), np.uint8), "labels": np.array([0, 1, -1, 0])}, "labels out of range"),
        ({"images": np.zeros((4, 5, 5), np.uint8), "labels": np.array([0, 1, 3, 0]), "classes": np.array(["a", "b", "c"])},
         "labels out of range"),
        ({"images": np.zeros((4, 5, 5), np.uint8), "labels": np.array([0.5, 1, 1, 0])}, "integer class indices"),
        ({"images": np.zeros((4, 5, 5), np.uint8), "labels": np.zeros(3, int)}, "one per image"),
        ({"images": np.full((4, 5, 5), 2.0), "labels": np.zeros(4, int)}, "[0, 1]"),
        ({"images": np.zeros((4, 5), np.uint8), "labels": np.zeros(4, int)}, "(B, H, W)"),
    ],
)
def test_npz_errors(tmp_path, arrays, message):
    spec = _npz(tmp_path / "bad.npz", **arrays)
    with pytest.raises(DataError) as exc:
        load_dataset(spec, True)
    assert message in _one_line(exc)


def test_npz_unreadable(tmp_path):
    (tmp_path / "x.npz").write_bytes(b"garbage")
    with pytest.raises(DataError) as exc:
        load_dataset(f"npz:{tmp_path / 'x.npz'}", True)
    assert "not a readable .npz" in _one_line(exc)
    with pytest.raises(DataError) as exc:
        load_dataset(f"npz:{tmp_path / 'missing.npz'}", True)
    assert "no such file" in _one_line(exc)


# ---- torchvision sets, the old calls, and the consumers ------------------------------------------

def test_torchvision_positional_call_and_transforms(mnist_dir):
    plain = load_dataset("mnist", False, mnist_dir, False)  # the call sites' positional form
    assert plain.images.shape == (10000, 1, 28, 28) and plain.classes == 10
    small = load_dataset("mnist", False, mnist_dir, download=False, resize=14)
    assert small.images.shape == (10000, 1, 14, 14)
    torch.testing.assert_close(small.images[:8].mean((1, 2, 3)), plain.images[:8].mean((1, 2, 3)), atol=0.01, rtol=0)
    assert torch.equal(load_dataset("mnist", False, mnist_dir, False, grayscale=True).images[:4], plain.images[:4])


@pytest.mark.parametrize("train", [True, False])
def test_mnist_is_read_as_torchvision_reads_it(mnist_dir, train):
    """The idx files are read without torchvision: the same images, labels and class names as its MNIST."""
    import torchvision.datasets as tvd

    ours, theirs = load_dataset("mnist", train, mnist_dir, False), tvd.MNIST(str(mnist_dir), train=train, download=False)
    assert torch.equal(ours.images, theirs.data[:, None].float().div(255.0))
    assert torch.equal(ours.labels, theirs.targets) and ours.labels.dtype == torch.long
    assert ours.class_names == tuple(theirs.classes) and ours.classes == 10 and ours.name == "mnist"


def test_the_mnist_familys_class_names_are_torchvisions():
    import torchvision.datasets as tvd

    from agents.idx import IDX_CLASSES

    assert IDX_CLASSES == {"mnist": tuple(tvd.MNIST.classes), "fashion-mnist": tuple(tvd.FashionMNIST.classes),
                            "kmnist": tuple(tvd.KMNIST.classes)}


@pytest.mark.slow
def test_loading_mnist_imports_no_torchvision(mnist_dir):
    """A world, learner or `maic train` process saves torchvision's ~3 s import (its models import torch._dynamo)."""
    code = ("import sys; from agents.data import load_dataset; s = load_dataset('mnist', False, sys.argv[1], False); "
            "print(len(s), 'torchvision' in sys.modules)")
    done = subprocess.run([sys.executable, "-c", code, str(mnist_dir)], capture_output=True, text=True, timeout=120)
    assert done.returncode == 0, done.stderr
    assert done.stdout.split() == ["10000", "False"]


def _idx_copy(mnist_dir, root, images: bytes | None = None):
    """root/MNIST/raw with MNIST's test split, its images file replaced by `images` when given."""
    raw = root / "MNIST" / "raw"
    raw.mkdir(parents=True)
    for name, content in (("t10k-images-idx3-ubyte", images), ("t10k-labels-idx1-ubyte", None)):
        (raw / name).write_bytes(content if content is not None else (mnist_dir / "MNIST" / "raw" / name).read_bytes())
    return raw


def test_a_broken_idx_file_is_one_line_naming_it(mnist_dir, tmp_path):
    good = (mnist_dir / "MNIST" / "raw" / "t10k-images-idx3-ubyte").read_bytes()
    raw = _idx_copy(mnist_dir, tmp_path / "cut", good[:-5])
    with pytest.raises(DataError) as exc:
        load_dataset("mnist", False, tmp_path / "cut", False)
    assert "truncated" in _one_line(exc) and str(raw / "t10k-images-idx3-ubyte") in _one_line(exc)
    _idx_copy(mnist_dir, tmp_path / "magic", b"\x00\x00\x0d\x03" + good[4:])  # floats, not bytes
    with pytest.raises(DataError) as exc:
        load_dataset("mnist", False, tmp_path / "magic", False)
    assert "not an idx file" in _one_line(exc)
    n = 9999  # a well-formed file of one image fewer than the labels
    _idx_copy(mnist_dir, tmp_path / "short", b"\x00\x00\x08\x03" + n.to_bytes(4, "big") + good[8:16 + n * 784])
    with pytest.raises(DataError) as exc:
        load_dataset("mnist", False, tmp_path / "short", False)
    assert "9999 images, 10000 labels" in _one_line(exc)


def test_missing_idx_files_go_to_torchvision_which_says_where_it_looked(mnist_dir, tmp_path):
    """Without the split's two files the loader asks torchvision (which would download): without download, one line."""
    for root in (tmp_path / "empty", tmp_path / "test-only"):
        root.mkdir()
    _idx_copy(mnist_dir, tmp_path / "test-only")  # the test split is there: read; the training split is not
    assert len(load_dataset("mnist", False, tmp_path / "test-only", False)) == 10000
    for root, train in ((tmp_path / "empty", False), (tmp_path / "test-only", True)):
        with pytest.raises(DataError) as exc:
            load_dataset("mnist", train, root, False)
        assert f"cannot read the mnist {'train' if train else 'test'} set under {root}" in _one_line(exc)
        assert "MNIST/raw" in _one_line(exc)


def test_train_config_resize_and_grayscale_reach_the_loader(tmp_path):
    from learner.config import TrainConfig

    cfg = TrainConfig()
    assert cfg.resize == 0 and cfg.grayscale is False
    assert TrainConfig.from_dict({**cfg.to_dict(), "resize": 20, "grayscale": True}).resize == 20
    rng = np.random.default_rng(0)
    spec = _npz(tmp_path / "rgb.npz", images=rng.integers(0, 256, (10, 9, 9, 3), dtype=np.uint8), labels=np.arange(10) % 2)
    cfg = TrainConfig(dataset=spec, resize=6, grayscale=True)
    train, test = load_configured(cfg, True), load_configured(cfg, False)
    assert train.images.shape == (8, 1, 6, 6) and test.images.shape == (2, 1, 6, 6)
    assert load_configured(TrainConfig(dataset=spec), True).images.shape == (8, 3, 9, 9)


def test_own_images_drive_the_task_env(tmp_path):
    """An npz of 3-channel 12x12 images is a working PettingZoo task (sizes come from the data)."""
    from pettingzoo.test import parallel_api_test

    rng = np.random.default_rng(0)
    spec = _npz(tmp_path / "rgb.npz", images=rng.integers(0, 256, (20, 12, 12, 3), dtype=np.uint8),
                labels=np.arange(20) % 4)
    from agents.env import parallel_env

    env = parallel_env(dataset=spec, window=3, horizon=3)
    assert env.observation_space("agent_0")["window"].shape == (3, 3, 3) and env.classes == 4
    parallel_api_test(env, num_cycles=10)
