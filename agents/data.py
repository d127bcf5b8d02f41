"""Datasets held in memory as tensors: images (B, C, H, W) in [0, 1], labels (B,).

Three kinds of source, named by ``--dataset``:

* a torchvision set: ``mnist``, ``fashion-mnist``, ``kmnist``, ``cifar10``. The directory comes from
  --data-dir, else $MAIC_DATA_DIR, else ~/.cache/maic/data; a missing set is downloaded only when
  `download` is true (the CLI's default). The MNIST family's idx files, once there, are read without
  torchvision (agents/idx.py).
* ``imagefolder:PATH``, your own images in torchvision's ImageFolder layout: one sub-folder per class
  (``PATH/cat/1.png``, ``PATH/dog/7.jpg``; classes are the sorted folder names). If PATH holds
  ``train/`` and ``test/`` sub-folders (each laid out that way, with the same classes) they are the
  two splits; otherwise the images are split by `split_seed` (below).
* ``npz:PATH``, a numpy ``.npz`` file with arrays ``images`` (B, H, W) or (B, H, W, C) and ``labels``
  (B,) of class indices 0..M−1, optionally ``classes`` (M names, which also fixes M); or the split
  already made, as ``train_images``/``train_labels`` and ``test_images``/``test_labels``. Integer
  images are scaled by their dtype's maximum (uint8 by 255); float images must already be in [0, 1].

Any image size and channel count is accepted: the network takes its sizes from the data. A PIL
image is read as grey (1 channel) when every image of the folder is grey, else as RGB (alpha and
palettes dropped), so one folder gives one channel count. ``resize=S`` (keyword-only) resizes every
image to S×S (bilinear with antialiasing, torch.nn.functional.interpolate), which is also what makes a
folder of mixed sizes usable; ``grayscale=True`` keeps one channel (ITU-R 601 luma of RGB, as
torchvision's rgb_to_grayscale; the channel mean for other counts). Both apply to every source.

The seeded split: without train/ and test/ (or train_*/test_* arrays), each class's images are
shuffled by ``torch.Generator().manual_seed(split_seed)`` (default 0, *not* the run's --seed, so runs
with different seeds are tested on the same images) and the first ``round(test_fraction · n)`` of
them (default 20%, at least one when the class has two or more) are the test split, the rest the
training split: disjoint, stratified, and the same on every call.

Every problem is a one-line DataError that says which source and what is wrong, for the CLI to print.
"""
from __future__ import annotations

import os
from dataclasses import dataclass
from pathlib import Path

import numpy as np
import torch
import torch.nn.functional as F

from agents.idx import IDX_CLASSES, idx_files, read_idx
from agents.sources import DATASETS, FILE_SOURCES, data_dir

IMAGE_SUFFIXES = (".png", ".jpg", ".jpeg", ".bmp", ".gif", ".tif", ".tiff", ".webp", ".ppm", ".pgm")


class DataError(RuntimeError):
    """A dataset that cannot be read; the message says where it looked and what to do."""


@dataclass
class ImageSet:
    images: torch.Tensor  # (B, C, H, W) float32 in [0, 1]
    labels: torch.Tensor  # (B,) long
    classes: int
    name: str
    class_names: tuple[str, ...] = ()  # folder names / the npz "classes" array, when the source has them

    def __len__(self) -> int:
        return len(self.labels)

    def subset(self, count: int | None) -> "ImageSet":
        if not count or count >= len(self):
            return self
        return ImageSet(self.images[:count], self.labels[:count], self.classes, self.name, self.class_names)


def _torchvision_class(name: str):
    import torchvision.datasets as tvd

    return {"mnist": tvd.MNIST, "fashion-mnist": tvd.FashionMNIST, "kmnist": tvd.KMNIST, "cifar10": tvd.CIFAR10}[name]


