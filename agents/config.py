"""The agents' typed configuration: every size of the paper's network and of the world.

Defaults are the paper's values (Mousavi et al., IROS 2019) where it gives them; the rest are
choices measured here and documented in docs/CHOICES.md.
"""
from __future__ import annotations

from dataclasses import asdict, dataclass, fields
from typing import Any

PRECISIONS = ("float32", "bfloat16")  # of an update's matrix products: agents/precision.py (torch-free here)


class DictConfig:
    """to_dict/from_dict for the config dataclasses; from_dict ignores unknown keys, so a
    checkpoint written by a newer maic (with more fields) still loads."""

    def to_dict(self) -> dict[str, Any]:
        return asdict(self)

    @classmethod
    def from_dict(cls, data: dict[str, Any]):
        names = {f.name for f in fields(cls)}
        return cls(**{k: v for k, v in data.items() if k in names})


@dataclass
class ModelConfig(DictConfig):
    """Sizes of the per-agent network (one set of weights shared by every agent)."""

    window: int = 4  # f: side of the square observation window, pixels
    channels: int = 1  # image channels
    image_height: int = 28
    image_width: int = 28
    hidden: int = 64  # n: feature, embedding and LSTM size
    message: int = 12  # n_m: message size
    classes: int = 10  # M
    actions: int = 4  # up, down, left, right
    conv1: int = 16  # channels of the first conv layer of the feature CNN
    conv2: int = 16  # channels of the second conv layer



@dataclass
class WorldConfig(DictConfig):
    """How agents move over an image and where they start."""

    window: int = 4  # f
    stride: int = 0  # f_m: pixels per move; 0 means f_m = f
    horizon: int = 7  # T: steps before the agents predict
    layout: str = "inner"  # initial poses: a named layout or "y,x;y,x;..." (see world.py)

    @property
    def move(self) -> int:
        return self.stride or self.window

