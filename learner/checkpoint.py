"""Checkpoints: one torch.save file of tensors and plain data, read back with weights_only=True.

Nothing is unpickled blindly: torch.load(weights_only=True) refuses anything but tensors,
containers and primitives. Writes are atomic (temporary file, then rename), so an interrupted
run never leaves a half-written checkpoint behind.
"""
from __future__ import annotations

import os
from pathlib import Path
from typing import Any

import torch

from agents.config import ModelConfig
from agents.net import AgentNet

FORMAT = "maic-checkpoint"
VERSION = 1


class CheckpointError(RuntimeError):
    pass


def save(path: str | os.PathLike, payload: dict[str, Any]) -> Path:
    path = Path(path)
    path.parent.mkdir(parents=True, exist_ok=True)
    tmp = path.with_suffix(path.suffix + ".tmp")
    torch.save({"format": FORMAT, "version": VERSION, **payload}, tmp)
    os.replace(tmp, path)
    return path


def load(path: str | os.PathLike) -> dict[str, Any]:
    path = Path(path)
    if not path.is_file():
        raise CheckpointError(f"{path}: no such checkpoint")
    try:
        data = torch.load(path, map_location="cpu", weights_only=True)
    except Exception as exc:
        raise CheckpointError(f"{path}: not a readable maic checkpoint ({type(exc).__name__}: {exc})") from None
    if not isinstance(data, dict) or data.get("format") != FORMAT:
        raise CheckpointError(f"{path}: not a maic checkpoint")
    if data.get("version") != VERSION:
        raise CheckpointError(f"{path}: checkpoint version {data.get('version')} (this maic reads {VERSION})")
    return data


def load_model(path: str | os.PathLike) -> tuple[AgentNet, dict[str, Any]]:
    """The network of a checkpoint (in eval mode) and the whole checkpoint dict."""
    data = load(path)
    net = AgentNet(ModelConfig.from_dict(data["model_config"]))
    net.load_state_dict(data["model"])
    net.eval()
    return net, data
