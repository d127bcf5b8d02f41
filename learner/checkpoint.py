"""Checkpoints: one torch.save file of tensors and plain data, read back with weights_only=True.

Nothing is unpickled blindly: torch.load(weights_only=True) refuses anything but tensors,
containers and primitives. Writes are atomic and durable: a temporary file, fsynced, renamed over
the old one, the folder fsynced; so a process killed mid-save (or a power cut) leaves the previous
checkpoint in place, never a truncated one under the real name. With `keep_previous` the one it
replaces stays as `<name>.prev.pt`, which `load_latest` falls back to when the newest does not load.
"""
from __future__ import annotations

import collections
import os
import pickle
import zipfile
from pathlib import Path
from typing import TYPE_CHECKING, Any, Protocol

from agents.config import DictConfig, ModelConfig
from learner import metrics

if TYPE_CHECKING:  # torch is imported by the functions that read or write one: naming the files needs none of it
    import torch

    from agents.net import AgentNet


class Optimizer(Protocol):
    """What a checkpoint keeps of an optimizer: learner/adam.Adam, or a torch.optim one (the CNN baseline's)."""

    def state_dict(self) -> dict[str, Any]: ...

    def load_state_dict(self, state_dict: dict[str, Any]) -> None: ...


FORMAT = "maic-checkpoint"
VERSION = 1


class CheckpointError(RuntimeError):
    pass


def previous(path: str | os.PathLike) -> Path:
    """Where `save(path, ..., keep_previous=True)` keeps the checkpoint it replaced: last.pt -> last.prev.pt."""
    path = Path(path)
    return path.with_name(path.stem + ".prev" + path.suffix)


def sync_folder(folder: str | os.PathLike) -> None:
    """fsync a folder, so that the renames in it survive a power cut."""
    fd = os.open(folder, os.O_RDONLY)
    try:
        os.fsync(fd)
    finally:
        os.close(fd)


def save(path: str | os.PathLike, payload: dict[str, Any], keep_previous: bool = False) -> Path:
    path = Path(path)
    path.parent.mkdir(parents=True, exist_ok=True)
    import torch

    tmp = path.with_suffix(path.suffix + ".tmp")
    with open(tmp, "wb") as fh:
        torch.save({"format": FORMAT, "version": VERSION, **payload}, fh)
        fh.flush()
        os.fsync(fh.fileno())
    if keep_previous and path.is_file():
        os.replace(path, previous(path))  # (killed right here: no `path`, and load_latest takes the previous one)
    os.replace(tmp, path)
    sync_folder(path.parent)
    return path


def load_latest(path: str | os.PathLike) -> tuple[Path, dict[str, Any], str]:
    """The newest checkpoint of `path` that loads: `path` itself, else the previous one that `save`
    kept (`<name>.prev.pt`); (the file read, its contents, a note saying why the newest was passed over,
    '' if it was not). CheckpointError when neither loads, naming both."""
    path = Path(path)
    try:
        return path, load(path), ""
    except CheckpointError as newest:
        prev = previous(path)
        if not prev.is_file():
            raise
        try:
            return prev, load(prev), f"{newest}; using the previous checkpoint {prev}"
        except CheckpointError as older:
            raise CheckpointError(f"{newest}; and {older}") from None


def read_plain(path: str | os.PathLike) -> dict[str, Any]:
    """A checkpoint's plain entries (config, model_config, epoch, metrics, ...), its tensors as None, read
    without torch: what a process that plans but computes nothing (the swarm's supervisor) needs from a
    checkpoint, without the 2-3 s and ~280 MB of importing torch. torch.save's zip holds one pickle of the
    payload; it is unpickled with tensors stubbed and nothing but containers and torch's tensor-rebuild
    functions allowed (as weights_only allows no more), and falls back to `load` on anything else."""
    path = Path(path)
    if not path.is_file():
        raise CheckpointError(f"{path}: no such checkpoint")
    try:
        with zipfile.ZipFile(path) as zf:
            name = next(n for n in zf.namelist() if n.endswith("/data.pkl") and n.count("/") == 1)
            data = _PlainUnpickler(zf.open(name)).load()
    except Exception:  # not a zip, another layout, a class we do not stub: the full reader says what is wrong
        return load(path)
    if not isinstance(data, dict) or data.get("format") != FORMAT or data.get("version") != VERSION:
        return load(path)
    return data