def load_dataset(
    name: str = "mnist",
    train: bool = True,
    root: str | os.PathLike | None = None,
    download: bool = True,
    *,
    resize: int = 0,
    grayscale: bool = False,
    split_seed: int = 0,
    test_fraction: float = 0.2,
) -> ImageSet:
    """The training (`train`) or test split of `name`; see the module docstring for the sources.

    The new parameters are keyword-only with defaults, so every existing call
    ``load_dataset(name, train, root, download)`` keeps its meaning. `root` and `download` only
    concern the torchvision sets (a file source is read from its PATH).
    """
    if resize < 0:
        raise DataError(f"resize must be 0 (keep the size) or a side in pixels, got {resize}")
    if not 0.0 < test_fraction < 1.0:
        raise DataError(f"test_fraction must lie strictly between 0 and 1, got {test_fraction}")
    kind, sep, path = str(name).partition(":")
    kind = kind.lower()
    if sep and kind in FILE_SOURCES:
        if not path:
            raise DataError(f"{name!r}: give a path after '{kind}:'")
        if kind == "imagefolder":
            data = _load_imagefolder(name, Path(path).expanduser(), train, resize, grayscale, split_seed, test_fraction)
        else:
            data = _load_npz(name, Path(path).expanduser(), train, split_seed, test_fraction)
    elif kind in DATASETS and not sep:
        data = _load_torchvision(kind, train, root, download)
    else:
        raise DataError(
            f"unknown dataset {name!r}; choose one of {', '.join(DATASETS)}, imagefolder:PATH or npz:PATH"
        )
    images = _transform(data.images, resize, grayscale)
    return ImageSet(images, data.labels, data.classes, data.name, data.class_names)


def load_configured(cfg, train: bool, download: bool | None = None) -> ImageSet:
    """load_dataset with the data fields of a TrainConfig (dataset, data_dir, download, resize,
    grayscale): one call for every call site, so that --resize and --grayscale reach each loader
    (and a checkpoint's config reloads its test set as it was trained). Duck-typed, so agents/
    does not import learner/; `download` overrides cfg.download (e.g. an eval's --no-download)."""
    return load_dataset(
        cfg.dataset, train, getattr(cfg, "data_dir", "") or None,
        getattr(cfg, "download", True) if download is None else download,
        resize=getattr(cfg, "resize", 0), grayscale=getattr(cfg, "grayscale", False),
    )


# ---- torchvision ------------------------------------------------------------------------------

def _load_torchvision(name: str, train: bool, root, download: bool) -> ImageSet:
    split, base = "train" if train else "test", data_dir(root)
    files = idx_files(base, name, train)
    if files is not None:
        where = files[0].parent
        try:
            array, targets, classes = read_idx(files[0], 3), read_idx(files[1], 1), IDX_CLASSES[name]
        except ValueError as exc:
            raise DataError(str(exc)) from None
    else:
        where = base
        ds = _torchvision_set(name, train, where, download)
        data, targets, classes = ds.data, ds.targets, ds.classes
        array = data.numpy() if isinstance(data, torch.Tensor) else np.asarray(data)
    if array.ndim == 3:  # (B, H, W) grey
        array = array[:, None]
    else:  # (B, H, W, C)
        array = array.transpose(0, 3, 1, 2)
    images = torch.from_numpy(np.ascontiguousarray(array)).float().div_(255.0)
    labels = torch.as_tensor(np.asarray(targets), dtype=torch.long)
    if len(images) != len(labels) or len(images) == 0:
        raise DataError(f"the {name} {split} set under {where} is corrupt: {len(images)} images, {len(labels)} labels")
    return ImageSet(images, labels, len(classes), name, tuple(classes))


