"""Mixed precision for the random walks' update (--precision bfloat16): the large matrix products in bfloat16.

Under `products("bfloat16", device)` torch.autocast runs matmuls, addmm and linear layers on bfloat16 inputs with
float32 accumulation; the parameters, the LSTM cell states, the optimizer and the loss stay float32. On a CPU with
AVX512-BF16 (this project's VM, 2026-12-25) a bfloat16 product of the update's shapes runs 3-4x faster than float32's (85 against
260-370 GFLOP/s, one thread), but a small one (K or N ≤ 64) slower, ~15 µs a call more than it saves, and oneDNN
builds a kernel per new shape (1-2 ms each). So two rules, both measured (docs/PERFORMANCE.md):

- the small layers (pose, decoder, message, policy, prediction MLPs) and the messages' mixing run in float32
  (`Float32`, `float32()`): the same values as without autocast;
- the perceived rows, whose count varies per batch, are padded to a multiple of ROW_BUCKET (`padding`), so the
  products see a few shapes, each built once.

Nothing here changes a float32 run: outside autocast every helper is a no-op.
"""
from __future__ import annotations

import contextlib

import torch
from torch import nn

from agents.config import PRECISIONS

ROW_BUCKET = 64  # perceived rows are padded to a multiple of this under autocast


def products(precision: str, device: torch.device | str):
    """The context a stage-1 update's forward runs in: autocast to bfloat16, or nothing for float32."""
    if precision not in PRECISIONS:
        raise ValueError(f"precision {precision!r}: one of {', '.join(PRECISIONS)}")
    if precision == "float32":
        return contextlib.nullcontext()
    return torch.autocast(torch.device(device).type, dtype=torch.bfloat16)


def native(device: torch.device | str) -> bool:
    """Whether `device` multiplies bfloat16 in hardware: a CUDA device that says so, or a CPU with AVX512-BF16 or
    AMX (oneDNN's own check). Elsewhere --precision bfloat16 still computes the same, without its speed-up."""
    device = torch.device(device)
    if device.type == "cuda":
        return torch.cuda.is_bf16_supported()
    check = getattr(torch.ops.mkldnn, "_is_mkldnn_bf16_supported", None) if device.type == "cpu" else None
    return bool(check()) if check is not None else False


def active(device: torch.device) -> bool:
    return torch.is_autocast_enabled(device.type)


def float32(device: torch.device):
    """A block whose products stay float32 (autocast off inside), or nothing when autocast is off."""
    return torch.autocast(device.type, enabled=False) if active(device) else contextlib.nullcontext()


def padding(rows: int, device: torch.device) -> int:
    """Rows to add so that `rows` is a multiple of ROW_BUCKET under autocast (0 outside it)."""
    return -rows % ROW_BUCKET if active(device) else 0


class Float32(nn.Sequential):
    """nn.Sequential (same state dict) that runs in float32 under autocast: for layers too small to gain."""

    def forward(self, x: torch.Tensor) -> torch.Tensor:
        if not active(x.device):
            return super().forward(x)
        with float32(x.device):
            return super().forward(x.float())