class _PlainUnpickler(pickle.Unpickler):
    """pickle.Unpickler over torch.save's data.pkl: tensors and storages become None; only containers are built."""

    SAFE = {("collections", "OrderedDict"): collections.OrderedDict, ("builtins", "set"): set,
            ("builtins", "frozenset"): frozenset, ("builtins", "slice"): slice}

    def find_class(self, module: str, name: str):
        if (module == "torch._utils" and name.startswith("_rebuild_")) or (module == "torch" and name.endswith("Storage")):
            return _none
        if (module, name) in self.SAFE:
            return self.SAFE[module, name]
        raise pickle.UnpicklingError(f"{module}.{name} is not plain data")

    def persistent_load(self, pid):
        return None


def _none(*args: Any, **kwargs: Any) -> None:
    return None


def load(path: str | os.PathLike) -> dict[str, Any]:
    path = Path(path)
    if not path.is_file():
        raise CheckpointError(f"{path}: no such checkpoint")
    import torch

    try:
        data = torch.load(path, map_location="cpu", weights_only=True)
    except Exception as exc:
        raise CheckpointError(f"{path}: not a readable maic checkpoint ({type(exc).__name__}: {exc})") from None
    if not isinstance(data, dict) or data.get("format") != FORMAT:
        raise CheckpointError(f"{path}: not a maic checkpoint")
    if data.get("version") != VERSION:
        raise CheckpointError(f"{path}: checkpoint version {data.get('version')} (this maic reads {VERSION})")
    return data


def load_swarm_run(path: str | os.PathLike, config: dict[str, Any]) -> tuple[Path, dict[str, Any], str]:
    """`load_latest(path)` if that is a swarm learner's checkpoint of the run whose TrainConfig is
    `config` (learner/journal.identity: the options but for where and how it computes); else
    CheckpointError naming what differs."""
    from learner.config import TrainConfig
    from learner.journal import differs, identity

    path, data, why = load_latest(path)
    if not isinstance(data.get("swarm"), dict) or "model_config" not in data:
        raise CheckpointError(f"{path} is not a swarm learner's checkpoint (`maic train` writes others)")
    theirs = TrainConfig.from_dict(data.get("config", {})).to_dict()
    other = differs(identity(theirs), identity(TrainConfig.from_dict(config).to_dict()))
    if other:
        raise CheckpointError(f"{path} is a checkpoint of another run ({other})")
    return path, data, why


def payload(
    config: DictConfig,
    model: torch.nn.Module,
    optimizer: Optimizer | None,
    epoch: int,
    row: dict[str, Any],
    stage: int | None = None,
    version: int | None = None,
    rng: bool = True,
    **extra: Any,
) -> dict[str, Any]:
    """What every maic checkpoint holds: the run's config, the weights (with their ModelConfig when
    the model has one, so `load_model` rebuilds it), the optimizer, the epoch and the metrics row.

    `stage` and `version` (the weights version) are the trainer's and the swarm learner's; `rng`
    stores torch's global RNG so that a resumed run draws what the uninterrupted one would have;
    `extra` holds a driver's own bookkeeping (the swarm learner's `swarm`).
    """
    out: dict[str, Any] = {"config": config.to_dict()}
    model_cfg = getattr(model, "cfg", None)
    if isinstance(model_cfg, DictConfig):
        out["model_config"] = model_cfg.to_dict()
    out["model"] = model.state_dict()
    out["optimizer"] = optimizer.state_dict() if optimizer is not None else {}
    if stage is not None:
        out["stage"] = stage
    out["epoch"] = epoch
    if version is not None:
        out["weights_version"] = version
    if rng:
        import torch

        out["torch_rng"] = torch.get_rng_state()
    out["metrics"] = row
    out.update(extra)
    return out


def restore(state: dict[str, Any], model: torch.nn.Module, optimizer: Optimizer | None = None,
            log: str | os.PathLike | None = None) -> int:
    """Continue from checkpoint `state`: its weights into `model`, its optimizer state into
    `optimizer` (pass None where the optimizer changed, e.g. a new stage), torch's RNG where it was
    saved, metrics rows past its epoch cut from `log`. Returns the number of epochs done."""
    model.load_state_dict(state["model"])
    if "torch_rng" in state:
        import torch

        torch.set_rng_state(state["torch_rng"])
    if optimizer is not None:
        optimizer.load_state_dict(state["optimizer"])
    epochs = int(state["epoch"])
    if log is not None:
        metrics.truncate(log, epochs)
    return epochs


def load_model(path: str | os.PathLike) -> tuple[AgentNet, dict[str, Any]]:
    """The network of a checkpoint (in eval mode) and the whole checkpoint dict."""
    from agents.net import AgentNet

    data = load(path)
    net = AgentNet(ModelConfig.from_dict(data["model_config"]))
    net.load_state_dict(data["model"])
    net.eval()
    return net, data