def _torchvision_set(name: str, train: bool, where: Path, download: bool):
    """torchvision's dataset object (downloaded when missing and `download`), or a one-line DataError."""
    cls = _torchvision_class(name)
    try:
        try:
            return cls(root=str(where), train=train, download=False)
        except RuntimeError:
            if not download:
                raise
            return cls(root=str(where), train=train, download=True)
    except Exception as exc:  # torchvision raises RuntimeError, OSError, ValueError, EOFError... for bad files
        raise DataError(
            f"cannot read the {name} {'train' if train else 'test'} set under {where} ({type(exc).__name__}: {exc}). "
            f"Point --data-dir or MAIC_DATA_DIR at a folder holding {cls.__name__}/raw (torchvision's layout), "
            f"or allow the download (it needs internet)."
        ) from None


# ---- resize and grayscale -----------------------------------------------------------------------

_LUMA = torch.tensor([0.299, 0.587, 0.114])


def _transform(images: torch.Tensor, resize: int, grayscale: bool) -> torch.Tensor:
    """Optional grey conversion, then resizing to resize×resize; (B, C, H, W) in, floats in [0, 1] out."""
    if grayscale and images.shape[1] != 1:
        if images.shape[1] == 3:
            images = torch.einsum("bchw,c->bhw", images, _LUMA.to(images.dtype))[:, None]
        else:
            images = images.mean(1, keepdim=True)
    if resize and tuple(images.shape[2:]) != (resize, resize):
        images = _resize(images, resize)
    return images.contiguous()


def _resize(images: torch.Tensor, side: int) -> torch.Tensor:
    out = F.interpolate(images, size=(side, side), mode="bilinear", align_corners=False, antialias=True)
    return out.clamp_(0.0, 1.0)  # bilinear weights are positive, antialias's may overshoot slightly


# ---- the seeded split ---------------------------------------------------------------------------

def split_indices(labels: torch.Tensor, train: bool, seed: int, test_fraction: float) -> torch.Tensor:
    """The indices of the training or test split, stratified per class; see the module docstring."""
    g = torch.Generator().manual_seed(seed)
    keep = []
    for c in torch.unique(labels).tolist():  # sorted, so the draws do not depend on the order of files
        idx = torch.nonzero(labels == c).flatten()
        idx = idx[torch.randperm(len(idx), generator=g)]
        n_test = round(test_fraction * len(idx))
        if len(idx) >= 2:
            n_test = min(max(n_test, 1), len(idx) - 1)
        keep.append(idx[n_test:] if train else idx[:n_test])
    return torch.cat(keep).sort().values if keep else torch.zeros(0, dtype=torch.long)


# ---- imagefolder --------------------------------------------------------------------------------

def _scan(spec: str, folder: Path) -> tuple[list[tuple[Path, int]], list[str]]:
    """(path, class) of every image under folder/<class>/, classes sorted by name."""
    if not folder.is_dir():
        raise DataError(f"{spec}: no such folder {folder}")
    classes = sorted(d.name for d in folder.iterdir() if d.is_dir() and not d.name.startswith("."))
    if not classes:
        raise DataError(f"{spec}: {folder} holds no class folders (expected {folder}/<class>/<image>.png)")
    samples = []
    for c, name in enumerate(classes):
        for p in sorted((folder / name).rglob("*")):
            if p.is_file() and p.suffix.lower() in IMAGE_SUFFIXES and not p.name.startswith("."):
                samples.append((p, c))
    if not samples:
        raise DataError(f"{spec}: no images under {folder} (looked for {', '.join(IMAGE_SUFFIXES)} in {len(classes)} class folders)")
    return samples, classes


_GREY_MODES = {"1", "L", "LA", "I", "I;16", "I;16B", "I;16L", "F"}


def _read_images(spec: str, paths: list[Path], grayscale: bool, resize: int) -> torch.Tensor:
    from PIL import Image, UnidentifiedImageError

    try:
        modes = []
        for p in paths:
            with Image.open(p) as im:  # lazy: reads the header only
                modes.append(im.mode)
    except (UnidentifiedImageError, OSError) as exc:
        raise DataError(f"{spec}: cannot read image {p} ({type(exc).__name__})") from None
    grey = grayscale or all(m in _GREY_MODES for m in modes)
    tensors, first = [], None
    for p, mode in zip(paths, modes):
        try:
            with Image.open(p) as im:
                if mode.startswith("I") or mode == "F":  # 16/32-bit grey: scale by hand, PIL's "L" would clip
                    array = np.asarray(im, dtype=np.float32)
                    array = array / (65535.0 if mode.startswith("I;16") or array.max() > 255 else 255.0)
                    array = np.clip(array, 0.0, 1.0)[None]
                    if not grey:
                        array = np.repeat(array, 3, 0)
                else:
                    array = np.asarray(im.convert("L" if grey else "RGB"), dtype=np.float32) / 255.0
                    array = array[None] if grey else array.transpose(2, 0, 1)
        except (OSError, ValueError) as exc:
            raise DataError(f"{spec}: cannot decode image {p} ({type(exc).__name__}: {exc})") from None
        t = torch.from_numpy(np.ascontiguousarray(array))
        if resize:
            t = _resize(t[None], resize)[0]
        elif first is None:
            first = (p, tuple(t.shape[1:]))
        elif tuple(t.shape[1:]) != first[1]:
            (h0, w0), (h1, w1) = first[1], t.shape[1:]
            raise DataError(
                f"{spec}: images have different sizes ({h0}x{w0} {first[0].name}, {h1}x{w1} {p.name}); "
                f"pass --resize S to resize them all to SxS"
            )
        tensors.append(t)
    return torch.stack(tensors)


def _load_imagefolder(spec, folder: Path, train: bool, resize: int, grayscale: bool, seed: int, fraction: float) -> ImageSet:
    """Both splits from train/ and test/ when PATH has them, else the seeded split of PATH itself."""
    split_dirs = (folder / "train").is_dir() and (folder / "test").is_dir()
    if split_dirs:
        samples, classes = _scan(spec, folder / ("train" if train else "test"))
        other = sorted(d.name for d in (folder / ("test" if train else "train")).iterdir() if d.is_dir())
        if other != classes:
            raise DataError(f"{spec}: train/ and test/ have different class folders ({', '.join(classes)} vs {', '.join(other)})")
        keep = list(range(len(samples)))
    else:
        samples, classes = _scan(spec, folder)
        labels_all = torch.tensor([c for _, c in samples], dtype=torch.long)
        keep = split_indices(labels_all, train, seed, fraction).tolist()
        if not keep:
            raise DataError(f"{spec}: the {'training' if train else 'test'} split is empty ({len(samples)} images in all)")
    images = _read_images(spec, [samples[i][0] for i in keep], grayscale, resize)
    labels = torch.tensor([samples[i][1] for i in keep], dtype=torch.long)
    return ImageSet(images, labels, len(classes), spec, tuple(classes))


# ---- npz ----------------------------------------------------------------------------------------

def _as_images(spec: str, key: str, array: np.ndarray) -> torch.Tensor:
    if array.ndim not in (3, 4):
        raise DataError(f"{spec}: array {key!r} must be (B, H, W) or (B, H, W, C), got shape {array.shape}")
    if len(array) == 0:
        raise DataError(f"{spec}: array {key!r} holds no images")
    if array.ndim == 3:
        array = array[:, None]
    else:
        array = array.transpose(0, 3, 1, 2)
    if array.dtype == np.bool_:
        out = torch.from_numpy(np.ascontiguousarray(array)).float()
    elif np.issubdtype(array.dtype, np.integer):
        top = np.iinfo(array.dtype).max
        if array.min() < 0:
            raise DataError(f"{spec}: array {key!r} has negative pixel values")
        out = torch.from_numpy(np.ascontiguousarray(array).astype(np.float32) / top)
    elif np.issubdtype(array.dtype, np.floating):
        out = torch.from_numpy(np.ascontiguousarray(array, dtype=np.float32))
        if not torch.isfinite(out).all() or out.min() < 0 or out.max() > 1:
            raise DataError(f"{spec}: float array {key!r} must hold finite values in [0, 1] (or use uint8 0..255)")
    else:
        raise DataError(f"{spec}: array {key!r} has dtype {array.dtype}, not a number type")
    return out


def _as_labels(spec: str, key: str, array: np.ndarray, count: int, classes: int | None) -> torch.Tensor:
    array = np.asarray(array)
    if array.ndim == 2 and array.shape[1] == 1:  # (B, 1) column vectors, as some exporters write them
        array = array.reshape(-1)
    if array.ndim != 1 or len(array) != count:
        raise DataError(f"{spec}: array {key!r} must be ({count},) labels, one per image, got shape {array.shape}")
    if not (np.issubdtype(array.dtype, np.integer) or (np.issubdtype(array.dtype, np.floating)
                                                      and np.all(np.isfinite(array)) and np.all(array == np.round(array)))):
        raise DataError(f"{spec}: array {key!r} must hold integer class indices, got dtype {array.dtype}")
    labels = torch.from_numpy(array.astype(np.int64))
    low, high = int(labels.min()), int(labels.max())
    if low < 0 or (classes is not None and high >= classes):
        limit = f"0..{classes - 1} (the {classes} names of 'classes')" if classes is not None else "0 or more"
        raise DataError(f"{spec}: labels out of range: {key!r} holds {low}..{high}, expected {limit}")
    return labels


def _load_npz(spec, path: Path, train: bool, seed: int, fraction: float) -> ImageSet:
    if not path.is_file():
        raise DataError(f"{spec}: no such file {path}")
    try:
        with np.load(path, allow_pickle=False) as z:
            arrays = {k: z[k] for k in z.files}
    except Exception as exc:  # zipfile.BadZipFile, ValueError (pickled objects), OSError
        raise DataError(f"{spec}: not a readable .npz file ({type(exc).__name__}: {exc})") from None
    names = tuple(str(n) for n in arrays["classes"].reshape(-1)) if "classes" in arrays else ()
    classes = len(names) if names else None
    pre_split = "train_images" in arrays or "test_images" in arrays
    needed = ("train_images", "train_labels", "test_images", "test_labels") if pre_split else ("images", "labels")
    missing = [k for k in needed if k not in arrays]
    if missing:
        have = ", ".join(sorted(arrays)) or "none"
        raise DataError(f"{spec}: missing array {', '.join(repr(k) for k in missing)} (it has {have}); "
                        f"expected 'images' and 'labels', or train_/test_images and train_/test_labels")
    if pre_split:
        parts = {}
        for split in ("train", "test"):
            images = _as_images(spec, f"{split}_images", arrays[f"{split}_images"])
            parts[split] = (images, _as_labels(spec, f"{split}_labels", arrays[f"{split}_labels"], len(images), classes))
        if parts["train"][0].shape[1:] != parts["test"][0].shape[1:]:
            raise DataError(f"{spec}: train_images and test_images differ in shape "
                            f"({tuple(parts['train'][0].shape[1:])} vs {tuple(parts['test'][0].shape[1:])})")
        top = max(int(parts[s][1].max()) for s in parts) + 1
        images, labels = parts["train" if train else "test"]
    else:
        all_images = _as_images(spec, "images", arrays["images"])
        all_labels = _as_labels(spec, "labels", arrays["labels"], len(all_images), classes)
        top = int(all_labels.max()) + 1
        keep = split_indices(all_labels, train, seed, fraction)
        if len(keep) == 0:
            raise DataError(f"{spec}: the {'training' if train else 'test'} split is empty ({len(all_labels)} images in all)")
        images, labels = all_images[keep], all_labels[keep]
    return ImageSet(images, labels, classes if classes is not None else top, spec, names)
